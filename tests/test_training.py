"""``pcc train``: smoke run, run-directory contents, checkpoint round trip, resume, config."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents.run import RunSpec
from pcc.cli import main
from train.config import default_values, load_config
from train.training import TrainOptions, find_checkpoint, train

TINY = {"n_copies": 2, "n_steps": 64, "batch_size": 256, "n_epochs": 2, "net_arch": [32, 32],
        "normalize_observations": True,
        "checkpoint_freq": 1024, "env": {"max_steps": 40}}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A 4096-step training run through the CLI (4 unicycles, random scenario)."""
    out = tmp_path_factory.mktemp("run")
    config = out / "tiny.json"
    config.write_text(json.dumps(TINY))
    assert main(["train", "--timesteps", "4096", "--seed", "3", "--out", str(out),
                 "--config", str(config), "--no-progress"]) == 0
    return out


def test_smoke_run_writes_the_run_directory(run_dir):
    assert (run_dir / "model.zip").is_file() and (run_dir / "learning_curve.png").is_file()
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == [
        "ppo_1024_steps.zip", "ppo_2048_steps.zip", "ppo_3072_steps.zip", "ppo_4096_steps.zip"]
    assert list((run_dir / "tb").rglob("events.out.tfevents.*"))
    summary = json.loads((run_dir / "training.json").read_text())
    assert summary["timesteps"] == 4096 and summary["env"]["filter"] is None
    assert summary["env"]["env_options"] == {"max_steps": 40}
    assert summary["env_steps_per_s"] > 0 and summary["agent_steps"] <= 4096
    history = json.loads((run_dir / "history.json").read_text())
    assert [row["timesteps"] for row in history] == [512 * k for k in range(1, 9)]
    assert sum(row["agent_episodes"] for row in history) > 0  # max_steps 40 ends episodes
    assert all(row["intervention_rate"] is None for row in history)


