"""Simple controllers for scripted robots (no collision avoidance), batched.

They act on belief means, like a real robot would, and return physical inputs within the model
bounds.

:func:`goal_seeking_inputs`:

* unicycle: turn towards the goal, ``omega = 2 alpha`` (``alpha`` the heading error), and drive
  at ``v = min(0.8 |goal - p|, v_max) max(cos alpha, 0)``;
* quadrotor: a PD position loop ``a = F(|e|) e / |e| - k_d(|e|) v`` on the position error
  ``e = goal - p`` (norm capped at 4 m/s^2) plus gravity gives the thrust ``|a + g e_z|`` and
  the desired body z axis; body rates ``w = 10 R^T (z_body x z_desired)`` tilt the body towards
  it (no yaw rate). Far from the goal it is the plain PD loop ``F = 1.0 |e|``, ``k_d = 1.8``;
  near the goal it is stiffer so that it holds the goal despite the estimation noise:
  ``F = max(1.0 |e|, min(8 |e|, 1.2 m/s^2))`` (8 s^-2 within 0.15 m, 1.2 m/s^2 out to 1.2 m, the
  plain loop beyond) and ``k_d`` rises linearly from 1.8 at 0.5 m to 3.5 s^-1 at the goal
  (damping ratio 0.62 there).

  Why: the loop acts on the EKF mean, whose velocity is not measured; with the default noise
  its error is about 0.08 m/s per axis, so the plain loop's ``1.8 v`` term injects
  ~0.14 m/s^2 of slowly varying acceleration noise, more than the ``1.0 e`` restoring force at
  the 0.1 m goal tolerance (0.1 m/s^2): in one 6-quadrotor swap of the plain loop a robot
  hovered 0.1-0.35 m from its goal until the time-out (``pcc swap --model quadrotor --agents 6
  --runs 20`` at commit ``c0cdc7e``: 95 % success; with these gains and the faster attitude
  loop, 10 s^-1 instead of 5: 100 %). Higher position gains were unstable with the attitude
  loop.

:func:`level_out_inputs` (quadrotor): the same attitude and thrust law with the position term
switched off, ``a = -1.8 v``: it levels the body, cancels the velocity and holds altitude (a
recovery law; unicycle: brake).
"""

from __future__ import annotations

import numpy as np

from pcc_envs.ekf import wrap_angle
from pcc_envs.frames import body_rotations
from pcc_envs.models import GRAVITY, RobotModel

# quadrotor PD loop (s^-2, s^-1, m, m/s^2, s^-1); see the module docstring
_KP, _KD = 1.0, 1.8  # far from the goal
_KP_NEAR, _FORCE_NEAR = 8.0, 1.2  # stiffness near the goal and where it saturates
_KD_NEAR, _DAMPING_RADIUS = 3.5, 0.5  # velocity gain at the goal, ramp radius
_ACCEL_MAX = 4.0
_ATTITUDE_GAIN = 10.0


def goal_seeking_inputs(model: RobotModel, means: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Inputs ``(n, nu)`` driving robots with belief means ``(n, nx)`` to goals ``(n, d)``."""
    delta = goals - means[:, : model.position_dim]
    if model.name == "unicycle":
        alpha = wrap_angle(np.arctan2(delta[:, 1], delta[:, 0]) - means[:, 2])
        speed = np.minimum(0.8 * np.linalg.norm(delta, axis=1), model.u_high[0])
        u = np.column_stack([speed * np.maximum(np.cos(alpha), 0.0), 2.0 * alpha])
        return model.clip_input(u)
    distance = np.linalg.norm(delta, axis=1, keepdims=True)
    force = np.maximum(_KP * distance, np.minimum(_KP_NEAR * distance, _FORCE_NEAR))
    near = np.clip(1.0 - distance / _DAMPING_RADIUS, 0.0, 1.0)
    damping = _KD + (_KD_NEAR - _KD) * near
    accel = delta * (force / np.maximum(distance, 1e-9)) - damping * means[:, 7:10]
    return _thrust_and_rates(model, means, accel)


def level_out_inputs(model: RobotModel, means: np.ndarray) -> np.ndarray:
    """Recovery inputs ``(n, nu)``: unicycle brake; quadrotor levels out and stops
    (``a = -1.8 v``, then the attitude law of :func:`goal_seeking_inputs`)."""
    if model.name == "unicycle":
        return np.tile(model.fallback_input, (len(means), 1))
    return _thrust_and_rates(model, means, -_KD * means[:, 7:10])


def level_out_rollout(
    model: RobotModel, x0: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """States ``(horizon + 1, nx)`` and inputs ``(horizon, nu)`` of :func:`level_out_inputs`
    applied in closed loop from ``x0`` (the law depends on the state, so it is re-evaluated
    every step)."""
    states = np.empty((horizon + 1, model.state_dim))
    inputs = np.empty((horizon, model.input_dim))
    states[0] = x0
    for k in range(horizon):
        inputs[k] = level_out_inputs(model, states[k : k + 1])[0]
        states[k + 1] = model.step(states[k], inputs[k])
    return states, inputs


def _thrust_and_rates(model: RobotModel, means: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """Thrust ``|a + g e_z|`` and body rates turning body z towards it (``a`` capped)."""
    norm = np.linalg.norm(accel, axis=1, keepdims=True)
    accel = accel * np.minimum(1.0, _ACCEL_MAX / np.maximum(norm, 1e-9))
    accel[:, 2] += GRAVITY
    thrust = np.linalg.norm(accel, axis=1)
    rotation = body_rotations("quadrotor", means)
    tilt = np.cross(rotation[:, :, 2], accel / thrust[:, None])
    rates = _ATTITUDE_GAIN * np.einsum("nji,nj->ni", rotation, tilt)
    u = np.column_stack([thrust, rates[:, 0], rates[:, 1], np.zeros(len(means))])
    return model.clip_input(u)
