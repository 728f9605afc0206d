"""The chance-constrained MPC: solvers agree, bounds hold, failures are reported not raised."""

from dataclasses import replace

import numpy as np
import pytest

from pcc_envs.models import quadrotor, unicycle
from safety_filter.mpc import (
    SOLVERS,
    ChanceConstrainedMPC,
    CollisionParameters,
    MPCProblem,
    filter_cost,
    goal_cost,
)


def _inactive(n: int, m: int, d: int) -> CollisionParameters:
    return CollisionParameters(
        np.zeros((n, m, d)), np.zeros((n, m, d, d)), np.zeros((n, m, d)), np.full((n, m), -1.0)
    )


def _disc(n: int, centre: np.ndarray, radius: float) -> CollisionParameters:
    """One slot keeping the robot outside a disc: ``|d|^2 - radius^2 >= 0`` (scaled to ~m)."""
    d = len(centre)
    scale = 1.0 / (2 * radius)
    return CollisionParameters(
        np.broadcast_to(centre, (n, 1, d)).copy(),
        np.broadcast_to(scale * np.eye(d), (n, 1, d, d)).copy(),
        np.zeros((n, 1, d)),
        np.full((n, 1), scale * radius**2),
    )


def _rollout(model, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    states = [x0]
    for u in inputs:
        states.append(model.step(states[-1], u))
    return np.array(states)


def _problem(model, horizon, cost, collision, x0=None, u_guess=None) -> MPCProblem:
    x0 = np.zeros(model.state_dim) if x0 is None else x0
    if model.name == "quadrotor" and x0[3] == 0:
        x0 = x0.copy()
        x0[3] = 1.0
    u_guess = model.fallback_input if u_guess is None else u_guess
    inputs = np.tile(u_guess, (horizon, 1))
    return MPCProblem(x0, _rollout(model, x0, inputs), inputs, cost, collision)


def _free_quadrotor():
    """The quadrotor without state limits."""
    return quadrotor(tilt_max=None, z_min=None, speed_max=None)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("make_model, horizon", [(unicycle, 10), (_free_quadrotor, 20)])
def test_unconstrained_filter_returns_nominal(solver, make_model, horizon):
    """With no active constraint the filter passes the nominal command through: exactly for
    the unicycle (its cost is separable in the inputs), and for the quadrotor, whose
    come-to-rest continuation reaches back to the first input through the dynamics, within
    a third of the episode's intervention tolerance (action units)."""
    from agents.episode import INTERVENTION_TOLERANCE

    model = make_model()
    u_nominal = model.u_low + np.linspace(0.3, 0.7, model.input_dim) * (model.u_high - model.u_low)
    cost = filter_cost(model, horizon, u_nominal)
    problem = _problem(model, horizon, cost, _inactive(horizon, 2, model.position_dim))
    solution = ChanceConstrainedMPC(model, horizon, 2, solver).solve(problem)
    assert solution.success, solution.status
    error = np.linalg.norm(2 * (solution.inputs[0] - u_nominal) / (model.u_high - model.u_low))
    assert error <= (1e-5 if model.name == "unicycle" else INTERVENTION_TOLERANCE / 3)
    if model.name == "quadrotor":  # the plan after the first input comes to rest
        speeds = np.linalg.norm(solution.states[:, 7:10], axis=1)
        assert speeds[-1] < 0.5 * speeds[5]
    assert solution.slacks.max() < 1e-6


def test_input_bounds_hold():
    model = unicycle()
    cost = filter_cost(model, 10, np.array([2.0, -9.0]))  # far outside the bounds
    problem = _problem(model, 10, cost, _inactive(10, 1, 2))
    solution = ChanceConstrainedMPC(model, 10, 1).solve(problem)
    assert solution.success
    np.testing.assert_allclose(solution.inputs[0], [model.u_high[0], model.u_low[1]], atol=1e-6)
    assert np.all(solution.inputs >= model.u_low) and np.all(solution.inputs <= model.u_high)


@pytest.mark.parametrize("solver", ["hpipm", "piqp"])
def test_rti_is_a_fixed_point_of_the_converged_solution(solver):
    """Started at IPOPT's converged solution, one RTI step reproduces it."""
    model = unicycle()
    cost = goal_cost(model, 10, np.array([2.0, 0.0]))
    collision = _disc(10, np.array([1.0, 0.05]), 0.6)
    problem = _problem(model, 10, cost, collision)
    converged = ChanceConstrainedMPC(model, 10, 1, "ipopt").solve(problem)
    assert converged.success, converged.status
    warm = replace(problem, guess_states=converged.states, guess_inputs=converged.inputs)
    rti = ChanceConstrainedMPC(model, 10, 1, solver).solve(warm)
    assert rti.success, rti.status
    np.testing.assert_allclose(rti.states, converged.states, atol=1e-4)
    np.testing.assert_allclose(rti.inputs, converged.inputs, atol=1e-3)


def test_zero_slack_plan_satisfies_the_nonlinear_collision_rows():
    """Linearised convex rows under-estimate g: a zero-slack QP plan is truly outside the disc."""
    model = unicycle()
    collision = _disc(10, np.array([0.9, 0.1]), 0.5)
    problem = _problem(model, 10, filter_cost(model, 10, np.array([0.5, 0.0])), collision)
    mpc = ChanceConstrainedMPC(model, 10, 1)
    for _ in range(3):  # a few closed-loop-like iterations from a poor warm start
        solution = mpc.solve(problem)
        problem = replace(problem, guess_states=solution.states, guess_inputs=solution.inputs)
    assert solution.success and solution.slacks.max() < 1e-6
    assert collision.values(solution.states[1:, :2]).min() >= -1e-6
    assert solution.multipliers.max() > 0  # the disc is in the way: some row is active


def test_goal_cost_moves_towards_the_goal():
    model = quadrotor()
    problem = _problem(
        model, 20, goal_cost(model, 20, np.array([1.0, 0.0, 0.0])), _inactive(20, 1, 3)
    )
    solution = ChanceConstrainedMPC(model, 20, 1).solve(problem)
    assert solution.success
    assert solution.states[-1, 0] > 0.05  # moved along +x
    assert solution.jacobians.shape == (20, 10, 10)


def test_solver_failure_is_reported_not_raised():
    model = unicycle()
    cost = filter_cost(model, 10, np.array([0.2, 0.0]))
    bad = replace(cost, u_weight=np.full_like(cost.u_weight, np.nan))
    problem = _problem(model, 10, bad, _inactive(10, 1, 2))
    solution = ChanceConstrainedMPC(model, 10, 1).solve(problem)
    assert not solution.success
    assert np.all(np.isfinite(solution.states)) and np.all(np.isfinite(solution.inputs))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"solver": "qrqp"}, "valid solvers: hpipm, piqp, ipopt"),
        ({"horizon": 0}, "horizon"),
        ({"max_neighbours": 0}, "max_neighbours"),
        ({"slack_weights": (0.0, 1.0)}, "slack_weights"),
    ],
)
def test_bad_construction_arguments(kwargs, message):
    arguments = {"horizon": 10, "max_neighbours": 1, **kwargs}
    with pytest.raises(ValueError, match=message):
        ChanceConstrainedMPC(unicycle(), **arguments)


def test_copies_and_pickles_rebuild():
    import copy
    import pickle

    model = unicycle()
    mpc = ChanceConstrainedMPC(model, 10, 2, "piqp")
    problem = _problem(model, 10, filter_cost(model, 10, np.array([0.3, 0.2])), _inactive(10, 2, 2))
    for clone in (copy.deepcopy(mpc), pickle.loads(pickle.dumps(mpc))):
        assert (clone.horizon, clone.max_neighbours, clone.solver) == (10, 2, "piqp")
        np.testing.assert_allclose(clone.solve(problem).inputs, mpc.solve(problem).inputs)


def test_solver_status_codes_are_named():
    from safety_filter.mpc import _named_status

    assert _named_status(1) == "1 (maximum iterations reached)"
    assert _named_status("3") == "3 (NaN in the solution)"
    assert _named_status("Solve_Succeeded") == "Solve_Succeeded"
    assert _named_status(17) == "17"
