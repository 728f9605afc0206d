"""``train.imitation``: DAgger collection, behaviour cloning, cloning steps in PPO, pcc train."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch
from stable_baselines3.common.logger import configure

from agents.goal_seeking import GoalSeeking
from agents.mpc_only import MPCOnly
from agents.run import RunSpec
from pcc.cli import main
from train import imitation
from train.config import load_config
from train.masked_ppo import MaskedPPO
from train.vec_env import ParallelVecEnv

SHORT = RunSpec(env_options={"max_steps": 25})


def fresh_model(seed: int = 0) -> MaskedPPO:
    config = load_config(net_arch=[64, 64], n_steps=64, batch_size=64)
    return MaskedPPO("MlpPolicy", ParallelVecEnv([SHORT.make_env]), seed=seed, device="cpu",
                     **config.ppo_kwargs())


def goal_seeking(spec: RunSpec) -> imitation.Source:
    return lambda: (spec.make_env(), GoalSeeking())


def assert_labels(data: imitation.Demonstrations, observations: dict, expected: dict) -> None:
    """Every robot's row at ``observations`` is labelled with its ``expected`` action."""
    for agent, obs in observations.items():
        rows = np.flatnonzero(np.all(data.observations == obs, axis=1))
        assert len(rows) == 1, agent
        np.testing.assert_allclose(data.actions[rows[0]], np.clip(expected[agent], -1, 1),
                                   atol=1e-5)


def test_collect_labels_every_live_robot_step_and_is_seeded():
    env = SHORT.make_env()
    first = imitation.collect([goal_seeking(SHORT)], episodes=2, seed=5)
    again = imitation.collect([goal_seeking(SHORT)], episodes=2, seed=5)
    assert 2 * 4 <= len(first) <= 2 * 4 * 25  # every robot, at most max_steps each
    assert first.observations.shape == (len(first), env.observation_space("robot_0").shape[0])
    assert first.actions.shape == (len(first), 2) and np.all(np.abs(first.actions) <= 1)
    np.testing.assert_array_equal(first.observations, again.observations)
    np.testing.assert_array_equal(first.actions, again.actions)
    assert first.stats[0]["samples"] == len(first) and first.stats[0]["episodes"] == 2
    # the labels are the expert's actions at the recorded observations
    env.reset(seed=imitation.imitation_seed(5, 0, 0))
    obs, _ = env.reset(seed=imitation.imitation_seed(5, 0, 0))
    assert_labels(first, obs, GoalSeeking().act(obs, env))


def test_returns_are_discounted_sums_of_the_rewards():
    env = SHORT.make_env()
    gamma = 0.9
    data = imitation.collect([goal_seeking(SHORT)], episodes=1, seed=0, gamma=gamma)
    # replay: the same episode, one robot's rewards (one policy: its routes are planned once)
    obs, _ = env.reset(seed=imitation.imitation_seed(0, 0, 0))
    policy, rewards = GoalSeeking(), []
    policy.reset(imitation.imitation_seed(0, 0, 0))
    while env.agents:
        obs, r, *_ = env.step(policy.act({a: obs[a] for a in env.agents}, env))
        if "robot_0" in r:
            rewards.append(r["robot_0"])
    expected = sum(gamma**k * reward for k, reward in enumerate(rewards))
    assert data.returns[0] == pytest.approx(expected, rel=1e-5)


def test_dagger_round_executes_the_learner_but_records_expert_labels():
    def stand_still(observations: np.ndarray) -> np.ndarray:
        return np.tile([-1.0, 0.0], (len(observations), 1))  # v = v_min = 0

    data = imitation.collect([goal_seeking(SHORT)], episodes=1, seed=1, round_index=1,
                             learner=stand_still, learner_probability=1.0)
    assert len(data) == 4 * 25  # nobody moves: every robot times out
    assert data.stats[0]["goal_rate"] == 0.0
    positions = data.observations[:25, :2]  # robot_0's trajectory: its belief moves by noise
    assert np.max(np.linalg.norm(positions - positions[0], axis=1)) < 0.5  # driving: ~1.2 m
    assert np.mean(data.actions[:, 0]) > 0  # the expert would drive


def test_behaviour_cloning_fits_the_expert_on_its_data():
    data = imitation.collect([goal_seeking(SHORT)], episodes=6, seed=2)
    model = fresh_model()
    before = imitation.action_error(model.policy, data)
    losses = imitation.behaviour_clone(model.policy, data, epochs=60, batch_size=128,
                                       learning_rate=3e-3, seed=0)
    after = imitation.action_error(model.policy, data)
    assert losses[-1] < 0.2 * losses[0]
    assert after < 0.02 < before
    with torch.no_grad():
        values = model.policy.predict_values(torch.as_tensor(data.observations)).numpy().ravel()
    assert np.corrcoef(values, data.returns)[0, 1] > 0.8  # the critic learnt the returns


