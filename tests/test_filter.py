"""SafetyFilter: unconstrained pass-through, deflection, fallback, bad inputs, and validity."""

from dataclasses import replace

import numpy as np
import pytest

import pcc_envs
from agents.goal_seeking import GoalSeeking
from pcc_envs.models import quadrotor, unicycle
from pcc_envs.predictions import Belief, Neighbour
from safety_filter import fallback
from safety_filter.constraints import CONSTRAINT_METHODS
from safety_filter.filter import SafetyFilter
from safety_filter.mpc import ChanceConstrainedMPC
from safety_filter.probability import collision_probability

N = 10


def _static(name: str, centre, variance: float = 0.01, radius: float = 0.2) -> Neighbour:
    centre = np.asarray(centre, dtype=float)
    d = len(centre)
    return Neighbour(
        name,
        "obstacle",
        radius,
        np.tile(centre, (N + 1, 1)),
        np.tile(variance * np.eye(d), (N + 1, 1, 1)),
    )


def _belief(x=0.0, y=0.0, theta=0.0, variance=0.002) -> Belief:
    return Belief(np.array([x, y, theta]), np.diag([variance, variance, 1e-4]))


@pytest.fixture
def safety_filter() -> SafetyFilter:
    return SafetyFilter(unicycle(), epsilon=0.1, process_cov=np.diag([1e-4, 1e-4, 3e-4]))


def test_far_neighbours_leave_the_nominal_input_unchanged(safety_filter):
    u_nominal = np.array([0.3, 0.4])
    neighbours = [_static("obstacle_0", [5.0, 5.0]), _static("obstacle_1", [-4.0, 3.0])]
    for _ in range(3):
        u, info = safety_filter.certify_action(_belief(), u_nominal, neighbours)
        assert info.status == "ok" and not info.fallback
        np.testing.assert_allclose(u, u_nominal, atol=1e-4)
        assert info.correction_norm < 1e-3 and info.max_slack < 1e-12 and info.applied_slack < 1e-12
        assert info.active_constraints == ()
    assert info.plan_means.shape == (N + 1, 2) and info.plan_covs.shape == (N + 1, 2, 2)
    # without a measurement covariance the own covariance is predicted open-loop: process noise
    # grows it; the published one adds the re-planning deviation (the belief did not move here,
    # so the plans' predicted motion is all deviation)
    assert np.all(np.diff(info.plan_covs[:, 0, 0]) > 0)
    deviation = safety_filter.deviation.covariances()
    np.testing.assert_allclose(info.publish_covs, info.plan_covs + deviation)
    assert deviation[0, 0, 0] == 0 and deviation[1, 0, 0] > 0


def test_no_neighbours_at_all(safety_filter):
    u, info = safety_filter.certify_action(_belief(), np.array([0.5, 0.0]), [])
    assert info.status == "ok"
    np.testing.assert_allclose(u, [0.5, 0.0], atol=1e-4)


PER_STEP = {"epsilon": 0.1, "risk_allocation": "step", "margin": 0.2}


