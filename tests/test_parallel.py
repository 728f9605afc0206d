"""``experiments.parallel``: the same numbers on 1, 2 and 8 workers; killed workers retried; lost
episodes counted; everything without Ray when it is not installed."""

from __future__ import annotations

import os
import sys
from dataclasses import replace

import pytest

from agents.run import RunSpec
from experiments.evaluation import run_episodes
from experiments.parallel import Executor, map_seeded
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