def test_each_dagger_round_fits_the_initial_network_afresh_on_the_aggregate():
    model = fresh_model()
    data, record = imitation.imitate(model.policy, [goal_seeking(SHORT)], rounds=2, episodes=2,
                                     beta=0.5, epochs=3, batch_size=64, learning_rate=1e-3,
                                     gamma=0.99, seed=4)
    assert record["rounds"][-1]["total_samples"] == len(data)
    refit = fresh_model()  # the same initial weights, fitted once on all the data
    imitation.behaviour_clone(refit.policy, data, epochs=3, batch_size=64, learning_rate=1e-3,
                              seed=4 * 1000 + 1)
    for name, tensor in model.policy.state_dict().items():
        torch.testing.assert_close(tensor, refit.policy.state_dict()[name], rtol=0, atol=0,
                                   msg=name)


def test_cloning_steps_after_each_ppo_update_pull_the_policy_to_the_demonstrations():
    data = imitation.collect([goal_seeking(SHORT)], episodes=3, seed=3)
    model = fresh_model()
    model.set_logger(configure(None, []))
    before = imitation.action_error(model.policy, data)
    model.set_demonstrations(data.observations, data.actions, coef=1.0, batches=200,
                             batch_size=128, seed=0)
    model._behaviour_cloning_steps()
    assert imitation.action_error(model.policy, data) < 0.3 * before
    unchanged = fresh_model()
    unchanged.set_logger(configure(None, []))
    unchanged.set_demonstrations(data.observations, data.actions, coef=0.0, batches=200,
                                 batch_size=128, seed=0)
    unchanged._behaviour_cloning_steps()  # coef 0: a no-op
    assert imitation.action_error(unchanged.policy, data) == pytest.approx(before)


def test_pcc_train_with_imitation_clones_mpc_only_then_fine_tunes(tmp_path):
    config = tmp_path / "c.json"
    config.write_text(json.dumps({
        "n_copies": 1, "n_steps": 64, "batch_size": 128, "n_epochs": 1, "net_arch": [32, 32],
        "imitation_rounds": 2, "imitation_episodes": 1, "bc_epochs": 20, "bc_coef": 1.0,
        "bc_aux_batches": 2, "env": {"max_steps": 15}}))
    out = tmp_path / "run"
    assert main(["train", "--timesteps", "256", "--seed", "4", "--out", str(out), "--config",
                 str(config), "--no-progress"]) == 0
    summary = json.loads((out / "training.json").read_text())
    record = summary["imitation"]
    assert [r["round"] for r in record["rounds"]] == [0, 1]
    assert [r["learner_probability"] for r in record["rounds"]] == [0.0, 0.5]
    assert record["samples"] == sum(r["samples"] for r in record["rounds"]) > 0
    assert summary["total_wall_time_s"] == pytest.approx(summary["wall_time_s"]
                                                         + record["wall_time_s"])
    with np.load(out / "demonstrations.npz") as saved:
        assert len(saved["observations"]) == record["samples"]
        actions, observations = saved["actions"], saved["observations"]
    assert np.all(np.abs(actions) <= 1)
    # round 0's labels are MPC-only's actions in the same seeded episode
    env = RunSpec(env_options={"max_steps": 15}).make_env()
    obs, _ = env.reset(seed=imitation.imitation_seed(4, 0, 0))
    expert = MPCOnly()
    assert_labels(imitation.Demonstrations(observations, actions, np.zeros(len(actions))), obs,
                  expert.act(obs, env))
    assert (out / "imitation.zip").is_file() and (out / "model.zip").is_file()


def test_imitation_keys_are_validated():
    assert load_config().imitation_rounds == 0  # the plain default trains PPO from scratch
    with pytest.raises(ValueError, match="^imitation_rounds:"):
        load_config(imitation_rounds=-1)
    with pytest.raises(ValueError, match="^imitation_beta:"):
        load_config(imitation_beta=1.5)
    with pytest.raises(ValueError, match="^bc_coef:"):
        load_config(bc_coef=-0.1)


def test_packaged_imitation_config_is_found_by_name(tmp_path):
    config = load_config("ppo_imitation")
    assert config.imitation_rounds > 0 and config.bc_coef > 0
    assert config.route_observations and len(config.env_variants) > 1
    with pytest.raises(FileNotFoundError, match="ppo_imitation"):
        load_config(tmp_path / "missing.json")


def test_same_seed_same_clone(tmp_path):
    config = tmp_path / "c.json"
    config.write_text(json.dumps({
        "n_copies": 1, "n_steps": 64, "batch_size": 64, "n_epochs": 1, "net_arch": [16],
        "imitation_rounds": 2, "imitation_episodes": 1, "bc_epochs": 3,
        "env": {"max_steps": 10}}))
    weights = []
    for name in ("a", "b"):
        out = tmp_path / name
        main(["train", "--timesteps", "64", "--seed", "7", "--out", str(out), "--config",
              str(config), "--no-progress"])
        model = MaskedPPO.load(out / "imitation.zip", device="cpu")
        weights.append(torch.cat([p.detach().flatten() for p in model.policy.parameters()]))
    assert torch.equal(weights[0], weights[1])
    assert json.loads((tmp_path / "a" / "training.json").read_text())["imitation"]["samples"] > 0


