"""The episode risk budget (risk_allocation="episode"), its accounting and the recovery."""

import numpy as np
import pytest

import pcc_envs
from agents.goal_seeking import GoalSeeking
from pcc_envs.models import unicycle
from pcc_envs.predictions import Belief, Neighbour
from pcc_envs.scenarios import Scenario
from safety_filter.filter import SafetyFilter
from safety_filter.probability import collision_probability
from safety_filter.risk import (
    ARRIVAL_SLACK,
    EXACT_TOLERANCE,
    OPEN_ENDED_STEPS,
    SETTLE_TIME,
    RiskBudget,
    arrival_steps,
    grid_floor,
    reach_relevance,
    split_budget,
    step_risk,
)
from safety_filter.wrappers import SafetyFilterWrapper

N = 10
Q = np.diag([1e-4, 1e-4, 3e-4])


def _obstacle(centre, variance=0.01) -> Neighbour:
    centre = np.asarray(centre, dtype=float)
    return Neighbour("obstacle_0", "obstacle", 0.2, np.tile(centre, (N + 1, 1)),
                     np.tile(variance * np.eye(2), (N + 1, 1, 1)))


def test_budget_allocation_never_spends_more_than_epsilon():
    budget = RiskBudget(0.01, episode_steps=50)
    rng = np.random.default_rng(0)
    spent = []
    for _ in range(60):  # beyond the episode length too
        allowed = budget.allocation()
        assert allowed <= budget.remaining + 1e-15
        risk = allowed * rng.uniform(0.0, 1.0)
        assert budget.charge(risk, allowed) == 0.0
        spent.append(risk)
    assert sum(spent) <= 0.01 + 1e-12 and budget.consumed == pytest.approx(sum(spent))
    # an overspent step is charged, reported as excess, and not taken from later steps
    budget.reset()
    allowed = budget.allocation()
    assert budget.charge(0.5, allowed) == pytest.approx(0.5 - allowed)
    assert budget.excess == pytest.approx(0.5 - allowed)
    assert budget.remaining == pytest.approx(0.01 - allowed)
    assert budget.allocation() >= allowed  # unspent budget rolls forward


def test_open_ended_budget_stays_within_epsilon_for_any_length():
    # episode_steps=None: b_t = R_t / OPEN_ENDED_STEPS; spending every allocation in full for
    # ten times the nominal length leaves R_t = eps (1 - 1/T0)^t > 0, so the sum stays < eps
    budget = RiskBudget(0.02, episode_steps=None)
    assert budget.allocation() == pytest.approx(0.02 / OPEN_ENDED_STEPS)
    spent = 0.0
    for _ in range(10 * OPEN_ENDED_STEPS):
        allowed = budget.allocation()
        budget.charge(allowed, allowed)
        spent += allowed
    assert spent < 0.02
    left = 0.02 * (1 - 1 / OPEN_ENDED_STEPS) ** (10 * OPEN_ENDED_STEPS)
    assert budget.remaining == pytest.approx(left)
    # and a bare filter without an episode length uses it
    assert SafetyFilter(unicycle(), risk_allocation="episode").step_epsilon == pytest.approx(
        0.05 / OPEN_ENDED_STEPS)


def test_arrival_steps_is_the_slack_travel_time_plus_settling():
    # 1.5 m at 0.5 m/s, dt 0.1 s: 2 * 1.5 / 0.05 = 60 steps of travel + 20 of settling
    assert arrival_steps(1.5, 0.5, 0.1) == int(np.ceil(ARRIVAL_SLACK * 30 + SETTLE_TIME / 0.1))
    assert arrival_steps(1.5, 0.5, 0.1) == 80
    assert arrival_steps(0.0, 0.5, 0.1) == 20  # at the goal: the settling time alone
    assert arrival_steps(0.0, 1.0, 100.0) == 1  # at least one step
    for bad in [(-1.0, 0.5, 0.1), (np.nan, 0.5, 0.1), (1.0, 0.0, 0.1), (1.0, 0.5, 0.0)]:
        with pytest.raises(ValueError):
            arrival_steps(*bad)


