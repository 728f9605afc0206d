"""A simple goal-seeking controller for scripted robots (no collision avoidance), batched.

It acts on belief means, like a real robot would, and returns physical inputs within the model
bounds:

* unicycle: turn towards the goal, ``omega = 2 alpha`` (``alpha`` the heading error), and drive
  at ``v = min(0.8 |goal - p|, v_max) max(cos alpha, 0)``;
* quadrotor: a PD position loop ``a = 1.0 (goal - p) - 1.8 v`` (norm capped at 4 m/s^2) plus
  gravity gives the thrust ``|a + g e_z|`` and the desired body z axis; body rates
  ``w = 5 R^T (z_body x z_desired)`` tilt the body towards it (no yaw rate).
"""

from __future__ import annotations

import numpy as np

from pcc_envs.ekf import wrap_angle
from pcc_envs.frames import body_rotations
from pcc_envs.models import GRAVITY, RobotModel


def goal_seeking_inputs(model: RobotModel, means: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Inputs ``(n, nu)`` driving robots with belief means ``(n, nx)`` to goals ``(n, d)``."""
    delta = goals - means[:, : model.position_dim]
    if model.name == "unicycle":
        alpha = wrap_angle(np.arctan2(delta[:, 1], delta[:, 0]) - means[:, 2])
        speed = np.minimum(0.8 * np.linalg.norm(delta, axis=1), model.u_high[0])
        u = np.column_stack([speed * np.maximum(np.cos(alpha), 0.0), 2.0 * alpha])
    else:
        accel = 1.0 * delta - 1.8 * means[:, 7:10]
        norm = np.linalg.norm(accel, axis=1, keepdims=True)
        accel = accel * np.minimum(1.0, 4.0 / np.maximum(norm, 1e-9))
        accel[:, 2] += GRAVITY
        thrust = np.linalg.norm(accel, axis=1)
        rotation = body_rotations("quadrotor", means)
        tilt = np.cross(rotation[:, :, 2], accel / thrust[:, None])
        rates = 5.0 * np.einsum("nji,nj->ni", rotation, tilt)
        u = np.column_stack([thrust, rates[:, 0], rates[:, 1], np.zeros(len(means))])
    return model.clip_input(u)
