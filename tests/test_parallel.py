"""``experiments.parallel``: the same numbers on 1, 2 and 8 workers; killed workers retried; lost
episodes counted; everything without Ray when it is not installed."""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
from dataclasses import replace

import pytest

from agents.run import RunSpec
from experiments import parallel
from experiments.evaluation import run_episodes
from experiments.parallel import Executor, interrupt_deferred, map_seeded
from experiments.runner import run_specs
from pcc.cli import main
from safety_filter.config import FilterConfig

SHORT = RunSpec(n_agents=2, env_options={"max_steps": 15}, filter=FilterConfig())
TIMING = ("agent_steps_per_s", "wall_time_s", "episode_cpu_time_s")


def _numbers(summary: dict) -> dict:
    """A summary without its wall-clock figures."""
    return {k: v for k, v in summary.items() if k not in TIMING and "ms" not in k}


def _per_run(summary: dict) -> list[dict]:
    return [{k: v for k, v in run.items() if "ms" not in k} for run in summary["per_run"]]


def test_in_process_map_keeps_seed_order_without_ray(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails
    mapped = map_seeded(lambda seed: seed * seed, [3, 1, 2], progress=False)
    assert mapped.results == [9, 1, 4] and mapped.items == [3, 1, 2] and mapped.lost == []


def test_commands_work_without_ray(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)
    assert main(["evaluate", "--policy", "goal_seeking", "--agents", "2", "--episodes", "1",
                 "--env", "max_steps=5", "--json", "--no-progress"]) == 0
    assert main(["evaluate", "--policy", "goal_seeking", "--episodes", "1", "--workers", "2",
                 "--no-progress"]) == 2
    assert "needs Ray" in capsys.readouterr().err


class _FakeRay:
    """A stand-in for the ``ray`` module, not initialised; ``init`` runs ``on_init``."""

    def __init__(self, on_init=None) -> None:
        self.calls: list[str] = []
        self._on_init = on_init

    def is_initialized(self) -> bool:
        return False

    def init(self, **options) -> None:
        if self._on_init is not None:
            self._on_init()
        self.calls.append("init returned")

    def shutdown(self) -> None:
        self.calls.append("shutdown")


def _interrupt() -> None:
    os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C while Ray starts


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_an_interrupt_while_ray_starts_lets_the_start_finish_then_shuts_ray_down(monkeypatch):
    fake = _FakeRay(_interrupt)
    monkeypatch.setattr(parallel, "_import_ray", lambda: fake)
    handler = signal.getsignal(signal.SIGINT)
    executor = Executor(2, progress=False)
    with pytest.raises(KeyboardInterrupt):
        executor.__enter__()
    assert fake.calls == ["init returned", "shutdown"]
    assert signal.getsignal(signal.SIGINT) is handler  # Python's handler is back
    with pytest.raises(KeyboardInterrupt):  # nothing half-entered is kept: a retry starts again
        executor.__enter__()
    assert fake.calls == ["init returned", "shutdown"] * 2


def test_interrupts_are_held_back_only_in_the_main_thread():
    held = []
    with pytest.raises(KeyboardInterrupt), interrupt_deferred() as arrived:
        os.kill(os.getpid(), signal.SIGINT)
        held.append(list(arrived))  # still running: the interrupt waits for the block's end
    assert held == [[signal.SIGINT]]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    outside: list = []
    thread = threading.Thread(target=lambda: outside.append(
        interrupt_deferred().__enter__() == [] and signal.getsignal(signal.SIGINT)))
    thread.start()
    thread.join()
    assert outside == [signal.default_int_handler]


def test_an_address_where_nothing_answers_is_refused_at_once_without_calling_ray(monkeypatch,
                                                                              capsys):
    fake = _FakeRay()
    monkeypatch.setattr(parallel, "_import_ray", lambda: fake)
    port = _closed_port()
    with pytest.raises(ValueError, match=f"nothing answers at 127.0.0.1:{port}"):
        Executor(2, ray_address=f"127.0.0.1:{port}").__enter__()
    with pytest.raises(ValueError, match="expected 'auto', 'host:port'"):
        Executor(2, ray_address="headnode").__enter__()
    with pytest.raises(ValueError, match="expected a string, got 6379"):
        Executor(2, ray_address=6379).__enter__()
    assert main(["evaluate", "--policy", "goal_seeking", "--episodes", "1", "--no-progress",
                 "--ray-address", f"ray://127.0.0.1:{port}"]) == 2
    message = f"pcc: ray_address: nothing answers at 127.0.0.1:{port}"
    assert capsys.readouterr().err.startswith(message)
    assert fake.calls == []
    with socket.socket() as listening:  # something answers: the address is handed to Ray
        listening.bind(("127.0.0.1", 0))
        listening.listen()
        with Executor(2, ray_address=f"127.0.0.1:{listening.getsockname()[1]}"):
            assert fake.calls == ["init returned"]


def test_no_cluster_to_join_is_a_value_error(monkeypatch):
    def no_cluster() -> None:
        raise ConnectionError("Could not find any running Ray instance.")

    monkeypatch.setattr(parallel, "_import_ray", lambda: _FakeRay(no_cluster))
    with pytest.raises(ValueError, match="cannot join a Ray cluster at 'auto': Could not find"):
        Executor(2, ray_address="auto").__enter__()


def test_an_interrupted_command_says_so_in_one_line_with_status_130(monkeypatch, capsys):
    import experiments.evaluation

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(experiments.evaluation, "evaluate", interrupted)
    assert main(["evaluate", "--policy", "goal_seeking", "--episodes", "1", "--no-progress"]) == 130
    assert capsys.readouterr().err == "pcc: interrupted\n"


@pytest.mark.ray
def test_two_and_eight_workers_give_the_numbers_of_one(ray_session):
    one = run_episodes(SHORT, episodes=4, seed=7, progress=False)
    with Executor(2, progress=False) as two:
        assert _numbers(run_episodes(SHORT, episodes=4, seed=7, executor=two)) == _numbers(one)
    assert one["episodes"] == 4 and one["episodes_lost"] == 0
    specs = [SHORT, replace(SHORT, policy="mpc_only")]
    serial = run_specs(specs, runs=2, seed=3, progress=False)
    with Executor(8, progress=False) as eight:
        parallel = run_specs(specs, runs=2, seed=3, executor=eight)
    for a, b in zip(serial, parallel, strict=True):
        assert _per_run(a.summary) == _per_run(b.summary)
        assert b.summary["runs"] == 2 and b.summary["runs_lost"] == 0


@pytest.mark.ray
def test_a_killed_worker_is_retried_and_every_episode_returned(ray_session, tmp_path):
    marker = tmp_path / "killed"

    def episode(seed: int) -> int:
        if seed == 2 and not marker.exists():
            marker.write_text("once")
            os._exit(1)  # the worker process dies mid-run
        return seed * 10

    with Executor(2, progress=False) as executor:
        mapped = executor.map(episode, range(5))
    assert marker.exists()
    assert mapped.results == [0, 10, 20, 30, 40] and mapped.lost == []


@pytest.mark.ray
def test_episodes_that_keep_killing_workers_are_counted_lost(ray_session):
    def episode(seed: int) -> int:
        if seed == 1:
            os._exit(1)
        return seed

    with Executor(2, progress=False, max_retries=1) as executor:
        mapped = executor.map(episode, range(3))
    assert mapped.results == [0, 2] and mapped.items == [0, 2] and mapped.lost == [1]


@pytest.mark.ray
def test_an_error_in_the_episode_is_raised(ray_session):
    def episode(seed: int) -> int:
        raise ValueError(f"bad seed {seed}")

    with Executor(2, progress=False) as executor, pytest.raises(ValueError, match="bad seed"):
        executor.map(episode, [0])


def test_a_chunked_map_calls_the_function_on_lists_and_keeps_item_order():
    calls = []

    def squares(seeds: list[int]) -> list[int]:
        calls.append(list(seeds))
        return [seed * seed for seed in seeds]

    mapped = Executor(progress=False).map(squares, [3, 1, 2, 5, 4], chunk=2)
    assert calls == [[3, 1], [2, 5], [4]]
    assert mapped.results == [9, 1, 4, 25, 16] and mapped.items == [3, 1, 2, 5, 4]
    for chunk in (0, 1.5, True):
        with pytest.raises(ValueError, match="chunk"):
            Executor(progress=False).map(squares, [1], chunk=chunk)


@pytest.mark.ray
def test_a_chunked_map_on_ray_spreads_over_the_workers_and_loses_whole_chunks(ray_session):
    def episodes(seeds: list[int]) -> list[int]:
        if 4 in seeds:
            os._exit(1)
        return [seed + 100 for seed in seeds]

    with Executor(2, progress=False, max_retries=0) as executor:
        spread = executor.map(lambda seeds: [len(seeds)] * len(seeds), range(4), chunk=4)
        mapped = executor.map(episodes, range(6), chunk=2)
    assert spread.results == [2, 2, 2, 2]  # two tasks of two: both workers busy
    assert mapped.results == [100, 101, 102, 103] and mapped.lost == [4, 5]


@pytest.mark.parametrize("cpus", [-1, float("inf"), float("nan"), True, "1"])
def test_a_bad_task_cpu_count_is_refused(cpus):
    with pytest.raises(ValueError, match="^task_cpus: must be a finite number >= 0"):
        Executor(2, progress=False, task_cpus=cpus)
