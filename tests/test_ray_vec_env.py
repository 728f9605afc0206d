"""RayVecEnv: env copies in Ray actors behave as the in-process ParallelVecEnv, PPO included."""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

from agents.run import RunSpec  # noqa: E402
from safety_filter.config import FilterConfig  # noqa: E402
from train.masked_ppo import MaskedPPO  # noqa: E402
from train.ray_vec_env import ActorLost, RayVecEnv  # noqa: E402
from train.training import training_env  # noqa: E402
from train.vec_env import ParallelVecEnv  # noqa: E402

# tests reserve a fraction of a CPU per actor, so they run on whatever the shared instance has
CPUS = 0.25
PLAIN = RunSpec(model="unicycle", n_agents=2, scenario="random", env_options={"max_steps": 12})
FILTERED = PLAIN.replace(filter=FilterConfig(), env_options={"max_steps": 16})


@pytest.fixture(scope="module")
def ray_instance(request):
    """The session's shared local Ray (``ray_local`` of conftest.py when there is one), else
    one started here for this module (and shut down after it); never shuts down another's."""
    try:
        request.getfixturevalue("ray_local")
    except pytest.FixtureLookupError:
        pass
    if ray.is_initialized():
        yield
        return
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", configure_logging=True)
    try:
        yield
    finally:
        ray.shutdown()


def rollout(venv, seed: int, n_steps: int) -> list[np.ndarray]:
    """Observations, rewards, dones and acting masks of ``n_steps`` seeded random steps."""
    rng = np.random.default_rng(seed)
    venv.seed(seed)
    trace = [venv.reset()]
    for _ in range(n_steps):
        actions = rng.uniform(-1, 1, (venv.num_envs, *venv.action_space.shape))
        obs, rewards, dones, _ = venv.step(actions)
        trace += [obs, rewards, dones, venv.acting_mask.copy()]
    return trace


