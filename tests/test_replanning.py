"""The re-planning deviation a robot publishes with its plans (safety_filter.replanning)."""

import numpy as np
import pytest

from safety_filter.replanning import PlanDeviation

N, D = 4, 2


def _plan(start):
    """A plan that moves +x by 0.1 m per step from ``start``."""
    return np.asarray(start, dtype=float) + np.outer(0.1 * np.arange(N + 1), [1.0, 0.0])


def test_a_robot_that_follows_its_plans_has_no_deviation():
    deviation = PlanDeviation(N, D)
    for t in range(10):
        position = np.array([0.1 * t, 0.0])
        deviation.update(position, _plan(position))
    np.testing.assert_allclose(deviation.covariances(), 0.0, atol=1e-30)


def test_a_robot_that_stands_still_deviates_by_what_its_plans_predicted():
    """Plans say +0.1 m per step, the robot stays at 0: the deviation at lag k is exactly
    (0.1 k)^2 on x, for every lag that has been observed; lag 0 and unobserved lags are 0."""
    deviation = PlanDeviation(N, D, forgetting=0.9)
    for t in range(3):
        deviation.update(np.zeros(D), _plan(np.zeros(D)))
        cov = deviation.covariances()
        for lag in range(N + 1):
            observed = 1 <= lag <= t
            assert cov[lag, 0, 0] == pytest.approx((0.1 * lag) ** 2 if observed else 0.0)
            assert cov[lag, 1, 1] == 0.0 and cov[lag, 0, 1] == 0.0


def test_old_deviations_are_forgotten_at_the_stated_rate():
    """Lag-1 errors e1 then e2: D_1 = (f e1 e1^T + e2 e2^T) / (f + 1)."""
    f = 0.8
    deviation = PlanDeviation(N, D, forgetting=f)
    deviation.update(np.zeros(D), np.zeros((N + 1, D)))
    deviation.update(np.array([0.3, 0.0]), np.tile([0.3, 0.0], (N + 1, 1)))  # e1 = (0.3, 0)
    deviation.update(np.array([0.3, -0.2]), np.tile([0.3, -0.2], (N + 1, 1)))  # e2 = (0, -0.2)
    expected = (f * np.diag([0.09, 0.0]) + np.diag([0.0, 0.04])) / (f + 1.0)
    np.testing.assert_allclose(deviation.covariances()[1], expected, rtol=1e-12)
    deviation.reset()
    np.testing.assert_allclose(deviation.covariances(), 0.0)


def test_forgetting_outside_its_range_is_refused():
    with pytest.raises(ValueError, match="forgetting"):
        PlanDeviation(N, D, forgetting=1.0)


def _neighbour_nees(plan_uncertainty: str, seed: int = 5, steps: int = 150) -> np.ndarray:
    """Normalised squared error of every one-step robot-neighbour prediction in a 4-unicycle
    swap under the safety filter: the neighbour's true position at ``t + 1`` against the
    prediction ``N(means[1], covs[1])`` the filter planned and accounted step ``t`` with."""
    import pcc_envs
    from agents.goal_seeking import GoalSeeking
    from safety_filter.config import FilterConfig
    from safety_filter.wrappers import SafetyFilterWrapper

    env = SafetyFilterWrapper(
        pcc_envs.parallel_env(model="unicycle", n_agents=4, scenario="swap", max_steps=steps),
        FilterConfig(plan_uncertainty=plan_uncertainty),
    )
    observations, _ = env.reset(seed=seed)
    policy = GoalSeeking()
    policy.reset(seed)
    base, nees = env.unwrapped, []
    while env.agents:
        predictions = [n for agent in env.agents for n in base.neighbour_predictions(agent, 1)
                       if n.kind == "robot"]
        observations, *_ = env.step(policy.act(observations, env))
        truth = base.state()[: 3 * base.config.n_agents].reshape(-1, 3)[:, :2]
        for n in predictions:
            error = truth[base.possible_agents.index(n.name)] - n.means[1]
            nees.append(error @ np.linalg.solve(n.covs[1], error))
    return np.array(nees)


@pytest.mark.slow
def test_published_plans_make_robot_neighbour_predictions_consistent():
    """In swaps, where robots re-plan most, neighbours predicted by their published plans plus
    the re-planning deviation are consistent to within 5 % in mean NEES (d = 2; pooled over
    three seeded episodes, at most 2 % beyond the chi-square 99 % quantile), and clearly less
    over-confident than the paper's open-loop plans on the same episodes. Not conservative:
    the deviation is estimated from the past, so it lags when the robots start to interact."""
    seeds = (5, 6, 7)
    replanning = np.concatenate([_neighbour_nees("replanning", seed) for seed in seeds])
    open_loop = np.concatenate([_neighbour_nees("open_loop", seed) for seed in seeds])
    assert len(replanning) > 1500
    assert replanning.mean() <= 2.1 and np.mean(replanning > 9.21) <= 0.02
    assert open_loop.mean() > replanning.mean() + 0.2


def test_snapshot_and_restore_rewind_the_deviation_with_the_budget():
    """A wrapper's all-or-nothing step restores every filter: the re-planning deviation (and
    the budget) must come back to the snapshot, not keep the undone step."""
    from pcc_envs.models import unicycle
    from pcc_envs.predictions import Belief
    from safety_filter.filter import SafetyFilter

    safety_filter = SafetyFilter(unicycle(), process_cov=np.diag([1e-4, 1e-4, 3e-4]))
    belief = Belief(np.zeros(3), np.diag([2e-3, 2e-3, 1e-4]))
    for _ in range(3):  # the belief stays put while the plans move: a deviation builds up
        safety_filter.certify_action(belief, np.array([0.5, 0.0]), [])
    saved = safety_filter.snapshot()
    before = safety_filter.deviation.covariances().copy()
    consumed = safety_filter.budget.step
    safety_filter.certify_action(belief, np.array([0.5, 0.0]), [])
    assert not np.allclose(safety_filter.deviation.covariances(), before)
    safety_filter.restore(saved)
    np.testing.assert_array_equal(safety_filter.deviation.covariances(), before)
    assert safety_filter.budget.step == consumed
