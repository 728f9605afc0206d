"""Beliefs, neighbour predictions and published plans (the accessor's data types).

A robot without a published plan is predicted at constant velocity from its belief: the joint
Gaussian of position and world velocity ``s = (p, v)`` (linearised from the belief; for a
unicycle ``v = speed (cos theta, sin theta)`` with the last applied speed) is propagated by
``s+ = F s``, ``Sigma+ = F Sigma F^T + Q``, ``F = [[I, dt I], [0, I]]``, where ``Q`` is the process
noise mapped the same way, so the position covariance grows along the horizon. Robots that
are not moving any more (terminated, frozen) keep their mean and covariance.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Belief(NamedTuple):
    """A robot's EKF belief: ``mean (nx,)`` and ``cov (nx, nx)`` of the state."""

    mean: np.ndarray
    cov: np.ndarray


class Neighbour(NamedTuple):
    """Prediction of another robot or a static obstacle over a horizon.

    Attributes:
        name: agent name (``robot_i``) or ``obstacle_j``.
        kind: ``"robot"`` or ``"obstacle"``.
        radius: sphere radius (m).
        means: predicted centre means ``(horizon + 1, d)`` (index 0 = now), world frame (m).
        covs: centre covariances ``(horizon + 1, d, d)`` (m^2).
    """

    name: str
    kind: str
    radius: float
    means: np.ndarray
    covs: np.ndarray


class Plan(NamedTuple):
    """A published predicted trajectory, ``means (N + 1, d)``, ``covs (N + 1, d, d)``."""

    step: int
    means: np.ndarray
    covs: np.ndarray


def constant_velocity(
    positions: np.ndarray,
    velocities: np.ndarray,
    joint_covs: np.ndarray,
    joint_process: np.ndarray,
    dt: float,
    horizon: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity predictions of ``n`` robots.

    Args:
        positions, velocities: ``(n, d)`` world-frame means.
        joint_covs: covariance of ``(p, v)`` ``(n, 2d, 2d)``.
        joint_process: per-step process noise of ``(p, v)`` ``(n, 2d, 2d)``.
        dt: step (s); horizon: number of steps.

    Returns:
        means ``(n, horizon + 1, d)`` and position covariances ``(n, horizon + 1, d, d)``.
    """
    n, d = positions.shape
    steps = dt * np.arange(horizon + 1)
    means = positions[:, None, :] + steps[None, :, None] * velocities[:, None, :]
    transition = np.eye(2 * d)
    transition[:d, d:] = dt * np.eye(d)
    covs = np.empty((n, horizon + 1, d, d))
    cov = joint_covs
    for k in range(horizon + 1):
        covs[:, k] = cov[:, :d, :d]
        cov = transition @ cov @ transition.T + joint_process
    return means, covs


def shifted_plan(plan: Plan, step: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """A plan shifted by the steps elapsed since publication, padded with its last entry
    (new arrays: the caller's own)."""
    first, last = step - plan.step, len(plan.means) - 1
    if 0 <= first and first + horizon <= last:  # no padding needed: a copied slice
        return (plan.means[first:first + horizon + 1].copy(),
                plan.covs[first:first + horizon + 1].copy())
    index = np.minimum(first + np.arange(horizon + 1), last)
    return plan.means[index], plan.covs[index]
