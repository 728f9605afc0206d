"""Scripted controllers (no collision avoidance), batched, and the level-out rollout.

They act on belief means, like a real robot would, and return physical inputs within the model
bounds; the control laws are the model's (:mod:`pcc_envs.kinematics`:
``goal_seeking_inputs``, ``level_out_inputs``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pcc_envs.models import RobotModel


def goal_seeking_inputs(model: RobotModel, means: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Inputs ``(n, nu)`` driving robots with belief means ``(n, nx)`` to goals ``(n, d)``."""
    return model.kinematics.goal_seeking_inputs(model, means, goals)


def level_out_inputs(model: RobotModel, means: np.ndarray) -> np.ndarray:
    """Recovery inputs ``(n, nu)``: unicycle brake; quadrotor levels out and stops."""
    return model.kinematics.level_out_inputs(model, means)


def level_out_rollout(
    model: RobotModel, x0: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """States ``(horizon + 1, nx)`` and inputs ``(horizon, nu)`` of :func:`level_out_inputs`
    applied in closed loop from ``x0``."""
    return closed_loop_rollout(model, x0, horizon, lambda means: level_out_inputs(model, means))


def closed_loop_rollout(
    model: RobotModel, x0: np.ndarray, horizon: int, law: Callable[[np.ndarray], np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """States ``(horizon + 1, nx)`` and inputs ``(horizon, nu)`` of the control law
    ``means (1, nx) -> inputs (1, nu)`` applied in closed loop from ``x0`` (re-evaluated
    every step, as the law depends on the state)."""
    states = np.empty((horizon + 1, model.state_dim))
    inputs = np.empty((horizon, model.input_dim))
    states[0] = x0
    for k in range(horizon):
        inputs[k] = law(states[k : k + 1])[0]
        states[k + 1] = model.step(states[k], inputs[k])
    return states, inputs