def test_arrival_spreads_the_remaining_budget_over_the_expected_steps():
    budget = RiskBudget(0.01, episode_steps=400)
    assert budget.allocation(arrival=25) == pytest.approx(0.01 / 25)  # min(T - t, A)
    assert budget.allocation(arrival=1000) == pytest.approx(0.01 / 400)  # never beyond T - t
    assert budget.allocation() == pytest.approx(0.01 / 400)
    assert RiskBudget(0.01, None).allocation(arrival=10) == pytest.approx(0.01 / 10)
    for bad in [0, -3, 2.5, True]:
        with pytest.raises(ValueError, match="arrival"):
            budget.allocation(arrival=bad)
    # a robot that never arrives and spends every allocation in full: the remainder shrinks
    # geometrically, R_t = eps (1 - 1/A)^t, and the sum stays below eps
    spent = 0.0
    for _ in range(150):  # T - t stays above A = 20, R_t / A above MIN_BUDGET
        allowed = budget.allocation(arrival=20)
        budget.charge(allowed, allowed)
        spent += allowed
    assert spent < 0.01
    assert budget.remaining == pytest.approx(0.01 * (1 - 1 / 20) ** 150)


def test_a_robot_near_its_destination_gets_the_budget_of_its_expected_steps():
    """The filter spreads the remaining budget over the steps until the robot is done
    (``destination`` given) instead of over all steps left: a unicycle 0.5 m from its goal
    (A = 2 * 0.5 / 0.05 + 20 = 40 steps) gets ten times the budget of the 400-step spread,
    and without a destination the budget is the plain R / (T - t)."""
    model = unicycle()
    belief = Belief(np.zeros(3), 0.004 * np.eye(3))
    obstacle = _obstacle([1.0, 0.5])
    budgets, steps = {}, {}
    for destination in (None, np.array([0.5, 0.0])):
        sf = SafetyFilter(model, epsilon=0.01, margin=0.0, risk_allocation="episode",
                          episode_steps=400)
        _, info = sf.certify_action(belief, np.array([0.3, 0.0]), [obstacle], destination)
        budgets[destination is None] = sf.budget._last_allocation
        steps[destination is None] = info.budget_steps
    assert budgets[True] == pytest.approx(0.01 / 400) and steps[True] == 400
    assert budgets[False] == pytest.approx(0.01 / 40) and steps[False] == 40
    sf = SafetyFilter(model, epsilon=0.01, margin=0.0, risk_allocation="step")
    assert sf.certify_action(belief, np.array([0.3, 0.0]), [obstacle])[1].budget_steps == 0
    with pytest.raises(ValueError, match="destination"):
        sf.certify_action(belief, np.array([0.3, 0.0]), [obstacle], np.array([np.nan, 0.0]))


def _drive_to_goal_beside_an_obstacle(destination):
    """A unicycle driving (goal-seeking nominal, no noise) to a goal 0.35 m (surface to
    surface) from an uncertain obstacle, filter budget 0.01 over a 400-step episode, until it
    is within 0.1 m of the goal (where the env would end its episode) or 150 steps have
    passed: the steps it took (None: never there), the accounted and the exact risk."""
    from pcc_envs.scripted import goal_seeking_inputs

    model, goal = unicycle(), np.array([1.0, 0.0])
    sf = SafetyFilter(model, epsilon=0.01, margin=0.0, process_cov=Q,
                      risk_allocation="episode", episode_steps=400)
    obstacle = _obstacle([1.0, 0.75])
    cov = np.diag([0.004, 0.004, 1e-4])
    belief = Belief(np.zeros(3), cov)
    accounted, exact_total = 0.0, 0.0
    for step in range(1, 151):
        nominal = goal_seeking_inputs(model, belief.mean[None], goal[None])[0]
        u, info = sf.certify_action(belief, nominal, [obstacle], destination)
        next_mean, jac = model.step_with_jacobian_batch(belief.mean[None], u[None])
        next_cov = jac[0] @ cov @ jac[0].T + Q
        exact = collision_probability(next_mean[0, :2], next_cov[:2, :2], obstacle.means[1],
                                      obstacle.covs[1], 0.2, 0.2, method="exact")
        assert info.step_risk >= exact - 1e-12
        accounted, exact_total = accounted + info.step_risk, exact_total + exact
        belief = Belief(next_mean[0], cov)
        if np.linalg.norm(belief.mean[:2] - goal) < 0.1:
            return step, accounted, exact_total, info
    return None, accounted, exact_total, info


