"""Wrappers: per-agent filter infos, plan publication, risk readout, nominal clipping report
(the PettingZoo / Gymnasium checkers: tests/test_checkers.py)."""

import gymnasium as gym
import numpy as np
import pytest

import pcc_envs
from safety_filter.probability import collision_probability
from safety_filter.wrappers import (
    CollisionRiskWrapper,
    SafetyFilterGymWrapper,
    SafetyFilterWrapper,
    collision_risk,
    collision_risks,
)


def _swap(model="unicycle", n_agents=3, **config):
    return pcc_envs.parallel_env(model=model, n_agents=n_agents, scenario="swap", **config)


def test_filter_infos_and_published_plans():
    env = SafetyFilterWrapper(_swap(), epsilon=0.05, risk_readout=True, timings=True)
    observations, infos = env.reset(seed=3)
    assert all("collision_probability" in info for info in infos.values())
    actions = {a: env.action_space(a).sample() * 0 + 1.0 for a in env.agents}  # full speed
    observations, _, _, _, infos = env.step(actions)
    report = infos["robot_0"]["filter"]
    assert not set(report) & {"solve_time", "solve_cpu_time", "solves_time", "total_time"}
    assert set(infos["robot_0"]["filter_timing"]) == {"solve_time", "solve_cpu_time", "solves_time",
                                                      "total_time"}
    assert infos["robot_0"]["filter_nominal_clipped"] == 0
    for key in (
        "status",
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
    np.testing.assert_allclose(seen.covs[:10], report["publish_covs"][1:])


def test_defaults_leave_readout_and_timings_out():
    env = SafetyFilterWrapper(_swap(n_agents=2))
    _, infos = env.reset(seed=0)
    assert not any("collision_probability" in info for info in infos.values())
    *_, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert {"filter", "filter_nominal_clipped"} <= set(infos["robot_0"])
    assert not {"filter_timing", "collision_probability"} & set(infos["robot_0"])


def test_filtered_actions_stay_in_the_box_and_nan_actions_are_rejected():
    env = SafetyFilterWrapper(_swap(n_agents=2))
    env.reset(seed=0)
    observations, *_, infos = env.step({a: np.array([5.0, 0.0]) for a in env.agents})
    assert all(np.all(np.abs(o) < np.inf) for o in observations.values())
    info = infos["robot_0"]
    # the env only sees in-box actions; the wrapper reports what the policy asked for
    assert info["action_clipped"] == 0 and info["filter_nominal_clipped"] == 1
    *_, infos = env.step({a: np.array([5.0, -3.0]) for a in env.agents})
    assert infos["robot_0"]["filter_nominal_clipped_total"] == 3
    # correction is measured against the request (>= 4 from the first component alone)
    assert infos["robot_0"]["filter"]["correction_norm"] >= 4.0
    with pytest.raises(ValueError, match="action of robot_0 is not finite"):
        env.step({a: np.array([np.nan, 0.0]) for a in env.agents})
    env.reset(seed=0)
    assert env.step({a: np.zeros(2) for a in env.agents})[4]["robot_0"][
        "filter_nominal_clipped_total"] == 0


def test_vectorised_readout_matches_one_call_per_pair():
    env = CollisionRiskWrapper(
        pcc_envs.parallel_env(n_agents=3, scenario="random", n_obstacles=2, arena_size=1.5)
    )
    _, infos = env.reset(seed=4)
    base = env.unwrapped
    for agent, info in infos.items():
        expected = collision_risk(
            base.belief(agent), base.neighbour_predictions(agent, 0), base.robot_radius
        )
        assert list(info["collision_probability"]) == list(expected)
        np.testing.assert_allclose(
            list(info["collision_probability"].values()), list(expected.values()), rtol=1e-12
        )
    assert collision_risks(base, []) == {}


def test_risk_readout_matches_the_probability_module():
    env = CollisionRiskWrapper(_swap(n_agents=2, swap_radius=0.31))  # near the closest start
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
    env = SafetyFilterGymWrapper(gym.make(env_id), risk_readout=True)
    observation, info = env.reset(seed=0)
    assert "collision_probability" in info
    for _ in range(5):
        observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(observation)
        assert info["filter"]["status"] in ("ok", "fallback")
        assert np.all(np.isfinite(info["filter"]["plan_means"]))
        if terminated or truncated:
            break
