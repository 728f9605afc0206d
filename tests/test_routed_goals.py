"""``agents.routed_goals``: goal blocks along the routes, the wrapper, and PPO trained on them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents.routed_goals import RoutedGoals, routed_observations
from agents.routing import Router
from agents.run import RunSpec
from pcc.cli import main
from pcc_envs.observations import observation_layout

CLUTTER = RunSpec(env_options={"n_obstacles": 8, "max_steps": 30})


def blocked_reset(spec: RunSpec) -> tuple[object, dict, int]:
    """An env reset to the first seed (from 0) where some robot's straight way is blocked."""
    env = spec.make_env()
    for seed in range(50):
        observations, _ = env.reset(seed=seed)
        base = env.unwrapped
        means = np.array([base.belief(a).mean for a in base.agents])
        goals = np.array([base.goal(a) for a in base.agents])
        if np.any(Router().aims(base, means, goals) != goals):
            return env, observations, seed
    raise AssertionError("no blocked start in 50 seeds")


def test_blocked_robots_see_the_vector_to_their_aim_and_the_others_are_unchanged():
    env, observations, _ = blocked_reset(CLUTTER)
    base = env.unwrapped
    layout = observation_layout("unicycle", base.config.k_nearest)
    routed = routed_observations(observations, env, Router())
    aims = Router().aims(base, np.array([base.belief(a).mean for a in base.agents]),
                         np.array([base.goal(a) for a in base.agents]))
    changed = 0
    for agent, aim in zip(base.agents, aims, strict=True):
        mean = base.belief(agent).mean
        if np.array_equal(aim, base.goal(agent)):
            np.testing.assert_array_equal(routed[agent], observations[agent])
            continue
        changed += 1
        # the goal block is the aim in the body frame: rotate it back into the world frame
        c, s = np.cos(mean[2]), np.sin(mean[2])
        body = routed[agent][layout["goal"]]
        world = mean[:2] + np.array([c * body[0] - s * body[1], s * body[0] + c * body[1]])
        np.testing.assert_allclose(world, aim, atol=1e-5)
        direction = routed[agent][layout["goal_direction"]]
        np.testing.assert_allclose(direction, body / np.linalg.norm(body), atol=1e-6)
        rest = np.ones(len(routed[agent]), dtype=bool)
        rest[layout["goal"]] = rest[layout["goal_direction"]] = False
        np.testing.assert_array_equal(routed[agent][rest], observations[agent][rest])
    assert changed >= 1


def test_quadrotors_are_left_alone():
    env = RunSpec(model="quadrotor", env_options={"n_obstacles": 8}).make_env()
    observations, _ = env.reset(seed=0)
    assert routed_observations(observations, env, Router()) is observations


def test_the_wrapper_routes_every_observation_of_the_episode():
    env, _, seed = blocked_reset(CLUTTER)
    wrapped = RoutedGoals(CLUTTER.make_env())
    observations, _ = wrapped.reset(seed=seed)
    bare, _ = env.reset(seed=seed)
    router = Router()
    for _ in range(5):
        expected = routed_observations(bare, env, router)
        for agent in env.unwrapped.agents:
            np.testing.assert_array_equal(observations[agent], expected[agent])
        actions = {a: np.array([0.5, 0.2], dtype=np.float32) for a in wrapped.agents}
        observations, *_ = wrapped.step(actions)
        bare, *_ = env.step(actions)


def test_ppo_trained_on_routed_observations_acts_on_them(tmp_path, capsys):
    config = tmp_path / "c.json"
    config.write_text(json.dumps({
        "n_copies": 1, "n_steps": 32, "batch_size": 32, "n_epochs": 1, "net_arch": [16],
        "route_observations": True, "env": {"max_steps": 10, "n_obstacles": 8}}))
    out = tmp_path / "run"
    assert main(["train", "--timesteps", "32", "--seed", "2", "--out", str(out), "--config",
                 str(config), "--no-progress"]) == 0
    from agents.ppo import PPOPolicy

    policy = PPOPolicy(out)
    assert policy.route_observations
    env, observations, _ = blocked_reset(CLUTTER)
    routed = routed_observations(observations, env, Router())
    actions = policy.act(observations, env)
    for agent, action in actions.items():
        expected, _ = policy.model.predict(routed[agent][None], deterministic=True)
        np.testing.assert_allclose(action, expected[0], atol=1e-6)
    with pytest.raises(ValueError, match="routed observations"):
        policy.act(observations)
    # resuming it without the flag would feed it unrouted observations: refused
    plain = json.loads(config.read_text()) | {"route_observations": False}
    config.write_text(json.dumps(plain))
    assert main(["train", "--timesteps", "64", "--seed", "2", "--out", str(tmp_path / "more"),
                 "--config", str(config), "--resume", str(out / "model.zip"),
                 "--no-progress"]) == 2
    assert "pcc: route_observations: the checkpoint" in capsys.readouterr().err