def test_checkpoint_round_trip_keeps_parameters_and_masking(run_dir, tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.buffers import RolloutBuffer

    from train.masked_ppo import MaskedPPO, MaskedRolloutBuffer

    checkpoint = find_checkpoint(run_dir)
    assert checkpoint.name == "ppo_4096_steps.zip"
    model = MaskedPPO.load(checkpoint, device="cpu")
    assert isinstance(model.rollout_buffer, MaskedRolloutBuffer) and model.num_timesteps == 4096
    model.save(tmp_path / "again.zip")
    plain = PPO.load(tmp_path / "again.zip", device="cpu")  # a plain SB3 PPO file
    assert type(plain.rollout_buffer) is RolloutBuffer
    for name, tensor in model.policy.state_dict().items():
        np.testing.assert_array_equal(tensor.numpy(), plain.policy.state_dict()[name].numpy())


def test_ppo_policy_acts_like_the_saved_model(run_dir):
    from stable_baselines3 import PPO

    from agents.ppo import PPOPolicy

    env = RunSpec().make_env()
    observations, _ = env.reset(seed=0)
    actions = PPOPolicy(run_dir).act(observations, env)
    expected, _ = PPO.load(run_dir / "model.zip", device="cpu").predict(
        np.stack(list(observations.values())), deterministic=True)
    assert list(actions) == env.agents
    np.testing.assert_array_equal(np.stack(list(actions.values())), expected)
    with pytest.raises(FileNotFoundError, match="model.zip"):
        PPOPolicy(run_dir / "checkpoints")


@pytest.mark.parametrize("threads", [None, 1, 2])
def test_ppo_policy_acts_on_its_own_threads_and_restores_the_process_setting(run_dir, threads):
    import torch

    from agents.ppo import PPOPolicy

    env = RunSpec().make_env()
    observations, _ = env.reset(seed=0)
    before = torch.get_num_threads()
    seen = []
    policy = PPOPolicy(run_dir, torch_threads=threads)
    predict = policy.model.predict

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return predict(*args, **kwargs)

    policy.model.predict = spy
    actions = policy.act(observations, env)
    assert seen == [before if threads is None else threads]
    assert torch.get_num_threads() == before
    expected = PPOPolicy(run_dir, torch_threads=None).act(observations, env)
    for agent in expected:
        np.testing.assert_array_equal(actions[agent], expected[agent])


@pytest.mark.parametrize("threads", [0, 1.5, True, "1"])
def test_ppo_policy_refuses_bad_thread_counts(run_dir, threads):
    from agents.ppo import PPOPolicy

    with pytest.raises(ValueError, match="torch_threads"):
        PPOPolicy(run_dir, torch_threads=threads)


def test_resume_continues_from_the_latest_checkpoint(run_dir, tmp_path):
    out = tmp_path / "resumed"
    out.mkdir()
    (out / "history.json").write_text((run_dir / "history.json").read_text())
    options = TrainOptions(env=RunSpec(), timesteps=5120, seed=3, out=out,
                           config=load_config(**TINY), resume=run_dir, progress=False)
    summary = train(options)
    assert summary["resumed_from"].endswith("ppo_4096_steps.zip")
    assert summary["timesteps"] == 5120 and summary["session_timesteps"] == 1024
    history = json.loads((out / "history.json").read_text())
    assert [row["timesteps"] for row in history][-3:] == [4096, 4608, 5120]
    assert history[-1]["wall_time_s"] > history[-3]["wall_time_s"]


def test_find_checkpoint_rejects_a_directory_without_checkpoints(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        find_checkpoint(tmp_path)


def test_default_config_round_trips_and_bad_values_name_the_field(tmp_path):
    config = load_config()
    assert config.to_dict() == {**default_values(), "net_arch": list(config.net_arch)}
    path = tmp_path / "c.json"
    path.write_text(json.dumps(config.to_dict()))
    assert load_config(path) == config
    with pytest.raises(ValueError, match="^n_stepz: unknown"):
        load_config(n_stepz=3)
    with pytest.raises(ValueError, match="^gamma:"):
        load_config(gamma=1.5)
    with pytest.raises(ValueError, match="^activation:"):
        load_config(activation="sigmoid")


def test_proximity_penalty_grows_as_robots_close_in():
    from train.shaping import ProximityPenalty

    swap = RunSpec(scenario="swap", n_agents=2)  # head-on at full speed: they meet and collide
    plain, shaped = swap.make_env(), ProximityPenalty(swap.make_env(), weight=0.5, distance=0.3)
    plain.reset(seed=4)
    shaped.reset(seed=4)
    penalties = []
    while plain.agents:
        actions = {a: np.array([1.0, 0.0], np.float32) for a in plain.agents}
        _, rewards, _, _, infos = plain.step(actions)
        _, shaped_rewards, _, _, _ = shaped.step(actions)
        for agent, reward in rewards.items():
            gap = infos[agent]["min_clearance"]
            penalties.append(reward - shaped_rewards[agent])
            assert penalties[-1] == pytest.approx(0.5 * max(0.0, 1.0 - gap / 0.3))
    assert penalties[0] == 0 and max(penalties) >= 0.5 * (1 - 0.05 / 0.3)


def test_observation_norm_merges_moments_and_counts_real_transitions(run_dir):
    import torch
    from gymnasium import spaces
    from stable_baselines3 import PPO

    from agents.ppo import RunningObservationNorm

    norm = RunningObservationNorm(spaces.Box(-np.inf, np.inf, (3,), np.float32))
    data = np.random.default_rng(0).normal([1.0, -2.0, 5.0], [0.5, 2.0, 0.1], size=(300, 3))
    for chunk in np.split(data, [10, 150]):
        norm.update(chunk)
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.var.numpy(), data.var(0), rtol=1e-5)
    features = norm(torch.as_tensor(data, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(features.mean(0), 0.0, atol=1e-4)

    extractor = PPO.load(run_dir / "model.zip", device="cpu").policy.features_extractor
    assert isinstance(extractor, RunningObservationNorm)
    summary = json.loads((run_dir / "training.json").read_text())
    assert int(extractor.count) == summary["agent_steps"]  # padding is not counted



@pytest.mark.parametrize("workers", [0, -1, 1.5, True])
def test_train_refuses_a_bad_worker_count(workers, tmp_path):
    with pytest.raises(ValueError, match="workers: must be an integer >= 1"):
        TrainOptions(env=RunSpec(), timesteps=8, seed=0, out=tmp_path,
                     config=load_config(None), workers=workers)
    if workers == 0:
        assert main(["train", "--workers", "0", "--timesteps", "8", "--out",
                     str(tmp_path / "run")]) == 2


def test_env_variants_give_each_copy_its_variant():
    from train.training import _vec_env

    config = load_config(**{**TINY, "n_copies": 3,
                            "env_variants": [{"n_obstacles": 1}, {"n_obstacles": 5}]})
    options = TrainOptions(env=RunSpec(), timesteps=64, seed=0, out=Path("unused"),
                           config=config, progress=False)
    venv = _vec_env(options, RunSpec(env_options={"max_steps": 40}))
    try:
        configs = venv.get_attr("config", indices=[0, 4, 8])  # the first slot of each copy
    finally:
        venv.close()
    assert [c.n_obstacles for c in configs] == [1, 5, 1]  # copy k: variant k % 2
    assert all(c.max_steps == 40 for c in configs)  # on top of the run's env options


def test_env_variants_are_validated_at_the_boundary():
    with pytest.raises(ValueError, match="^env_variants: must be a list"):
        load_config(env_variants={"n_obstacles": 2})
    with pytest.raises(ValueError, match=r"^env_variants: \['n_agents'\]"):
        load_config(env_variants=[{"n_agents": 3}])
    config = load_config(env_variants=[{"n_obstacles": -1}])
    with pytest.raises(ValueError, match="n_obstacles"):
        TrainOptions(env=RunSpec(), timesteps=64, seed=0, out=Path("unused"), config=config)
    clash = load_config(env_variants=[{"n_obstacles": 2}])
    with pytest.raises(ValueError, match=r"^env: \['n_obstacles'\]"):
        TrainOptions(env=RunSpec(env_options={"n_obstacles": 4}), timesteps=64, seed=0,
                     out=Path("unused"), config=clash)
