"""Sequential planning within an env step (``safety_filter.coordination``)."""

from __future__ import annotations

import numpy as np
import pytest

import pcc_envs
from agents.goal_seeking import GoalSeeking
from agents.mpc_only import MPCOnly
from pcc_envs.models import quadrotor, unicycle
from pcc_envs.predictions import Neighbour
from safety_filter.config import FilterConfig
from safety_filter.coordination import with_fresh_plans
from safety_filter.filter import SafetyFilter
from safety_filter.wrappers import SafetyFilterWrapper


def test_fresh_plans_replace_only_the_named_robots_over_the_same_steps():
    old = Neighbour("robot_1", "robot", 0.2, np.zeros((4, 2)), np.tile(np.eye(2), (4, 1, 1)))
    obstacle = Neighbour("obstacle_0", "obstacle", 0.3, np.ones((4, 2)), np.zeros((4, 2, 2)))
    means = np.arange(6.0).reshape(3, 2)  # a shorter plan is padded with its last entry
    covs = np.stack([k * np.eye(2) for k in range(1, 4)])
    new = with_fresh_plans([old, obstacle], {"robot_1": (means, covs), "robot_9": (means, covs)})
    assert [n.name for n in new] == ["robot_1", "obstacle_0"] and new[1] is obstacle
    np.testing.assert_array_equal(new[0].means, means[[0, 1, 2, 2]])
    np.testing.assert_array_equal(new[0].covs, covs[[0, 1, 2, 2]])
    assert with_fresh_plans([old], {})[0] is old


def test_coordination_defaults_to_the_model_and_is_validated():
    assert SafetyFilter(quadrotor()).coordination == "sequential"
    assert SafetyFilter(unicycle()).coordination == "simultaneous"
    assert SafetyFilter(unicycle(), coordination="sequential").coordination == "sequential"
    with pytest.raises(ValueError, match="coordination"):
        FilterConfig(coordination="round_robin")


def _seen_neighbours(monkeypatch, coordination: str, policy_kind: str):
    """One step of a 3-unicycle swap; what each robot planned against, and its plan."""
    from agents import mpc_only
    from safety_filter import lockstep

    seen = {}

    def recorded(together):
        def record_together(requests):
            results = together(requests)
            for (_, _, _, neighbours, _), (_, info) in zip(requests, results, strict=True):
                seen[len(seen)] = ({n.name: n.means.copy() for n in neighbours},
                                   info.plan_means)
            return results
        return record_together

    # what the wrapper's step is certified by, and what MPCOnly plans with
    monkeypatch.setattr(lockstep, "certify_together", recorded(lockstep.certify_together))
    monkeypatch.setattr(mpc_only, "plan_together", recorded(mpc_only.plan_together))
    env = pcc_envs.parallel_env(model="unicycle", n_agents=3, scenario="swap", max_steps=5)
    config = FilterConfig(coordination=coordination)
    if policy_kind == "wrapper":
        env = SafetyFilterWrapper(env, config)
        observations, _ = env.reset(seed=0)
        env.step(GoalSeeking().act(observations, env))
    else:
        observations, _ = env.reset(seed=0)
        MPCOnly(config).act(observations, env)
    return seen


@pytest.mark.parametrize("policy_kind", ["wrapper", "mpc_only"])
def test_sequential_robots_see_this_steps_plans_of_those_before_them(monkeypatch, policy_kind):
    sequential = _seen_neighbours(monkeypatch, "sequential", policy_kind)
    simultaneous = _seen_neighbours(monkeypatch, "simultaneous", policy_kind)
    plans = [sequential[i][1] for i in range(3)]
    # robot_2 saw robot_0's and robot_1's plans of this step, robot_1 saw robot_0's ...
    np.testing.assert_array_equal(sequential[2][0]["robot_0"], plans[0])
    np.testing.assert_array_equal(sequential[2][0]["robot_1"], plans[1])
    np.testing.assert_array_equal(sequential[1][0]["robot_0"], plans[0])
    # ... and the first robot, like every robot when simultaneous, the env's predictions
    np.testing.assert_array_equal(sequential[0][0]["robot_1"], simultaneous[0][0]["robot_1"])
    assert not np.allclose(simultaneous[2][0]["robot_0"], plans[0])


def _quadrotor_swap(seed: int, coordination: str | None) -> tuple[bool, int]:
    """A seeded 60-step 6-quadrotor swap under the chance constraint alone (margin 0,
    episode budget 0.05), from one-measurement start beliefs (wide, so that the robots' first
    plans disagree most): any collision, fallback steps."""
    env = SafetyFilterWrapper(
        pcc_envs.parallel_env(model="quadrotor", n_agents=6, scenario="swap", max_steps=60,
                              initial_measurements=1),
        FilterConfig(margin=0.0, epsilon=0.05, coordination=coordination),
    )
    observations, _ = env.reset(seed=seed)
    policy = GoalSeeking()
    policy.reset(seed)
    collided, fallbacks = False, 0
    while env.agents:
        observations, _, _, _, infos = env.step(policy.act(observations, env))
        for info in infos.values():
            collided |= bool(info["collided"])
            report = info.get("filter")
            if report is not None:
                fallbacks += report["fallback"]
    return collided, fallbacks


@pytest.mark.slow
def test_sequential_quadrotors_collide_less_in_a_swap():
    """Over five seeded 6-quadrotor swaps, planning in turn gives fewer collision episodes
    and fewer fallback steps than simultaneous re-planning, where two quadrotors swerve into
    each other. (Aggregated: a single seeded outcome flips with rounding-level changes
    anywhere in the filter, as the closed loop amplifies them.)"""
    seeds = (5, 6, 7, 8, 9)
    simultaneous = [_quadrotor_swap(seed, "simultaneous") for seed in seeds]
    sequential = [_quadrotor_swap(seed, None) for seed in seeds]
    assert sum(c for c, _ in sequential) < sum(c for c, _ in simultaneous)
    assert sum(f for _, f in sequential) < sum(f for _, f in simultaneous)
