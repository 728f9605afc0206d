"""Rendering: headless rgb_array frames, the human path, trajectory PNGs, video recording."""

import gymnasium as gym
import matplotlib
import numpy as np
import pytest

import pcc_envs
from pcc_envs.rendering import plot_trajectories


@pytest.mark.parametrize("model", ["unicycle", "quadrotor"])
@pytest.mark.parametrize("scenario", ["swap", "crossing", "random"])
def test_rgb_array_frames(model, scenario):
    env = pcc_envs.parallel_env(model=model, scenario=scenario, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(3):
        env.step({a: np.zeros(env.model.input_dim) for a in env.agents})
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape == first.shape and frame.std() > 0
    # quadrotors get a top and a side view side by side
    assert (frame.shape[1] > frame.shape[0]) == (model == "quadrotor")
    env.close()


def test_render_without_mode_warns_and_returns_none():
    env = pcc_envs.parallel_env()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


def test_human_mode_runs_headless(monkeypatch):
    import matplotlib.pyplot as plt

    monkeypatch.setattr(plt, "pause", lambda interval: None)
    backend = matplotlib.get_backend()
    plt.switch_backend("Agg")
    try:
        env = pcc_envs.parallel_env(render_mode="human")
        env.reset(seed=0)
        env.step({a: np.zeros(2) for a in env.agents})
        env.close()
    finally:
        plt.ioff()
        plt.switch_backend(backend)


@pytest.mark.parametrize("model", ["unicycle", "quadrotor"])
def test_plot_trajectories_saves_a_png(tmp_path, model):
    env = pcc_envs.parallel_env(model=model, scenario="random", n_agents=3)
    env.reset(seed=1)
    for _ in range(20):
        if not env.agents:
            break
        env.step({a: np.full(env.model.input_dim, 0.2) for a in env.agents})
    history = env.history()
    assert history.true_positions.shape == (history.steps + 1, 3, env.model.position_dim)
    path = plot_trajectories(history, tmp_path / "figures" / "episode.png", ellipse_every=5)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_record_video_on_the_gym_env(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(
        gym.make("pcc_envs/UnicycleNav-v0", render_mode="rgb_array", max_steps=10),
        str(tmp_path),
        episode_trigger=lambda episode: True,
    )
    env.reset(seed=0)
    done = False
    while not done:
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    assert list(tmp_path.glob("*.mp4"))
