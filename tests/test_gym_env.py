"""The Gymnasium single-agent environments: registration, scripted others (the checkers:
tests/test_checkers.py)."""

import gymnasium as gym
import numpy as np
import pytest

import pcc_envs  # noqa: F401  (registers the ids)

IDS = ("pcc_envs/UnicycleNav-v0", "pcc_envs/QuadrotorNav-v0")


@pytest.mark.parametrize("env_id", IDS)
def test_episode_runs_to_the_end_and_is_seeded(env_id):
    def rollout(seed):
        env = gym.make(env_id, max_steps=50)
        obs, info = env.reset(seed=seed)
        env.action_space.seed(seed)
        trace = [obs]
        done = False
        while not done:
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            trace.append(obs)
            done = terminated or truncated
        return np.array(trace), info, env

    first, info, env = rollout(4)
    second, _, _ = rollout(4)
    np.testing.assert_array_equal(first, second)
    assert len(first) <= 51 and {"collided", "goal_reached", "state"} <= set(info)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.action_space.sample())


def test_accessors_delegate_to_robot_0():
    env = gym.make("pcc_envs/UnicycleNav-v0").unwrapped
    env.reset(seed=0)
    inner = env.parallel_env
    np.testing.assert_array_equal(env.belief().mean, inner.belief("robot_0").mean)
    np.testing.assert_array_equal(env.goal(), inner.goal("robot_0"))
    names = [nb.name for nb in env.neighbour_predictions(5)]
    assert names == ["robot_1", "robot_2", "obstacle_0", "obstacle_1"]
    np.testing.assert_allclose(env.action_to_input(env.input_to_action([0.2, 0.1])), [0.2, 0.1])
    env.publish_plan(np.zeros((6, 2)), np.broadcast_to(np.eye(2), (6, 2, 2)))
    assert env.model.name == "unicycle" and env.robot_radius == 0.2 and env.dt == 0.1


def test_scripted_robots_reach_their_goals_when_alone():
    env = gym.make("pcc_envs/QuadrotorNav-v0", n_obstacles=0, arena_size=4.0).unwrapped
    env.reset(seed=2)
    hover = env.input_to_action(env.model.fallback_input)
    for _ in range(300):
        *_, terminated, truncated, _ = env.step(hover)
        if terminated or truncated or len(env.parallel_env.agents) == 1:
            break
    assert env.parallel_env.agents == ["robot_0"]
    assert env.parallel_env.history().reached.tolist() == [False, True, True]
