"""The record of one episode, as drawn by :func:`pcc_envs.rendering.plot_trajectories`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class EpisodeHistory:
    """Positions of every robot over an episode (world frame, m), plus goals and obstacles.

    ``T`` is the number of steps taken, ``n`` the number of robots, ``m`` of obstacles and ``d``
    the position dimension (2 or 3). Index 0 of the time axis is the state after ``reset``.

    Attributes:
        model: ``"unicycle"`` or ``"quadrotor"``.
        dt: control period (s).
        robot_radius: robot sphere radius (m).
        names: agent names ``(n,)``.
        true_positions: ground truth ``(T + 1, n, d)``.
        belief_means: EKF position means ``(T + 1, n, d)``.
        belief_covs: EKF position covariances ``(T + 1, n, d, d)`` (m^2).
        goals: ``(n, d)``.
        obstacle_means, obstacle_covs, obstacle_radii: believed centres ``(m, d)``, their
            covariances ``(m, d, d)`` and radii ``(m,)``.
        obstacle_true: true centres ``(m, d)``.
        collided, reached: final flags per robot ``(n,)``.
    """

    model: str
    dt: float
    robot_radius: float
    names: tuple[str, ...]
    true_positions: np.ndarray
    belief_means: np.ndarray
    belief_covs: np.ndarray
    goals: np.ndarray
    obstacle_means: np.ndarray
    obstacle_covs: np.ndarray
    obstacle_radii: np.ndarray
    obstacle_true: np.ndarray
    collided: np.ndarray
    reached: np.ndarray

    @property
    def steps(self) -> int:
        """Number of steps ``T`` recorded."""
        return len(self.true_positions) - 1