@pytest.mark.parametrize("transport", ["socket", "ray"])
def test_actors_match_in_process_rollouts_and_attribute_access(ray_instance, transport):
    fns = [PLAIN.make_env] * 3
    local = ParallelVecEnv(fns)
    expected = rollout(local, seed=5, n_steps=30)  # max_steps 12: auto-resets on the way
    venv = RayVecEnv(fns, workers=2, cpus_per_worker=CPUS, transport=transport)
    try:
        assert venv.transports == [transport] * 2
        assert venv.workers == 2 and len(set(venv.worker_pids())) == 2  # copies 0, 2 share one
        assert venv.num_envs == 6 and venv.observation_space == local.observation_space
        got = rollout(venv, seed=5, n_steps=30)
        assert len(got) == len(expected)
        for a, b in zip(expected, got, strict=True):
            np.testing.assert_array_equal(a, b)
        assert venv.env_steps == local.env_steps and venv.agent_steps == local.agent_steps
        assert venv.get_attr("possible_agents", indices=[0, 5]) == [["robot_0", "robot_1"]] * 2
        venv.set_attr("render_mode", "rgb_array", indices=[2])
        assert venv.get_attr("render_mode") == [None, None, "rgb_array", "rgb_array", None, None]
        with pytest.raises(AttributeError):  # the actor's error, as its own type
            venv.get_attr("no_such_attribute")
        np.testing.assert_array_equal(rollout(venv, seed=5, n_steps=3)[0], expected[0])
    finally:
        venv.close()
        local.close()
    assert ray.is_initialized()  # not started by the VecEnv, so not shut down by it


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.parametrize("transport", ["socket", "ray"])
def test_a_dead_actor_raises_actor_lost(ray_instance, transport):
    venv = RayVecEnv([PLAIN.make_env] * 2, workers=2, cpus_per_worker=CPUS, transport=transport)
    try:
        venv.reset()
        pid = venv.worker_pids()[1]
        ray.kill(venv._actors[1])  # asynchronous: wait for the process to be gone
        deadline = time.monotonic() + 30
        while _running(pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        with pytest.raises(ActorLost, match="the Ray actor of env copy 1 died") as lost:
            venv.step(np.zeros((venv.num_envs, *venv.action_space.shape)))
        assert isinstance(lost.value.__cause__, ray.exceptions.RayActorError)
    finally:
        venv.close()  # closes the live copy; the dead one is gone already
    assert venv._actors == []


def test_factory_error_is_raised_and_actors_are_released(ray_instance):
    with pytest.raises(ValueError, match="max_steps"):
        RayVecEnv([PLAIN.make_env, PLAIN.replace(env_options={"max_steps": 0}).make_env],
                  cpus_per_worker=CPUS)
    with pytest.raises(ValueError, match="workers"):
        RayVecEnv([PLAIN.make_env], workers=0)
    with pytest.raises(ValueError, match="env_fns"):
        RayVecEnv([])
    with pytest.raises(ValueError, match="transport"):
        RayVecEnv([PLAIN.make_env], transport="pipe")
    with pytest.raises(ValueError, match="exceed the Ray cluster"):
        RayVecEnv([PLAIN.make_env] * 2, cpus_per_worker=1e6)


class _Recorder(BaseCallback):
    """Each rollout's buffer arrays and the episode returns seen so far."""

    def __init__(self) -> None:
        super().__init__()
        self.rollouts: list[dict[str, np.ndarray]] = []
        self.infos: list[dict] = []

    def _on_step(self) -> bool:
        self.infos.extend(self.locals["infos"])
        return True

    def _on_rollout_end(self) -> None:
        buffer = self.model.rollout_buffer
        self.rollouts.append({
            name: np.array(getattr(buffer, name), copy=True)
            for name in ("observations", "actions", "rewards", "episode_starts", "values",
                         "log_probs", "advantages", "returns", "valid")})
        self.rollouts[-1]["episodes"] = np.array([(e["r"], e["l"])
                                                  for e in self.model.ep_info_buffer])


def _learn(venv) -> tuple[_Recorder, np.ndarray, list]:
    recorder = _Recorder()
    model = MaskedPPO("MlpPolicy", venv, n_steps=24, batch_size=48, n_epochs=2, seed=11,
                      device="cpu", policy_kwargs={"net_arch": [16, 16]})
    try:
        model.learn(3 * 24 * venv.num_envs, callback=recorder)
    finally:
        venv.close()
    params = np.concatenate([p.detach().numpy().ravel() for p in model.policy.parameters()])
    return recorder, params, recorder.infos


def test_same_seed_same_masked_ppo_learning_curve_with_the_filter(ray_instance):
    """Three rollouts of 3 copies x 2 filtered unicycles (on 2 actors: copies 0 and 2 step in
    lockstep on one): buffers, episodes and the final parameters of the Ray run equal the
    in-process run's (all three copies in lockstep) bit for bit."""
    factory = functools.partial(training_env, FILTERED, 0.1, 0.3)
    local, local_params, local_infos = _learn(ParallelVecEnv([factory] * 3,
                                                             success_key="goal_reached"))
    remote, remote_params, remote_infos = _learn(
        RayVecEnv([factory] * 3, workers=2, success_key="goal_reached", cpus_per_worker=CPUS))
    assert len(local.rollouts) == len(remote.rollouts) == 3
    for a, b in zip(local.rollouts, remote.rollouts, strict=True):
        assert a.keys() == b.keys()
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert len(local.rollouts[-1]["episodes"]) > 0  # max_steps 16: episodes did end
    np.testing.assert_array_equal(local_params, remote_params)
    # the filter ran in the actors and its infos came back
    reports = [[info["filter"] for info in infos if "filter" in info]
               for infos in (local_infos, remote_infos)]
    assert len(reports[0]) == len(reports[1]) > 0
    for a, b in zip(*reports, strict=True):
        assert (a["status"], a["correction_norm"]) == (b["status"], b["correction_norm"])
        np.testing.assert_array_equal(a["plan_inputs"], b["plan_inputs"])
    assert any(report["correction_norm"] > 0 for report in reports[1])


_TWO_NODES = """
import numpy as np, ray
from ray.cluster_utils import Cluster
from agents.run import RunSpec
from train.ray_vec_env import RayVecEnv
from train.vec_env import ParallelVecEnv

def rollout(venv, seed, n):
    rng = np.random.default_rng(seed); venv.seed(seed); trace = [venv.reset()]
    for _ in range(n):
        obs, rewards, dones, _ = venv.step(rng.uniform(-1, 1, (venv.num_envs, 2)))
        trace += [obs, rewards, dones]
    return trace

# a head node without CPUs (the driver's) and a worker node: the actors must run on the other
cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
cluster.add_node(num_cpus=2)
ray.init(address=cluster.address, logging_level="ERROR")
spec = RunSpec(model="unicycle", n_agents=2, scenario="random", env_options={"max_steps": 12})
venv = RayVecEnv([spec.make_env] * 2, workers=2, transport="socket")
node = lambda actor: __import__("ray").get_runtime_context().get_node_id()
nodes = set(ray.get([a.__ray_call__.remote(node) for a in venv._actors]))
driver = ray.get_runtime_context().get_node_id()
remote = rollout(venv, 3, 20)
venv.close()
local = rollout(ParallelVecEnv([spec.make_env] * 2), 3, 20)
print("transports", venv.transports, "other node", driver not in nodes and len(nodes) == 1,
      "same", all(np.array_equal(a, b) for a, b in zip(remote, local, strict=True)))
ray.shutdown()
cluster.shutdown()
"""


def test_actors_on_another_node_step_over_the_socket_as_in_process(tmp_path):
    # two Ray nodes (raylets) on this machine, in a fresh process so the shared instance of
    # the other tests stays as it is; across machines only the addresses differ
    script = tmp_path / "two_nodes.py"
    script.write_text(_TWO_NODES)
    env = {**os.environ, "RAY_worker_niceness": "0"}
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                            timeout=600, env=env, cwd=os.getcwd())
    assert result.returncode == 0, result.stderr[-3000:]
    assert "transports ['socket', 'socket'] other node True same True" in result.stdout


