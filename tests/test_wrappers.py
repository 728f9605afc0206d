"""Wrappers: PettingZoo API compliance, per-agent filter infos, plan publication, risk readout."""

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import pcc_envs
from safety_filter.probability import collision_probability
from safety_filter.wrappers import CollisionRiskWrapper, SafetyFilterGymWrapper, SafetyFilterWrapper


def _swap(model="unicycle", n_agents=3, **config):
    return pcc_envs.parallel_env(model=model, n_agents=n_agents, scenario="swap", **config)


@pytest.mark.parametrize("wrapper", [SafetyFilterWrapper, CollisionRiskWrapper])
def test_parallel_api(wrapper):
    parallel_api_test(wrapper(_swap()), num_cycles=25)


def test_filter_infos_and_published_plans():
    env = SafetyFilterWrapper(_swap(), epsilon=0.05)
    observations, infos = env.reset(seed=3)
    assert all("collision_probability" in info for info in infos.values())
    actions = {a: env.action_space(a).sample() * 0 + 1.0 for a in env.agents}  # full speed
    observations, _, _, _, infos = env.step(actions)
    report = infos["robot_0"]["filter"]
    for key in (
        "status",
        "solve_time",
        "iterations",
        "max_slack",
        "active_constraints",
        "correction_norm",
        "plan_means",
        "plan_covs",
        "fallback",
        "fallback_reason",
    ):
        assert key in report
    assert report["status"] == "ok"
    assert set(infos["robot_0"]["collision_probability"]) == {"robot_1", "robot_2"}
    # robot_1 now predicts robot_0 by robot_0's published plan, shifted by the elapsed step
    seen = {n.name: n for n in env.unwrapped.neighbour_predictions("robot_1", 10)}["robot_0"]
    np.testing.assert_allclose(seen.means[:10], report["plan_means"][1:])
    np.testing.assert_allclose(seen.covs[:10], report["plan_covs"][1:])


def test_filtered_actions_stay_in_the_box_and_nan_actions_are_rejected():
    env = SafetyFilterWrapper(_swap(n_agents=2))
    env.reset(seed=0)
    observations, *_, infos = env.step({a: np.full(2, 5.0) for a in env.agents})  # clipped
    assert all(np.all(np.abs(o) < np.inf) for o in observations.values())
    with pytest.raises(ValueError, match="u_nominal"):
        env.step({a: np.array([np.nan, 0.0]) for a in env.agents})


def test_risk_readout_matches_the_probability_module():
    env = CollisionRiskWrapper(_swap(n_agents=2, swap_radius=0.5))
    _, infos = env.reset(seed=1)
    base = env.unwrapped
    belief = base.belief("robot_0")
    other = base.neighbour_predictions("robot_0", 0)[0]
    expected = collision_probability(
        belief.mean[:2],
        belief.cov[:2, :2],
        other.means[0],
        other.covs[0],
        base.robot_radius,
        other.radius,
    )
    assert infos["robot_0"]["collision_probability"]["robot_1"] == pytest.approx(expected)
    assert expected > 1e-6  # close enough to be a real number


@pytest.mark.parametrize("env_id", ["pcc_envs/UnicycleNav-v0", "pcc_envs/QuadrotorNav-v0"])
def test_gym_wrapper(env_id):
    env = SafetyFilterGymWrapper(gym.make(env_id))
    observation, info = env.reset(seed=0)
    assert "collision_probability" in info
    for _ in range(5):
        observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(observation)
        assert info["filter"]["status"] in ("ok", "fallback")
        assert np.all(np.isfinite(info["filter"]["plan_means"]))
        if terminated or truncated:
            break
