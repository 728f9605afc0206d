"""Quadrotor state limits: model rows, soft MPC limits from violating states, relinearisation,
the unicycle problem unchanged, and the near-goal behaviour of the nominal controller."""

import math

import numpy as np
import pytest

import pcc_envs
from agents import GoalSeeking
from pcc_envs.models import quadrotor, tilt_angle, unicycle
from pcc_envs.scripted import goal_seeking_inputs, level_out_inputs
from safety_filter.mpc import (
    ChanceConstrainedMPC,
    CollisionParameters,
    MPCProblem,
    filter_cost,
)

N = 20


def _inactive(n: int, m: int, d: int) -> CollisionParameters:
    return CollisionParameters(
        np.zeros((n, m, d)), np.zeros((n, m, d, d)), np.zeros((n, m, d)), np.full((n, m), -1.0)
    )


def _state(z=1.5, tilt=0.0, axis=(1.0, 0.0), velocity=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Quadrotor state at (0, 0, z), tilted by ``tilt`` rad about the horizontal ``axis``."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    q = [math.cos(tilt / 2), *(math.sin(tilt / 2) * axis), 0.0]
    return np.array([0.0, 0.0, z, *q, *velocity])


def _rollout(model, x0, inputs):
    states = [x0]
    for u in inputs:
        states.append(model.step(states[-1], u))
    return np.array(states)


def _problem(model, x0, u_nominal, u_guess=None):
    u_guess = model.fallback_input if u_guess is None else u_guess
    inputs = np.tile(u_guess, (N, 1))
    return MPCProblem(
        x0,
        _rollout(model, x0, inputs),
        inputs,
        filter_cost(model, N, u_nominal),
        _inactive(N, 1, model.position_dim),
    )


def _closed_loop(model, mpc, x0, u_nominal, steps):
    """RTI in closed loop on the noise-free model (warm start: previous plan shifted)."""
    problem = _problem(model, x0, u_nominal)
    x, trajectory, solutions = x0, [x0], []
    for _ in range(steps):
        solution = mpc.solve(problem)
        solutions.append(solution)
        x = model.step(x, solution.inputs[0])
        trajectory.append(x)
        guess_states = np.vstack([solution.states[1:], solution.states[-1:]])
        guess_states[0] = x
        guess_inputs = np.vstack([solution.inputs[1:], solution.inputs[-1:]])
        problem = MPCProblem(x, guess_states, guess_inputs, problem.cost, problem.collision)
    return np.array(trajectory), solutions


def test_quadrotor_limit_rows_and_defaults():
    limits = quadrotor().state_limits
    assert limits.names == ("tilt_0", "tilt_45", "tilt_90", "tilt_135", "altitude", "speed_max")
    assert limits.values == {
        "tilt_max": pytest.approx(math.radians(40)), "z_min": 0.3, "z_max": None,
        "speed_max": 4.0,
    }
    assert limits.attitude_rows == (0, 1, 2, 3)
    # 40 deg tilt about x is exactly on the octagon face; 30 deg and level are inside
    on_face = _state(tilt=math.radians(40))
    assert limits.violation(np.stack([_state(), _state(tilt=math.radians(30)), on_face])) == (
        pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
    )
    # 50 deg: the tilt row exceeds its bound by 2 (sin 25 deg - sin 20 deg)
    expected = 2 * (math.sin(math.radians(25)) - math.sin(math.radians(20)))
    assert limits.violation(_state(tilt=math.radians(50)))[0] == pytest.approx(expected)
    # floor and speed rows in m and m/s
    assert limits.violation(_state(z=0.1))[0] == pytest.approx(0.2)
    speed = limits.violation(_state(velocity=(5.0, 0.0, 0.0)))[0]
    assert speed == pytest.approx(math.hypot(5.0, 0.1) - math.hypot(4.0, 0.1))
    np.testing.assert_allclose(tilt_angle(_state(tilt=0.3)), 0.3)


@pytest.mark.parametrize(
    "options, message",
    [
        ({"tilt_max": 0.0}, "tilt_max"),
        ({"tilt_max": 2.0}, "tilt_max"),
        ({"tilt_max": float("nan")}, "tilt_max"),
        ({"z_min": 2.0, "z_max": 1.0}, "z_min < z_max"),
        ({"speed_max": -1.0}, "speed_max"),
        ({"z_min": "low"}, "z_min"),
    ],
)
def test_bad_limit_options(options, message):
    with pytest.raises(ValueError, match=message):
        quadrotor(**options)


def test_limits_can_be_switched_off_and_configured_through_the_env():
    assert quadrotor(tilt_max=None, z_min=None, speed_max=None).state_limits is None
    assert unicycle().state_limits is None
    env = pcc_envs.parallel_env(model="quadrotor", model_options={"tilt_max": 0.5, "z_min": 0.5})
    assert env.unwrapped.model.state_limits.values["tilt_max"] == 0.5
    assert env.unwrapped.model.state_limits.values["z_min"] == 0.5


def test_unicycle_problem_is_unchanged():
    """No limit slacks or rows: the unicycle's decision vector and constraints are as before."""
    mpc = ChanceConstrainedMPC(unicycle(), 10, 3)
    layout = mpc._problem.layout
    assert layout.limit_slacks is None and layout.limit_rows is None
    assert layout.n_w == 11 * 3 + 10 * (2 + 1)  # states, inputs and one collision slack
    assert layout.n_g == 10 * (3 + 3)  # gaps and collision rows
    problem = MPCProblem(
        np.zeros(3), np.zeros((11, 3)), np.zeros((10, 2)),
        filter_cost(unicycle(), 10, np.array([0.3, 0.1])), _inactive(10, 3, 2),
    )
    solution = mpc.solve(problem)
    assert solution.success and not solution.relinearised
    np.testing.assert_array_equal(solution.limit_slacks, np.zeros(10))


def test_nominal_within_limits_is_returned_unchanged():
    model = quadrotor()
    u_nominal = np.array([10.3, 0.4, -0.2, 0.1])  # climbs gently, tilts ~ 0.05 rad per step
    solution = ChanceConstrainedMPC(model, N, 1).solve(_problem(model, _state(), u_nominal))
    assert solution.success
    # the limits only act on later steps (plan weight), the first input stays nominal
    np.testing.assert_allclose(solution.inputs[0], u_nominal, atol=2e-2)
    assert solution.limit_slacks.max() < 1e-6


def test_tilt_limit_holds_on_the_plan_against_a_tilting_nominal():
    """A nominal that holds 3 rad/s roll would flip the quadrotor; the plan stops at 40 deg."""
    model = quadrotor()
    u_nominal = np.array([model.fallback_input[0], 3.0, 0.0, 0.0])
    mpc = ChanceConstrainedMPC(model, N, 1)
    trajectory, solutions = _closed_loop(model, mpc, _state(), u_nominal, steps=15)
    assert all(s.success for s in solutions)
    tilt_limit = math.radians(40)
    # the true (nonlinear) trajectory stays within the limit up to the RTI linearisation error
    assert tilt_angle(trajectory).max() <= tilt_limit + math.radians(3)
    assert tilt_angle(trajectory).max() >= tilt_limit - math.radians(5)  # it does tilt
    assert solutions[-1].limit_slacks.max() < 1e-6
    # planned states: tilt rows hold exactly (QP states, octagon of the unit quaternion)
    plan = solutions[-1].states
    assert model.state_limits.violations(plan[1:])[:, :4].max() < 1e-6


@pytest.mark.parametrize("start", ["tilted", "below_floor", "falling"])
def test_qp_stays_feasible_from_a_violating_state_and_recovers(start):
    model = quadrotor()
    x0 = {
        "tilted": _state(tilt=math.radians(80), axis=(1.0, 1.0)),
        "below_floor": _state(z=0.1),
        "falling": _state(z=0.6, velocity=(0.0, 0.0, -4.0)),
    }[start]
    u_nominal = model.fallback_input.copy()
    if start == "falling":
        u_nominal[0] = model.u_low[0]  # the nominal would keep dropping
    mpc = ChanceConstrainedMPC(model, N, 1)
    trajectory, solutions = _closed_loop(model, mpc, x0, u_nominal, steps=20)
    assert all(s.success for s in solutions), [s.status for s in solutions]
    assert solutions[0].limit_slacks.max() > 0.05  # it was violating: the slack absorbs it
    limits = model.state_limits
    violation = limits.violation(trajectory)
    assert violation[-5:].max() < 0.02, violation  # recovered within 1.5 s
    if start == "falling":
        # it cannot stop above the floor (0.78 m at full thrust), but it brakes as hard as it
        # can: the dip is that of full thrust from the first step, within 2 cm
        full = _rollout(model, x0, np.tile([model.u_high[0], 0.0, 0.0, 0.0], (10, 1)))
        assert solutions[0].inputs[0, 0] == pytest.approx(model.u_high[0])
        assert trajectory[:, 2].min() >= full[:, 2].min() - 0.02


def test_tumbling_warm_start_is_relinearised():
    """A warm start holding 2 rad/s for 2 s (the filter's cold start with such a nominal) is
    replaced by the level-out rollout; the plan is sane and the first input within limits."""
    model = quadrotor()
    u_nominal = np.array([11.0, 0.3, 2.0, 0.0])
    x0 = _state()
    tumbling = _problem(model, x0, u_nominal, u_guess=u_nominal)
    assert tilt_angle(tumbling.guess_states).max() > math.radians(150)
    mpc = ChanceConstrainedMPC(model, N, 1)
    solution = mpc.solve(tumbling)
    assert solution.success and solution.relinearised
    assert tilt_angle(solution.states).max() < math.radians(45)
    off = ChanceConstrainedMPC(model, N, 1, relinearise_above=None).solve(tumbling)
    assert not off.relinearised
    with pytest.raises(ValueError, match="relinearise_above"):
        ChanceConstrainedMPC(model, N, 1, relinearise_above=-1.0)
    with pytest.raises(ValueError, match="limit_weights"):
        ChanceConstrainedMPC(model, N, 1, limit_weights=(0.0, 1.0))


def test_level_out_inputs_level_and_stop_a_tilted_quadrotor():
    model = quadrotor()
    x = _state(tilt=math.radians(35), axis=(0.3, 1.0), velocity=(1.5, -1.0, -0.5))
    for _ in range(30):
        x = model.step(x, level_out_inputs(model, x[None])[0])
    assert tilt_angle(x) < math.radians(2)
    assert np.linalg.norm(x[7:10]) < 0.1
    np.testing.assert_array_equal(level_out_inputs(unicycle(), np.zeros((2, 3))), np.zeros((2, 2)))


@pytest.mark.parametrize("name, sign", [("climb", 1.0), ("descend", -1.0)])
def test_escape_laws_change_altitude_level_and_come_to_rest(name, sign):
    """From level flight at 1.5 m/s, climb / descend brakes horizontally and settles
    0.8 m above / below within the 2 s filter horizon, level and at rest, inside the limits;
    it is vertically faster than anything horizontal: 0.15 m after 0.3 s."""
    from pcc_envs.scripted import closed_loop_rollout

    model = quadrotor()
    x0 = _state(z=1.5, velocity=(1.5, 0.0, 0.0))
    states, inputs = closed_loop_rollout(model, x0, 20,
                                         model.kinematics.escape_laws(model, x0)[name])
    assert sign * (states[3, 2] - 1.5) > 0.15
    assert abs(states[-1, 2] - (1.5 + sign * 0.8)) < 0.05
    assert np.linalg.norm(states[-1, 7:10]) < 0.15 and tilt_angle(states[-1]) < math.radians(3)
    assert model.state_limits.violation(states[1:]).max() == 0.0
    assert np.all(inputs >= model.u_low) and np.all(inputs <= model.u_high)


def test_escape_laws_stay_in_the_altitude_band():
    model = quadrotor(z_min=1.0, z_max=2.0)
    laws = model.kinematics.escape_laws
    assert set(laws(model, _state(z=1.5))) == set()  # 2.3 m and 0.7 m are outside
    assert set(laws(model, _state(z=1.1))) == {"climb"}
    assert set(laws(model, _state(z=1.9))) == {"descend"}
    assert set(laws(quadrotor(z_min=None), _state(z=0.2))) == {"climb", "descend"}
    assert unicycle().kinematics.escape_laws(unicycle(), np.zeros(3)) == {}


@pytest.mark.parametrize("z", [1.5, 0.4])  # both escapes offered; only the climb (z_min)
def test_stop_and_escapes_in_one_pass_are_each_their_own_rollout(z):
    """The fallback's one-pass rollout of the level-out and the escapes
    (``Kinematics.stop_and_escape_law``, vectorised for the quadrotor) gives, bit for bit,
    each manoeuvre's own closed-loop rollout with its own law; the unicycle's one row is the
    brake."""
    from pcc_envs.scripted import closed_loop_rollout, level_out_inputs
    from safety_filter.fallback import stop_and_escape_plans

    model = quadrotor()
    x0 = _state(z=z, tilt=0.3, axis=(0.6, -0.8), velocity=(1.2, -0.4, 0.3))
    plans = stop_and_escape_plans(model, x0, 20)
    laws = {"level_out": lambda means: level_out_inputs(model, means),
            **model.kinematics.escape_laws(model, x0)}
    assert list(plans) == list(laws) == ["level_out", "climb", "descend"][:3 if z > 1 else 2]
    for name, law in laws.items():
        for got, want in zip(plans[name], closed_loop_rollout(model, x0, 20, law), strict=True):
            np.testing.assert_array_equal(got, want)
    car = unicycle()
    start = np.array([0.3, -0.2, 0.7])
    plans = stop_and_escape_plans(car, start, 10)
    assert list(plans) == ["brake"]
    np.testing.assert_array_equal(plans["brake"][0], np.tile(start, (11, 1)))
    np.testing.assert_array_equal(plans["brake"][1], 0.0)


def test_goal_seeking_quadrotor_far_field_and_near_goal_gains():
    model = quadrotor()
    level = np.array([[0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    # far (2 m): the plain PD loop, 1.0 m/s^2 per m; thrust |a + g e_z|
    u = goal_seeking_inputs(model, level, np.array([[2.0, 0.0, 1.0]]))
    assert u[0, 0] == pytest.approx(math.hypot(2.0, model.fallback_input[0]))
    # near (5 cm): 16 s^-2, i.e. 0.8 m/s^2
    u = goal_seeking_inputs(model, level, np.array([[0.05, 0.0, 1.0]]))
    assert u[0, 0] == pytest.approx(math.hypot(0.8, model.fallback_input[0]))
    # between (0.5 m): saturated near-goal force 2.0 m/s^2
    u = goal_seeking_inputs(model, level, np.array([[0.5, 0.0, 1.0]]))
    assert u[0, 0] == pytest.approx(math.hypot(2.0, model.fallback_input[0]))


def test_lone_quadrotor_reaches_its_goal_quickly():
    """Seeded: with the near-goal gains every one of 8 lone swaps reaches its goal within
    12 s, half of them within 6 s. (When the true position first enters the 0.1 m goal
    tolerance is random under the estimation noise, so one seed alone says little.)"""
    steps = []
    for seed in range(8):
        env = pcc_envs.parallel_env(model="quadrotor", n_agents=1, scenario="swap", max_steps=120)
        observations, _ = env.reset(seed=seed)
        policy = GoalSeeking(keep_right=0.8)
        while env.agents:
            observations, *_ = env.step(policy.act(observations, env))
        assert env.unwrapped.history().reached.all(), seed
        steps.append(env.unwrapped.history().steps)
    assert np.median(steps) <= 60