def test_bench_ppo_adds_the_ray_row_with_workers(ray_instance, capsys):
    from pcc.cli import main

    assert main(["bench", "ppo", "--agents", "2", "--timesteps", "64", "--workers", "2",
                 "--env", "max_steps=10", "--json", "--no-progress"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert set(rows) == {"no_filter", "filter", "filter_ray", "slowdown", "filtered_share",
                         "ray_speedup", "filtered_ray_share", "repeats"}
    assert rows["filter_ray"]["workers"] == 2
    assert rows["filter_ray"]["timesteps"] == rows["filter"]["timesteps"]  # one rollout at least
    assert rows["ray_speedup"] == pytest.approx(
        rows["filter_ray"]["env_steps_per_s"] / rows["filter"]["env_steps_per_s"])
    assert ray.is_initialized()  # the session's Ray, used and left running


def test_importing_train_does_not_import_ray():
    code = ("import sys, train, train.vec_env, train.ray_vec_env, train.training, "
            "train.masked_ppo; assert 'ray' not in sys.modules, 'ray imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_rllib_trains_shared_ppo_on_the_filtered_env_and_reads_filter_infos(ray_instance):
    """One RLlib PPO iteration (new API stack, one policy for both robots) on
    ``ParallelPettingZooEnv(SafetyFilterWrapper(...))``; skipped without ``ray[rllib]``."""
    pytest.importorskip("ray.rllib")
    from train.rllib_env import SHARED_POLICY, make_env, ppo_config

    env_config = {"model": "unicycle", "n_agents": 2, "scenario": "random",
                  "env_options": {"max_steps": 25}}
    env = make_env(env_config)
    obs, _ = env.reset(seed=0)
    assert sorted(obs) == ["robot_0", "robot_1"]
    _, _, _, _, infos = env.step({agent: np.ones(2, np.float32) for agent in obs})
    assert {"correction_norm", "fallback"} <= set(infos["robot_0"]["filter"])
    env.close()
    algo = ppo_config(env_config, num_env_runners=1, train_batch_size=200, minibatch_size=100,
                      num_epochs=1, seed=0).build_algo()
    try:
        result = algo.train()
        module = algo.get_module(SHARED_POLICY)
    finally:
        algo.stop()
    assert module is not None and list(algo.config.policies) == [SHARED_POLICY]
    runners = result["env_runners"]
    assert runners["num_env_steps_sampled_lifetime"] >= 200
    assert runners["filter_correction_norm"] >= 0
    assert 0 <= runners["filter_fallback_rate"] <= 1
    assert runners["filter_robot_steps"] > 0  # episodes of max_steps 25 ended
    assert np.isfinite(runners["episode_return_mean"])
    assert SHARED_POLICY in result["learners"]