def test_collect_runs_episode_i_on_source_i_mod_len():
    sparse = SHORT.replace(env_options={"max_steps": 25, "n_obstacles": 0})
    dense = SHORT.replace(env_options={"max_steps": 25, "n_obstacles": 6})
    data = imitation.collect([goal_seeking(sparse), goal_seeking(dense)], episodes=3, seed=6)
    sparse, dense = sparse.make_env(), dense.make_env()
    for episode, env in ((0, sparse), (1, dense), (2, sparse)):
        obs, _ = env.reset(seed=imitation.imitation_seed(6, 0, episode))
        assert_labels(data, obs, GoalSeeking().act(obs, env))
    assert data.stats[0]["episodes"] == 3
    with pytest.raises(ValueError, match="^sources:"):
        imitation.collect([], episodes=1, seed=0)


def test_collection_side_by_side_gives_the_data_of_one_episode_at_a_time(monkeypatch):
    # a DAgger round with MPC-only experts on two variants: every episode's coins are its own,
    # and the experts of the episodes run together plan in one call per step
    import agents.mpc_only

    calls = []
    plan_together = agents.mpc_only.plan_together

    def counted(requests):
        calls.append(len(requests))
        return plan_together(requests)

    monkeypatch.setattr(agents.mpc_only, "plan_together", counted)
    short = RunSpec(env_options={"max_steps": 12})
    variants = [short, short.replace(env_options={"max_steps": 12, "n_obstacles": 0})]

    def source(spec: RunSpec) -> imitation.Source:
        return lambda: (spec.make_env(), MPCOnly())

    def learner(observations: np.ndarray) -> np.ndarray:
        return np.tanh(observations[:, :2])

    runs = []
    for together in (1, 3):
        calls.clear()
        runs.append(imitation.collect([source(v) for v in variants], episodes=5, seed=8,
                                      round_index=1, learner=learner, learner_probability=0.5,
                                      together=together))
        assert max(calls) == 4 * together  # the 4 robots of every episode running
    one, side_by_side = runs
    for name in ("observations", "actions", "returns"):
        np.testing.assert_array_equal(getattr(one, name), getattr(side_by_side, name), name)
    assert {k: v for k, v in one.stats[0].items() if k != "wall_time_s"} == {
        k: v for k, v in side_by_side.stats[0].items() if k != "wall_time_s"}
    with pytest.raises(ValueError, match="^together:"):
        imitation.collect([source(short)], episodes=1, seed=0, together=0)


@pytest.mark.ray
def test_collection_on_ray_workers_beside_actors_that_hold_every_cpu(ray_session):
    # pcc train --workers N: the env copies' actors hold the CPUs while DAgger collects, so
    # the collection's tasks reserve none; the data is that of the in-process collection
    from experiments.parallel import Executor

    def learner(observations: np.ndarray) -> np.ndarray:
        return np.tanh(observations[:, 2:4])

    def collect(executor: Executor | None) -> imitation.Demonstrations:
        return imitation.collect([goal_seeking(SHORT), goal_seeking(SHORT.replace(
            env_options={"max_steps": 25, "n_obstacles": 0}))], episodes=5, seed=9,
            round_index=2, learner=learner, learner_probability=0.75, together=2,
            executor=executor)

    alone = collect(None)

    class Holder:
        def ping(self) -> int:
            return 1

    holder = ray_session.remote(num_cpus=ray_session.cluster_resources()["CPU"])(Holder).remote()
    try:
        ray_session.get(holder.ping.remote())
        for _ in range(100):  # Ray's resource view lags behind the placement
            if ray_session.available_resources().get("CPU", 0.0) == 0.0:
                break
            time.sleep(0.1)
        assert ray_session.available_resources().get("CPU", 0.0) == 0.0
        with Executor(2, progress=False, task_cpus=0) as executor:
            on_ray = collect(executor)
    finally:
        ray_session.kill(holder)
    for name in ("observations", "actions", "returns"):
        np.testing.assert_array_equal(getattr(alone, name), getattr(on_ray, name), name)
    assert on_ray.stats[0]["lost_episodes"] == 0
    assert on_ray.stats[0]["goal_rate"] == alone.stats[0]["goal_rate"]


@pytest.mark.ray
def test_episodes_lost_with_their_workers_are_counted_and_the_round_goes_on(ray_session,
                                                                            tmp_path):
    import os

    from experiments.parallel import Executor

    marker = tmp_path / "died"

    def source() -> tuple:
        if not marker.exists():  # the first episode started anywhere kills its worker
            marker.write_text("once")
            os._exit(1)
        return SHORT.make_env(), GoalSeeking()

    with Executor(2, progress=False, max_retries=0, task_cpus=0) as executor:
        data = imitation.collect([source], episodes=3, seed=5, together=1, executor=executor)
    full = imitation.collect([goal_seeking(SHORT)], episodes=3, seed=5)
    assert data.stats[0]["lost_episodes"] == 1 and data.stats[0]["episodes"] == 3
    assert 0 < len(data) < len(full)
    kept = {row.tobytes() for row in data.observations}
    assert kept <= {row.tobytes() for row in full.observations}  # the others' own rows