def test_the_arrival_budget_lets_a_robot_reach_a_goal_beside_an_uncertain_obstacle():
    """At its goal the robot runs more believed risk per step than epsilon / T: spread over
    all 400 steps the budget keeps it short of the goal; spread over the steps it expects to
    need (destination given) it gets there, and what it spent is still within epsilon,
    without excess, and an upper bound of the exact probability."""
    steps, *_ = _drive_to_goal_beside_an_obstacle(None)
    assert steps is None
    steps, accounted, exact_total, info = _drive_to_goal_beside_an_obstacle(np.array([1.0, 0.0]))
    assert steps is not None and steps <= 40
    assert info.risk_excess == 0.0
    assert exact_total <= accounted <= 0.01
    assert accounted > 0.01 / 400 * steps  # more than the even spread would have allowed


def test_split_budget_sums_to_at_most_the_budget_and_favours_the_near_neighbours():
    shares = split_budget(1e-4, np.array([0.3, 1e-20, 1e-3, 1e-30]))
    assert shares.sum() <= 1e-4
    assert shares[0] == shares[2] and shares[0] > 0.4e-4  # the two near ones share it
    assert shares[1] == shares[3] and shares[1] < 0.05e-4
    np.testing.assert_array_equal(grid_floor(shares), shares)  # on the grid, rounded down
    assert np.all(grid_floor(np.array([0.3, 7e-5])) <= [0.3, 7e-5])



def test_split_and_relevance_of_several_robots_are_each_robots_own_numbers():
    """Leading axes are independent robots: each row is, bit for bit, that robot's own call
    (the filter forms the steps of robots certified together in one call)."""
    rng = np.random.default_rng(3)
    robots, m, n = 3, 4, 6
    robot_means, means = rng.normal(size=(robots, n, 2)), rng.normal(size=(robots, m, n, 2))
    a, b = rng.normal(size=(robots, n, 2, 2)), rng.normal(size=(robots, m, n, 2, 2))
    robot_covs = 0.05 * a @ np.swapaxes(a, -1, -2)
    covs = 0.05 * b @ np.swapaxes(b, -1, -2)
    radius = rng.uniform(0.2, 0.5, size=(robots, m))
    budgets = np.array([1e-4, 3e-3, 2e-2])
    relevance = reach_relevance(robot_means, robot_covs, means, covs, radius)
    shares = split_budget(budgets, relevance)
    assert relevance.shape == shares.shape == (robots, m)
    for r in range(robots):
        own = reach_relevance(robot_means[r], robot_covs[r], means[r], covs[r], radius[r])
        np.testing.assert_array_equal(relevance[r], own)
        np.testing.assert_array_equal(shares[r], split_budget(float(budgets[r]), own))
    # a robot whose neighbours are all far gets the floor for each, and still sums within
    far = split_budget(np.array([1e-4, 1e-4]), np.array([[0.0, 0.0], [0.5, 0.0]]))
    assert far[0, 0] == far[0, 1] < 0.05e-4 and far[1].sum() <= 1e-4 < 2 * far[1, 0]

def test_step_risk_is_an_upper_bound_of_the_exact_probability():
    means = np.array([[0.5, 0.0], [0.0, 0.9], [3.0, 3.0]])
    covs = np.tile(0.01 * np.eye(2), (3, 1, 1))
    risk = step_risk(np.zeros(2), 0.004 * np.eye(2), means, covs, 0.2, np.full(3, 0.2))
    exact = collision_probability(np.zeros((3, 2)), np.tile(0.004 * np.eye(2), (3, 1, 1)),
                                  means, covs, 0.2, np.full(3, 0.2), method="exact")
    assert np.all(risk >= exact - 1e-12) and np.all(risk <= exact + 2e-6)
    assert risk[0] > 0.01 and risk[2] < 1e-12