@pytest.mark.parametrize("options", [PER_STEP, {}], ids=["per-step", "defaults"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_robot_aimed_at_an_obstacle_is_deflected_and_never_collides(seed, options):
    """Driving straight at an uncertain obstacle (centre 0.1 m off the path): the filter steers
    round it; the true (sampled) obstacle is never touched. With the per-step reading at
    eps 0.1 and the 0.2 m comfort margin every step is a plain solve; with the defaults
    (episode budget, open-ended: a far smaller per-step probability) the plan runs out of room
    on a few steps as the robot closes in, and those steps are reported fallbacks that turn it
    away."""
    rng = np.random.default_rng(seed)
    model = unicycle()
    obstacle = _static("obstacle_0", [1.5, 0.1], variance=0.01)
    true_centre = rng.multivariate_normal(obstacle.means[0], obstacle.covs[0])
    safety_filter = SafetyFilter(model, process_cov=np.diag([1e-4, 1e-4, 3e-4]), **options)
    x, lateral, fallbacks = np.zeros(3), 0.0, 0
    for _ in range(80):
        belief = _belief(*(x + rng.normal(0.0, [0.01, 0.01, 0.002])))
        u, info = safety_filter.certify_action(belief, np.array([0.5, 0.0]), [obstacle])
        assert info.status in ("ok", "fallback") and np.all(np.isfinite(u))
        if info.status == "fallback":
            assert info.fallback and info.fallback_action is not None
        fallbacks += info.status == "fallback"
        x = model.step(x, u) + rng.normal(0.0, [0.005, 0.005, 0.002])
        assert np.linalg.norm(x[:2] - true_centre) > 0.4  # ground truth: no overlap
        lateral = max(lateral, abs(x[1]))
    assert lateral > 0.3  # deflected, not merely stopped
    if options:
        assert fallbacks == 0
    else:
        assert fallbacks <= 10 and safety_filter.budget.consumed <= safety_filter.epsilon


@pytest.mark.parametrize("seed", [0, 1])
def test_goal_seeking_through_the_crossing_obstacle_never_collides(seed):
    """The paper's crossing (env, EKF beliefs): aimed dead at the obstacle, never colliding.

    A minimum-intervention filter on a policy that keeps re-aiming at the obstacle may stop in
    front of it rather than go round (see docs/safety_filter.md); it must not collide."""
    env = pcc_envs.parallel_env(model="unicycle", scenario="crossing", max_steps=150)
    safety_filter = SafetyFilter.for_env(env)
    policy = GoalSeeking(route_around_obstacles=False)  # dead at the obstacle, no route
    observations, _ = env.reset(seed=seed)
    base, agent = env.unwrapped, env.possible_agents[0]
    corrected = False
    while env.agents:
        nominal = base.action_to_input(policy.act(observations, env)[agent])
        u, info = safety_filter.certify_action(
            base.belief(agent), nominal, base.neighbour_predictions(agent, N)
        )
        corrected |= info.correction_norm > 0.05
        assert np.all(np.isfinite(u))
        observations, _, _, _, infos = env.step({agent: base.input_to_action(u)})
    assert corrected and not base.history().collided.any()


@pytest.mark.parametrize(
    ("heading", "action", "omega"),
    [
        (0.0, "turn_away", 1.5),  # facing the neighbour: "away" = +pi, turn left
        (-0.1, "turn_away", -1.5),  # leaning right: the shorter turn is to the right
        (0.1, "turn_away", 1.5),
        (np.pi, "recovery", None),  # already facing away: the MPC's plan drives away
        (np.pi - 1.0, "recovery", None),  # within 60 deg of "away"
    ],
)
def test_infeasible_problem_turns_away_or_drives_away(safety_filter, heading, action, omega):
    # a neighbour 5 cm from contact in front (at heading 0): no plan can satisfy the chance
    # constraint; the fallback applies the least-risk candidate: a robot facing the neighbour
    # can only turn in place (driving on is riskier, braking is as risky), one facing away
    # drives away (the MPC's minimum-violation plan)
    neighbour = _static("r", [0.45, 0])
    u, info = safety_filter.certify_action(_belief(theta=heading), np.array([0.5, 0.2]),
                                           [neighbour])
    assert info.fallback and info.status == "fallback"
    assert info.fallback_action == action and info.fallback_reason.startswith("slack")
    assert info.turned_away == (action == "turn_away")
    assert info.max_slack > 0
    assert np.isfinite(info.applied_slack) and info.applied_slack >= 0.0
    risks = info.fallback_risks
    assert risks[action] == pytest.approx(min(risks.values()), rel=1e-6)
    assert np.all(np.isfinite(info.plan_means)) and np.all(np.isfinite(info.plan_covs))
    if action == "turn_away":  # full-rate turn towards "away" (heading pi), in place
        np.testing.assert_allclose(u, [0.0, omega], atol=1e-12)
        np.testing.assert_allclose(info.plan_means, 0.0, atol=1e-12)
        headings = info.plan_states[:, 2]
        np.testing.assert_allclose(np.diff(headings), omega * 0.1, atol=1e-12)
        assert risks["turn_away"] == pytest.approx(risks["brake"])
    else:  # it moves away from the neighbour, and its first step is less risky than braking
        distance = np.linalg.norm(info.plan_means - neighbour.means[0], axis=1)
        assert distance[1] > distance[0] and risks["recovery"] < risks["brake"]


@pytest.mark.parametrize("allocation", ["step", "horizon"])
def test_risk_allocation_bounds_each_step_or_the_whole_plan(allocation):
    """Driving past an uncertain obstacle at the edge of the safe set: every zero-slack plan
    keeps each step's exact P <= eps ("step") or the sum over the N steps <= eps ("horizon",
    each step <= eps / N), and "horizon" keeps the robot farther away."""
    eps = 0.1
    safety_filter = SafetyFilter(unicycle(), epsilon=eps, margin=0.0,
                                 risk_allocation=allocation)
    assert safety_filter.step_epsilon == pytest.approx(eps if allocation == "step" else eps / N)
    obstacle = _static("obstacle_0", [1.5, 0.25], variance=0.01)
    belief, worst_step, worst_sum, closest = _belief(variance=0.004), 0.0, 0.0, np.inf
    for _ in range(40):
        u, info = safety_filter.certify_action(belief, np.array([0.5, 0.0]), [obstacle])
        if info.status == "ok" and not info.turned_away:
            p = collision_probability(
                info.plan_means[1:], info.plan_covs[1:], obstacle.means[1:],
                obstacle.covs[1:], 0.2, 0.2, method="exact",
            )
            worst_step, worst_sum = max(worst_step, p.max()), max(worst_sum, p.sum())
        belief = Belief(info.plan_states[1], belief.cov)
        closest = min(closest, np.linalg.norm(belief.mean[:2] - [1.5, 0.25]))
    assert worst_step <= safety_filter.step_epsilon + 1e-3
    if allocation == "horizon":
        assert worst_sum <= eps + 1e-3 and closest > 0.62
    else:
        assert worst_step > 0.5 * eps and worst_sum > eps  # the per-step bound is active
    print(f"\n{allocation}: max step P {worst_step:.4f}, max plan sum {worst_sum:.4f}, "
          f"closest {closest:.3f} m")


def test_unknown_risk_allocation_is_rejected():
    with pytest.raises(ValueError, match="step, horizon, episode"):
        SafetyFilter(unicycle(), risk_allocation="trajectory")
    with pytest.raises(ValueError, match="episode_steps"):
        SafetyFilter(unicycle(), risk_allocation="episode", episode_steps=0)


@pytest.mark.parametrize("band, action", [({}, "escape"),
                                          ({"z_min": 1.0, "z_max": 2.0}, "level_out")])
def test_infeasible_quadrotor_escapes_or_levels_out_and_stops(band, action):
    # tilted 30 deg about x, flying at 1 m/s along y, a neighbour on top of it: no plan is
    # safe. The fallback changes altitude (climb / descend: less believed risk than levelling
    # out in place) and comes to rest level; where the altitude band leaves no room for either,
    # it decelerates and levels out (hover would keep tilt and velocity)
    model = quadrotor(**band)
    half = np.deg2rad(30.0) / 2
    mean = np.array([0, 0, 1.5, np.cos(half), np.sin(half), 0, 0, 0, 1.0, 0])
    belief = Belief(mean, 1e-3 * np.eye(10))
    safety_filter = SafetyFilter(model, epsilon=0.1)
    neighbour = Neighbour("r", "obstacle", 0.2, np.tile([0.05, 0.0, 1.5], (21, 1)),
                          np.tile(0.01 * np.eye(3), (21, 1, 1)))
    u, info = safety_filter.certify_action(belief, model.fallback_input, [neighbour])
    assert np.all(np.isfinite(u)) and np.all(u >= model.u_low) and np.all(u <= model.u_high)
    states = info.plan_states
    speed = np.linalg.norm(states[:, 7:10], axis=1)
    tilt = 2 * np.arcsin(np.clip(np.linalg.norm(states[:, 4:6], axis=1), 0, 1))
    assert info.fallback and tilt[-1] < np.deg2rad(3.0)
    risks = info.fallback_risks
    if action == "escape":
        assert info.fallback_action in ("climb", "descend")
        assert risks[info.fallback_action] < risks["level_out"]
        assert abs(abs(states[-1, 2] - 1.5) - 0.8) < 0.1 and speed[-1] < 0.3
    else:
        assert info.fallback_action == "level_out" and set(risks) >= {"level_out"}
        assert not {"climb", "descend"} & set(risks)
        assert speed[-1] < 0.2 * speed[0]
        assert abs(states[-1, 2] - 1.5) < 0.2  # it does not drop out of the sky


def test_turn_away_stops_at_the_edge_of_the_escape_cone(safety_filter):
    # facing 90 deg off "away": the turn-away plan turns 30 deg (to 60 deg off) and then
    # stands still (the filter itself drives off tangentially here: that is less risky)
    neighbour = _static("r", [0.45, 0])
    safety_filter.certify_action(_belief(theta=-np.pi / 2), np.array([0.5, 0.0]), [neighbour])
    problem = safety_filter.last_problem
    mean = problem.x_init
    states, inputs = fallback.stop_and_escape_plans(safety_filter.model, mean, N)["brake"]
    escape = fallback.turn_away(safety_filter.model, mean, states, inputs, problem.collision)
    assert escape is not None
    headings = escape[0][:, 2]
    np.testing.assert_allclose(headings[-1], -np.pi / 2 - np.pi / 6, atol=1e-12)
    assert np.all(np.diff(headings) <= 0) and abs(escape[1][0, 1]) == pytest.approx(1.5)
    np.testing.assert_allclose(escape[0][:, :2], 0.0, atol=1e-12)


def test_robot_at_rest_inside_the_margin_turns_away_without_a_fallback():
    """The ratchet case: at rest, facing an obstacle inside the margin but within eps, with
    a nominal that pushes straight on. The MPC alone holds it there (turning has no
    first-order effect at rest); the filter turns it in place instead, a plain 'ok' step,
    until it no longer faces the obstacle; then the nominal drives it on (tangentially)."""
    safety_filter = SafetyFilter(unicycle(), epsilon=0.1, margin=0.2, risk_allocation="step")
    neighbours = [_static("obstacle_0", [0.68, 0.0])]  # surface gap 0.28 m, inside 0.2 + g
    belief = _belief()
    u, info = safety_filter.certify_action(belief, np.zeros(2), neighbours)  # at rest
    turns = 0
    while info.turned_away and turns < 20:  # pushed straight at the obstacle every step
        assert info.status == "ok" and not info.fallback and info.fallback_action is None
        assert u[0] == 0.0 and 0.0 < u[1] <= 1.5
        np.testing.assert_allclose(info.plan_means, 0.0, atol=1e-12)
        belief = Belief(info.plan_states[1], belief.cov)
        u, info = safety_filter.certify_action(belief, np.array([0.5, 0.0]), neighbours)
        turns += 1
    # it turned left (pi is "away", wrapped positive), at full rate, until the MPC could drive
    # it on (tangentially, before the 60 deg escape cone was reached)
    assert 0 < turns < 14 and belief.mean[2] == pytest.approx(turns * 0.15, abs=1e-9)
    assert info.status == "ok" and u[0] > 0.1
    step = info.plan_states[1, :2] - belief.mean[:2]
    assert step @ np.array([-1.0, 0.0]) >= 0.0  # not towards the obstacle
    p = collision_probability(
        np.zeros(2), 0.002 * np.eye(2), np.array([0.68, 0.0]), 0.01 * np.eye(2), 0.2, 0.2,
        method="exact",
    )
    assert p <= 0.1


def test_solver_failure_uses_the_shifted_previous_plan_when_safe(safety_filter, monkeypatch):
    neighbours = [_static("obstacle_0", [3.0, 0.0])]
    u_first, first = safety_filter.certify_action(_belief(), np.array([0.4, 0.3]), neighbours)
    assert first.status == "ok"
    solve = ChanceConstrainedMPC.solve
    monkeypatch.setattr(
        ChanceConstrainedMPC,
        "solve",
        lambda self, problem: replace(solve(self, problem), success=False, status="forced"),
    )
    belief = Belief(first.plan_states[1], np.diag([0.002, 0.002, 1e-4]))
    u, info = safety_filter.certify_action(belief, np.array([0.0, 0.0]), neighbours)
    assert info.fallback and info.fallback_action == "shifted_plan"
    assert info.fallback_reason == "solver failed: forced"
    np.testing.assert_allclose(u, first.plan_inputs[1])
    np.testing.assert_allclose(info.plan_inputs[:-1], first.plan_inputs[1:])


def test_solver_exception_is_a_fallback_not_an_error(safety_filter, monkeypatch):
    def crash(*args, **kwargs):
        raise RuntimeError("boom")

    safety_filter.certify_action(_belief(), np.array([0.3, 0.0]), [_static("o", [3.0, 0.0])])
    monkeypatch.setattr(type(safety_filter.mpc._problem), "run", crash)
    u, info = safety_filter.certify_action(
        _belief(0.03), np.array([0.3, 0.0]), [_static("o", [3.0, 0.0])]
    )
    assert info.fallback and "boom" in info.fallback_reason
    assert np.all(np.isfinite(u))


@pytest.mark.parametrize(
    "belief, u_nominal, neighbours, message",
    [
        (_belief(), np.array([np.nan, 0.0]), [], "u_nominal"),
        (_belief(), np.array([0.1, 0.0, 0.0]), [], "u_nominal"),
        (Belief(np.zeros(2), np.eye(2)), np.zeros(2), [], "belief"),
        (Belief(np.array([0.0, np.inf, 0.0]), np.eye(3)), np.zeros(2), [], "finite"),
        (_belief(), np.zeros(2), [_static("o", [1.0, 0.0, 0.0])], "means"),
        (_belief(), np.zeros(2), [_static("o", [np.nan, 0.0])], "finite"),
        (_belief(), np.zeros(2), [_static("o", [1.0, 0.0])._replace(radius=-1)], "radius"),
        (_belief(), np.zeros(2), [object()], "neighbour 0"),
    ],
)
def test_bad_inputs_raise_clear_errors(safety_filter, belief, u_nominal, neighbours, message):
    with pytest.raises(ValueError, match=message):
        safety_filter.certify_action(belief, u_nominal, neighbours)


@pytest.mark.parametrize("epsilon", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_epsilon_must_be_a_probability(epsilon):
    with pytest.raises(ValueError, match="epsilon"):
        SafetyFilter(unicycle(), epsilon=epsilon)


def test_unknown_method_lists_the_valid_ones():
    with pytest.raises(ValueError, match=", ".join(CONSTRAINT_METHODS)):
        SafetyFilter(unicycle(), method="paper")


def _swap_probabilities(method: str, seeds, model="unicycle", n_agents=4) -> tuple[float, int]:
    """Max over zero-slack solves, planned steps and neighbours of the exact collision
    probability (beliefs used in the solve) along closed-loop swaps (filter margin 0.03 m);
    and the solve count."""
    worst, solves = 0.0, 0
    for seed in seeds:
        env = pcc_envs.parallel_env(model=model, n_agents=n_agents, scenario="swap")
        observations, _ = env.reset(seed=seed)
        base = env.unwrapped
        filters = {  # a small margin: the constraint, not the margin, sets the clearance
            a: SafetyFilter.for_env(env, epsilon=0.1, method=method, margin=0.03)
            for a in env.agents
        }
        policy = GoalSeeking(keep_right=0.5)
        while env.agents:
            nominal = policy.act(observations, env)
            actions, plans = {}, {}
            for agent in env.agents:
                horizon = filters[agent].horizon
                neighbours = base.neighbour_predictions(agent, horizon)
                u, info = filters[agent].certify_action(
                    base.belief(agent), base.action_to_input(nominal[agent]), neighbours
                )
                actions[agent], plans[agent] = base.input_to_action(u), info
                if info.status != "ok":
                    continue
                solves += 1
                steps = slice(1, horizon + 1)
                p = collision_probability(
                    info.plan_means[None, steps],
                    info.plan_covs[None, steps],
                    np.array([n.means[steps] for n in neighbours]),
                    np.array([n.covs[steps] for n in neighbours]),
                    base.robot_radius,
                    np.array([n.radius for n in neighbours])[:, None],
                    method="exact",
                )
                worst = max(worst, float(np.max(p)))
            for agent, info in plans.items():
                base.publish_plan(agent, info.plan_means, info.publish_covs)
            observations, *_ = env.step(actions)
    return worst, solves


@pytest.mark.slow
def test_pcc_bound_keeps_its_promise_and_thomas2021_does_not():
    """Validity: P_exact <= eps + 1e-3 at every planned step of every zero-slack solve."""
    worst, solves = _swap_probabilities("pcc_bound", seeds=[0, 1])
    assert solves > 500
    assert worst <= 0.1 + 1e-3, worst
    paper, _ = _swap_probabilities("thomas2021", seeds=[0, 1])
    print(
        f"\nunicycle max exact P / eps over {solves} zero-slack plans: "
        f"pcc_bound {worst / 0.1:.2f}, thomas2021 {paper / 0.1:.2f}"
    )
    assert paper > 1.5 * 0.1  # the paper's constraint plans far riskier than eps


@pytest.mark.slow
def test_pcc_bound_validity_quadrotor():
    worst, solves = _swap_probabilities("pcc_bound", seeds=[0, 1], model="quadrotor", n_agents=3)
    assert solves > 100
    assert worst <= 0.1 + 1e-3, worst
    paper, _ = _swap_probabilities("thomas2021", seeds=[0, 1], model="quadrotor", n_agents=3)
    print(
        f"\nquadrotor max exact P / eps over {solves} zero-slack plans: "
        f"pcc_bound {worst / 0.1:.2f}, thomas2021 {paper / 0.1:.2f}"
    )
    assert paper > 0.1


@pytest.mark.slow
def test_rti_refinements_keep_the_solve_with_the_least_slack():
    """A quadrotor's attitude dynamics leave one linearisation behind in a dense swap: a step
    whose first QP needs slack re-linearises at its solution (the model's default, 2 more QPs)
    and keeps the solve with the least slack. On every robot-step of a seeded 6-quadrotor swap
    (margin 0; simultaneous planning, so that the env's predictions are what every robot
    saw) the default filter's slack is at most that of one QP from the same filter state,
    belief and neighbours, strictly smaller on some steps, and equal where one QP needed
    none."""
    from safety_filter.config import FilterConfig
    from safety_filter.wrappers import SafetyFilterWrapper

    assert SafetyFilter(quadrotor()).refinements == 2 and SafetyFilter(unicycle()).refinements == 0
    env = SafetyFilterWrapper(
        pcc_envs.parallel_env(model="quadrotor", n_agents=6, scenario="swap", max_steps=40),
        FilterConfig(margin=0.0, coordination="simultaneous"),
    )
    base = env.unwrapped
    observations, _ = env.reset(seed=3)
    policy = GoalSeeking()
    policy.reset(3)
    pairs = []  # (slack of one QP, slack with refinements, refinements used)
    while env.agents:
        actions = policy.act(observations, env)
        inputs = {agent: (base.belief(agent), base.neighbour_predictions(agent, 20),
                          base.action_to_input(np.clip(actions[agent], -1, 1)),
                          env.filters[agent].snapshot()) for agent in env.agents}
        observations, _, _, _, infos = env.step(actions)
        for agent, (belief, neighbours, nominal, before) in inputs.items():
            safety_filter = env.filters[agent]
            after = safety_filter.snapshot()
            safety_filter.restore(before)
            safety_filter.refinements = 0
            _, single = safety_filter.certify_action(belief, nominal, neighbours)
            safety_filter.restore(after)
            report = infos[agent]["filter"]
            pairs.append((single.max_slack, report["max_slack"], report["refinements"]))
    single, refined, used = np.array(pairs).T
    assert np.all(refined <= single + 1e-9)
    assert np.any(refined < single - 1e-3)
    held = single <= 1e-6
    assert np.all(used[held] == 0) and np.all(refined[held] == single[held])


def test_solves_time_is_the_time_of_every_solve_of_the_call(monkeypatch):
    """``solves_time`` adds the first solve and every refinement's; ``solve_time`` is the one
    of the solve kept: checked against each MPC solve's own time on every robot-step of a seeded
    4-quadrotor swap with refinements (the default 2 for the quadrotor)."""
    from safety_filter.wrappers import SafetyFilterWrapper

    times: list[float] = []
    solve = ChanceConstrainedMPC.solve

    def timed(self, problem):
        solution = solve(self, problem)
        times.append(solution.solve_time)
        return solution

    monkeypatch.setattr(ChanceConstrainedMPC, "solve", timed)
    env = SafetyFilterWrapper(pcc_envs.parallel_env(
        model="quadrotor", n_agents=4, scenario="swap", max_steps=20), timings=True)
    observations, _ = env.reset(seed=0)
    refined = 0
    while env.agents:
        times.clear()
        observations, _, _, _, infos = env.step(GoalSeeking(keep_right=0.5).act(
            observations, env))
        for info in infos.values():  # robots plan in turn, in the env's agent order
            report, timing = info["filter"], info["filter_timing"]
            mine, times[:] = times[:1 + report["refinements"]], times[1 + report["refinements"]:]
            assert timing["solves_time"] == sum(mine) and timing["solve_time"] in mine
            assert timing["solves_time"] <= timing["total_time"]
            refined += report["refinements"] > 0
        assert times == []
    assert refined > 0


def test_robots_certified_together_get_their_own_numbers(monkeypatch):
    """certify_together forms the rows of several robots in one coefficient call and charges
    their risks in one step_risk call; every robot gets what certify_action alone gives it,
    with spent budgets so different that the robots' per-pair probabilities take more values
    together than one call serves from its tables (the call is then split), and an invalid
    request raises before any robot is solved."""
    from safety_filter import filter as filter_module
    from safety_filter.constraints import TABLE_EPSILONS
    from safety_filter.filter import certify_together

    env = pcc_envs.parallel_env(model="unicycle", n_agents=12, scenario="swap")
    env.reset(seed=4)
    agents = list(env.agents)
    base = env.unwrapped

    def filters():
        made = [SafetyFilter.for_env(env) for _ in agents]
        for k, f in enumerate(made):  # different budgets left: different probabilities
            f.budget.consumed = 0.05 * (1 - 0.6 ** (k + 1))
        return made

    requests = [(base.belief(a), np.array([0.6, 0.1 * k]), base.neighbour_predictions(a, 10),
                 base.goal(a)) for k, a in enumerate(agents)]
    alone = [f.certify_action(*r) for f, r in zip(filters(), requests, strict=True)]
    calls = []
    original = filter_module.pair_coefficients
    monkeypatch.setattr(filter_module, "pair_coefficients",
                        lambda *args: calls.append(np.unique(args[-1])) or original(*args))
    together = certify_together([(f, *r) for f, r in zip(filters(), requests, strict=True)])
    assert len(np.unique(np.concatenate(calls))) > TABLE_EPSILONS  # more than one call serves
    assert len(calls) > 1 and all(len(values) <= TABLE_EPSILONS for values in calls)
    for (u_a, info_a), (u_t, info_t) in zip(alone, together, strict=True):
        np.testing.assert_array_equal(u_t, u_a)
        np.testing.assert_array_equal(info_t.plan_inputs, info_a.plan_inputs)
        assert ((info_t.step_risk, info_t.episode_risk, info_t.active_constraints)
                == (info_a.step_risk, info_a.episode_risk, info_a.active_constraints))
    assert sum(info.step_risk > 0 for _, info in together) > 1  # several risk charges joined

    untouched = filters()
    bad = [(untouched[0], *requests[0]), (untouched[1], requests[1][0], np.array([np.nan, 0.0]),
                                          *requests[1][2:])]
    with pytest.raises(ValueError, match="u_nominal"):
        certify_together(bad)
    assert untouched[0]._plan_states is None and untouched[0].budget.step == 0



def test_mixed_filters_certified_together_over_steps_get_their_own_numbers():
    """Filters of different horizons, margins, methods, allocations and plan uncertainties
    certified together for several steps (warm starts shifted from their own plans, budgets
    spent): every robot gets, bit for bit, what certify_action alone gives it."""
    from safety_filter.filter import certify_together

    env = pcc_envs.parallel_env(model="unicycle", n_agents=5, scenario="swap")
    env.reset(seed=6)
    agents = list(env.agents)
    base = env.unwrapped
    options = [{}, {"horizon": 8}, {"margin": 0.05},
               {"risk_allocation": "step", "epsilon": 0.02, "method": "ncx2_bound"},
               {"plan_uncertainty": "open_loop", "method": "halfspace_bound"}]
    alone_filters = [SafetyFilter.for_env(env, **o) for o in options]
    together_filters = [SafetyFilter.for_env(env, **o) for o in options]
    for step in range(4):
        requests = [(base.belief(a), np.array([0.5, 0.2 * k - 0.4]),
                     base.neighbour_predictions(a, 10), base.goal(a))
                    for k, a in enumerate(agents)]
        alone = [f.certify_action(*r) for f, r in zip(alone_filters, requests, strict=True)]
        together = certify_together([(f, *r) for f, r in zip(together_filters, requests,
                                                             strict=True)])
        for (u_a, info_a), (u_t, info_t) in zip(alone, together, strict=True):
            np.testing.assert_array_equal(u_t, u_a)
            np.testing.assert_array_equal(info_t.plan_inputs, info_a.plan_inputs)
            np.testing.assert_array_equal(info_t.publish_covs, info_a.publish_covs)
            assert ((info_t.step_risk, info_t.episode_risk, info_t.step_budget,
                     info_t.active_constraints, info_t.fallback_action)
                    == (info_a.step_risk, info_a.episode_risk, info_a.step_budget,
                        info_a.active_constraints, info_a.fallback_action)), step
        for agent, (_, info) in zip(agents, alone, strict=True):
            base.publish_plan(agent, info.plan_means, info.publish_covs)
        env.step({a: base.input_to_action(u) for a, (u, _) in zip(agents, alone, strict=True)})
    assert any(info.step_risk > 0 for _, info in together)

def test_vector_norm_is_numpys_norm_bit_for_bit():
    """The filter's reports (``correction_norm``) and budget (arrival distances) use
    ``validation.vector_norm``: exactly ``np.linalg.norm``'s numbers."""
    from safety_filter.validation import vector_norm

    rng = np.random.default_rng(11)
    for size in (1, 2, 3, 4, 13):
        for vector in rng.normal(size=(200, size)) * 10.0 ** rng.uniform(-8, 8, size=(200, 1)):
            assert vector_norm(vector) == float(np.linalg.norm(vector))
