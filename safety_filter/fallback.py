"""Fallback and recovery plans of the safety filter, and the choice between them.

When the MPC plan cannot satisfy every chance constraint (it needs slack) or the solver
fails, no input is known to keep the step's risk within its budget. The filter then applies
the candidate plan that runs the *least believed risk* (:func:`least_risk`): the sum over the
planned steps and neighbours of the half-space collision bound (a valid upper bound,
:func:`safety_filter.risk.halfspace_tail`)
of the plan's rollout from the belief mean, with the covariances of the solve. Candidates:

* ``"recovery"`` -- the MPC's own plan (rolled out through the model): the QP minimises the
  chance-constraint violation first (exact L1 penalty), so it is the plan that moves *away*
  as far as the linearisation sees; with a reversing unicycle (``v_min < 0``) it backs off.
* ``"shifted_plan"`` -- the previous plan shifted by one step, its last input repeated.
* ``"brake"`` (unicycle: ``v = omega = 0``) / ``"level_out"`` (quadrotor: the closed-loop
  :func:`pcc_envs.scripted.level_out_rollout`, decelerate to rest and turn body z vertical).
* ``"turn_away"`` (unicycle, :func:`turn_away`) -- stand still and turn away from the
  neighbours the robot is inside the constraint of; it runs the same risk as braking and
  lets the next plan drive away (a ``v >= 0`` unicycle at rest cannot see that at first order).
* the model's escape manoeuvres (rolled out with the stop, :func:`stop_and_escape_plans`;
  quadrotor ``"climb"`` / ``"descend"``: brake horizontally while moving to another altitude,
  level). Thrust changes a quadrotor's vertical acceleration at once, while braking
  horizontally must first tilt the body, so two quadrotors meeting head-on too fast to stop
  still separate vertically.

Ties (within a relative ``1e-6``) go, in this order, to ``turn_away``, ``recovery``,
``shifted_plan``, the stop, then the model's escapes in its order (``climb``, ``descend``).
A ``v >= 0`` unicycle facing a neighbour it is too close to can only turn in place (its risk
stays what it is until it faces away); a reversing one can back off at once.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pcc_envs.ekf import wrap_angle
from pcc_envs.models import RobotModel
from pcc_envs.scripted import closed_loop_rollouts
from safety_filter.mpc import CollisionParameters

# tie order; a model's escape manoeuvres come after these, in the order the model lists them
PRIORITY = ("turn_away", "recovery", "shifted_plan", "brake", "level_out")
STUCK_SPEED = 0.01  # m/s: a unicycle planned slower than this is at rest (see turn_away)
ESCAPE_CONE = np.deg2rad(60.0)  # rad: turn until heading is this close to "away"
_TIE = 1e-6  # relative tolerance of equal risks


def stop_and_escape_plans(
    model: RobotModel, mean: np.ndarray, horizon: int
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The stop (brake / level out, first) and the model's escape manoeuvres
    (:meth:`pcc_envs.kinematics.Kinematics.escape_laws`, quadrotor: ``"climb"`` /
    ``"descend"``) rolled out in closed loop from ``mean`` in one pass
    (:meth:`~pcc_envs.kinematics.Kinematics.stop_and_escape_law`), by name: states
    ``(N + 1, nx)``, inputs ``(N, nu)``."""
    names, law = model.kinematics.stop_and_escape_law(model, mean)
    states, inputs = closed_loop_rollouts(model, mean, horizon, law, len(names))
    return {name: (states[i], inputs[i]) for i, name in enumerate(names)}


def shifted_plan(
    model: RobotModel, mean: np.ndarray, inputs: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray] | None:
    """The previous plan's inputs shifted by one step (last repeated), rolled out from
    ``mean``; ``None`` without a previous plan."""
    if inputs is None:
        return None
    shifted = np.vstack([inputs[1:], inputs[-1:]])
    return model.rollout(mean, shifted), shifted


def turn_away(
    model: RobotModel,
    mean: np.ndarray,
    states: np.ndarray,
    inputs: np.ndarray,
    collision: CollisionParameters,
    offset: float = 0.0,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Unicycle recovery: turn in place away from the neighbours it is stuck against.

    A unicycle that cannot reverse, at rest, has a linearisation that cannot see that turning
    first and driving afterwards moves it away (positions do not depend on the heading at
    ``v = 0``). When the plan's first speed is below :data:`STUCK_SPEED` and its first planned
    position is inside some neighbour's constraint (``g + offset < 0``, ``offset`` the filter's
    margin), this returns the plan that stands still and turns, at full rate, to the heading
    nearest the current one that points within :data:`ESCAPE_CONE` of the direction away from
    those neighbours (weighted by how deep inside the robot is). Turning in place does not
    move the robot, so it runs exactly the risk of braking. ``None`` for other models, a robot
    already facing away or outside every constraint.
    """
    if not model.kinematics.turns_in_place or abs(inputs[0, 0]) > STUCK_SPEED:
        return None
    d = model.position_dim
    depth = -(collision.values(states[1:2, :d])[0] + offset)  # (M,) m inside, > 0
    inside = depth > 0.0
    if not inside.any():
        return None
    away = mean[:d] - collision.centres[0, inside]
    away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-9)
    push = depth[inside] @ away
    if np.linalg.norm(push) < 1e-9:
        return None
    heading_error = wrap_angle(np.arctan2(push[1], push[0]) - mean[2])  # away minus heading
    if abs(heading_error) <= ESCAPE_CONE:
        return None
    turn = heading_error - np.sign(heading_error) * ESCAPE_CONE  # to the edge of the cone
    rate = model.u_high[1] if turn > 0 else model.u_low[1]
    steps_full, rest = divmod(abs(turn), abs(rate) * model.dt)
    horizon = len(inputs)
    omegas = np.zeros(horizon)
    n_full = min(int(steps_full), horizon)
    omegas[:n_full] = rate
    if n_full < horizon:
        omegas[n_full] = np.sign(rate) * rest / model.dt
    new_inputs = np.column_stack([np.zeros(horizon), omegas])
    return model.rollout(mean, new_inputs), new_inputs


def least_risk(
    candidates: dict[str, tuple[np.ndarray, np.ndarray]],
    risk: Callable[[np.ndarray], np.ndarray],
) -> tuple[str, np.ndarray, np.ndarray, dict[str, float]]:
    """The candidate plan with the least believed risk.

    Args:
        candidates: ``{action name: (states (N + 1, nx), inputs (N, nu))}``.
        risk: planned states of every candidate ``(C, N + 1, nx)`` -> the risk of every
            (step, neighbour) ``(C, N, M)`` (one call for all of them).

    Returns:
        the chosen name, its states and inputs, and every candidate's total risk (the sum
        over steps and neighbours), for the report. Ties go to the first in
        :data:`PRIORITY`, then to the other candidates in their order in ``candidates``.
    """
    risks = risk(np.stack([states for states, _ in candidates.values()]))
    totals = {name: float(part.sum()) for name, part in zip(candidates, risks, strict=True)}
    best = min(totals.values())
    tolerance = best * _TIE + 1e-15
    order = [name for name in PRIORITY if name in totals]
    order += [name for name in totals if name not in PRIORITY]
    name = next(name for name in order if totals[name] <= best + tolerance)
    states, inputs = candidates[name]
    return name, states, inputs, totals