@pytest.mark.parametrize("dim", [2, 3])
def test_step_risk_is_the_least_of_its_three_bounds(dim):
    """The shortcuts (pcc_bound's half-space only where it can be the least, the exact value
    only where no bound is below EXACT_TOLERANCE) give min(halfspace, pcc_bound, exact + tol)
    of every pair, near and far."""
    rng = np.random.default_rng(dim)
    m = 40
    rotation = np.linalg.qr(rng.normal(size=(m, dim, dim)))[0]
    covs = np.einsum("bij,bj,bkj->bik", rotation, 10 ** rng.uniform(-3, -1, (m, dim)), rotation)
    covs = 0.5 * (covs + np.swapaxes(covs, 1, 2))
    direction = rng.normal(size=(m, dim))
    means = direction / np.linalg.norm(direction, axis=1, keepdims=True) * rng.uniform(
        0.2, 3.0, (m, 1))
    robot_cov, radii = np.diag(rng.uniform(0.002, 0.02, dim)), rng.uniform(0.1, 0.3, m)
    risk = step_risk(np.zeros(dim), robot_cov, means, covs, 0.2, radii)
    pairs = (np.zeros((m, dim)), np.broadcast_to(robot_cov, covs.shape), means, covs, 0.2, radii)
    exact = collision_probability(*pairs, method="exact")
    expected = np.minimum.reduce([
        collision_probability(*pairs, method="zhu2019"),
        collision_probability(*pairs, method="pcc_bound"), exact + EXACT_TOLERANCE])
    close = expected > 1e-9  # below it the half-space bound is charged as it is
    assert close.sum() > 10 and (~close).sum() > 5
    np.testing.assert_allclose(risk[close], expected[close], rtol=1e-12, atol=0)
    assert np.all(risk[~close] <= 1e-9) and np.all(risk >= exact - 1e-8)


def test_episode_budget_accounting_against_the_exact_probability():
    """Driving past an uncertain obstacle at the edge of the safe set for a 60-step episode:
    the exact believed probability of every executed step sums to at most eps, the filter's
    account is an upper bound of it, and the budget binds (the robot spends a good part)."""
    eps, steps = 0.01, 60
    model = unicycle()
    sf = SafetyFilter(model, epsilon=eps, margin=0.0, process_cov=Q,
                      risk_allocation="episode", episode_steps=steps)
    obstacle = _obstacle([1.2, 0.3])
    cov = np.diag([0.004, 0.004, 1e-4])
    belief = Belief(np.zeros(3), cov)
    exact_total, reported, closest = 0.0, 0.0, np.inf
    for _ in range(steps):
        u, info = sf.certify_action(belief, np.array([0.5, 0.0]), [obstacle])
        assert info.step_budget <= info.risk_remaining + info.step_risk + 1e-12
        next_mean, jac = model.step_with_jacobian_batch(belief.mean[None], u[None])
        next_cov = jac[0] @ cov @ jac[0].T + Q
        exact = collision_probability(next_mean[0, :2], next_cov[:2, :2], obstacle.means[1],
                                      obstacle.covs[1], 0.2, 0.2, method="exact")
        assert info.step_risk >= exact - 1e-12
        exact_total += exact
        reported += info.step_risk
        belief = Belief(next_mean[0], cov)
        closest = min(closest, np.linalg.norm(belief.mean[:2] - [1.2, 0.3]))
    # plans hold their rows; the executed step differs from the linearised plan by second-order
    # terms only, so the excess over the budget is negligible
    assert info.risk_excess < 1e-4 * eps
    assert info.episode_risk == pytest.approx(reported)
    assert exact_total <= reported <= eps + info.risk_excess
    assert reported > 0.1 * eps  # the budget binds: it is spent, not wasted
    assert belief.mean[0] > 1.4 and closest > 0.4  # it got past, without contact


