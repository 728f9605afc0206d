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
    states, inputs = closed_loop_rollouts(model, x0, horizon, law, 1)
    return states[0], inputs[0]


def closed_loop_rollouts(
    model: RobotModel, x0: np.ndarray, horizon: int, law: Callable[[np.ndarray], np.ndarray],
    count: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` closed-loop rollouts from the same ``x0 (nx,)`` in one pass: the law maps
    the rows' states ``(count, nx)`` to their inputs ``(count, nu)`` (row ``i`` may follow a
    law of its own, e.g. :meth:`~pcc_envs.kinematics.Kinematics.stop_and_escape_law`), and
    one batched model step per step advances them all. States ``(count, horizon + 1, nx)``,
    inputs ``(count, horizon, nu)``; each row has the numbers of its own rollout."""
    states = np.empty((count, horizon + 1, model.state_dim))
    inputs = np.empty((count, horizon, model.input_dim))
    states[:, 0] = x0
    for k in range(horizon):
        inputs[:, k] = law(states[:, k])
        states[:, k + 1] = model.step_batch(states[:, k], inputs[:, k])
    return states, inputs