def test_far_from_everything_the_episode_budget_changes_nothing():
    sf = SafetyFilter(unicycle(), epsilon=0.01, margin=0.0, risk_allocation="episode",
                      episode_steps=100)
    u, info = sf.certify_action(Belief(np.zeros(3), 0.004 * np.eye(3)), np.array([0.4, 0.2]),
                                [_obstacle([4.0, 4.0])])
    np.testing.assert_allclose(u, [0.4, 0.2], atol=1e-4)
    assert info.status == "ok" and info.step_risk < 1e-12
    assert info.risk_remaining == pytest.approx(0.01 - info.step_risk)


def _jam(v_min: float, max_steps: int = 60, **options) -> SafetyFilterWrapper:
    """Two unicycles nose to nose (22 cm apart), robot_0 next to an uncertain obstacle on
    its left (16 cm gap), both pushed at each other by their goal-seeking nominal."""
    env = pcc_envs.parallel_env(model="unicycle", n_agents=2, scenario="swap",
                                max_steps=max_steps, model_options={"v_min": v_min})
    return SafetyFilterWrapper(env, **options)


def _play_jam(env: SafetyFilterWrapper, seed: int) -> tuple[bool, list[float], list[dict]]:
    env.reset(seed=seed)
    base = env.unwrapped
    base._true[:] = [[-0.31, 0.0, 0.0], [0.31, 0.0, np.pi]]
    base._mean[:] = base._true
    base._cov[:] = np.diag([0.004, 0.004, 1e-4])
    base._goals[:] = [[2.0, 0.0], [-2.0, 0.0]]
    obstacle = np.array([[-0.31, 0.56]])
    base._scenario = Scenario(base._true.copy(), base._goals.copy(), obstacle,
                              np.array([0.01 * np.eye(2)]), np.array([0.2]))
    base._obstacle_true = obstacle.copy()
    base._gap_radius = base.robot_radius + np.full(3, 0.2)
    base._gaps, base._distance = base._true_gaps()
    policy, distances, reports = GoalSeeking(), [], []
    while env.agents:
        _, _, _, _, infos = env.step(policy.act({a: None for a in env.agents}, env))
        if "robot_0" in infos:
            distances.append(float(np.linalg.norm(base._true[0, :2] - base._true[1, :2])))
            reports.append(infos["robot_0"]["filter"])
        if any(info["collided"] for info in infos.values()):
            return True, distances, reports
    return False, distances, reports


def test_recorded_jam_used_to_collide_with_the_per_step_bound():
    # the per-step reading (eps per step and neighbour, no margin): the robots sit in the
    # jam at a per-step risk near eps, which accumulates to contact (seed 2 at step 35)
    collided, _, reports = _play_jam(
        _jam(0.0, epsilon=0.1, margin=0.0, risk_allocation="step"), seed=2)
    assert collided
    assert max(r["step_risk"] for r in reports) > 0.1


@pytest.mark.parametrize("seed", [2, 3])
def test_recorded_jam_backs_off_with_a_reversing_unicycle_and_the_episode_budget(seed):
    env = _jam(-0.25, epsilon=0.01, margin=0.0, risk_allocation="episode")
    collided, distances, reports = _play_jam(env, seed)
    assert not collided
    risks = [r["step_risk"] for r in reports]
    assert risks[0] > 0.01  # it starts deep in the jam, far beyond any step budget
    assert max(risks[15:]) < 1e-3  # and gets out: no step after 1.5 s runs 1e-3
    assert reports[0]["overspent"] and reports[0]["fallback"]
    for report in reports:  # every step reports what it did and what it cost
        assert report["step_risk"] >= 0.0 and np.isfinite(report["episode_risk"])
        assert (report["fallback_action"] is not None) == report["fallback"]
        if report["fallback"]:
            assert report["fallback_action"] in report["fallback_risks"]
