"""Per-robot observation vectors (float32), built for all robots at once.

Layout (``d`` = 2 unicycle / 3 quadrotor, ``nx`` = 3 / 10, ``K`` = ``k_nearest``), in order:

1. ``own_state`` -- belief mean, world frame: unicycle ``(x, y, cos theta, sin theta)``;
   quadrotor ``(p (3), q (4), v (3))``.
2. ``own_std`` -- standard deviations ``sqrt(diag(cov))`` of all ``nx`` state components.
3. ``own_corr`` -- correlation coefficients of the position components, pairs
   ``(x, y)`` (2D) or ``(x, y), (x, z), (y, z)`` (3D).
4. ``goal`` -- goal minus belief position, in the robot's body frame (m).
5. ``goal_direction`` -- the same vector divided by its length (zero at the goal): the bearing
   of the goal at full scale however near it is. A policy reads the heading error from it
   where the ``goal`` block is nearly zero; without it, cloned unicycle policies circled their
   goals just outside the goal tolerance.
6. ``neighbours`` -- ``K`` slots, nearest first by belief-mean surface distance
   ``|p_j - p_i| - r_i - r_j``, over other robots and static obstacles; each slot is
   ``(relative position (d), relative velocity (d), position std (1), combined radius (1),
   is_robot (1), mask (1))``: relative quantities are ``neighbour - self`` in the body frame,
   position std is ``sqrt(trace(cov_pos) / d)`` of the neighbour, combined radius ``r_i + r_j``;
   unused slots are all zero (mask 0).
"""

from __future__ import annotations

import numpy as np

from pcc_envs.models import kinematics

SLOT_EXTRA = 4  # position std, combined radius, is_robot, mask


def observation_layout(model: str, k_nearest: int) -> dict[str, slice]:
    """Slices of the observation vector by block name (see the module docstring)."""
    geometry = kinematics(model)
    d, nx = geometry.position_dim, geometry.state_dim
    sizes = {
        "own_state": geometry.pose_size,
        "own_std": nx,
        "own_corr": d * (d - 1) // 2,
        "goal": d,
        "goal_direction": d,
        "neighbours": k_nearest * (2 * d + SLOT_EXTRA),
    }
    layout, start = {}, 0
    for name, size in sizes.items():
        layout[name] = slice(start, start + size)
        start += size
    return layout


def observation_size(model: str, k_nearest: int) -> int:
    """Length of the observation vector."""
    return observation_layout(model, k_nearest)["neighbours"].stop


def unit_rows(vectors: np.ndarray) -> np.ndarray:
    """Each row of ``vectors (n, d)`` divided by its length (a zero row stays zero): the
    ``goal_direction`` block of a ``goal`` block."""
    length = np.linalg.norm(vectors, axis=1, keepdims=True)
    return np.divide(vectors, length, out=np.zeros_like(vectors), where=length > 0)


class ObservationBuilder:
    """Observations of the ``n`` robots of one episode (goals and obstacles fixed).

    Args:
        model: ``"unicycle"`` or ``"quadrotor"``.
        robot_radius: robot sphere radius (m).
        goals: ``(n, d)`` goal positions.
        obstacle_means, obstacle_covs, obstacle_radii: ``(m, d)``, ``(m, d, d)``, ``(m,)``.
        k_nearest: number of neighbour slots ``K``.
    """

    def __init__(
        self,
        model: str,
        robot_radius: float,
        goals: np.ndarray,
        obstacle_means: np.ndarray,
        obstacle_covs: np.ndarray,
        obstacle_radii: np.ndarray,
        k_nearest: int,
    ):
        n, m = len(goals), len(obstacle_means)
        self._kinematics = kinematics(model)
        self._d = self._kinematics.position_dim
        self._layout = observation_layout(model, k_nearest)
        self._goals = goals
        self._k = k_nearest
        self._count = min(k_nearest, n - 1 + m)
        self._obstacle_means = obstacle_means
        self._obstacle_std = np.sqrt(np.trace(obstacle_covs, axis1=1, axis2=2) / self._d)
        self._combined_radius = np.concatenate([np.full(n, robot_radius), obstacle_radii])
        self._combined_radius += robot_radius
        self._is_robot = np.concatenate([np.ones(n), np.zeros(m)])
        self._zero_velocity = np.zeros((m, self._d))
        self._corr_index = np.triu_indices(self._d, 1)
        self._diagonal = (np.arange(n), np.arange(n))
        self._rows = np.arange(n)[:, None]

    def __call__(self, means: np.ndarray, covs: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Observations ``(n, size)`` from belief means ``(n, nx)``, covariances ``(n, nx, nx)``
        and world-frame robot velocities ``(n, d)`` (m/s)."""
        d, layout, n = self._d, self._layout, len(means)
        out = np.zeros((n, layout["neighbours"].stop), dtype=np.float32)
        positions = means[:, :d]
        out[:, layout["own_state"]] = self._kinematics.pose_features(means)
        std = np.sqrt(np.maximum(np.diagonal(covs, axis1=1, axis2=2), 0.0))
        out[:, layout["own_std"]] = std
        rows, cols = self._corr_index
        out[:, layout["own_corr"]] = covs[:, rows, cols] / np.maximum(
            std[:, rows] * std[:, cols], 1e-300
        )
        # rotate the goal and every neighbour vector into the body frame in one call
        vectors = [(self._goals - positions)[:, None, :]]
        if self._count:
            nearest, world = self._nearest(positions, velocities)
            vectors.append(world)
        body = self._kinematics.world_to_body(means, np.concatenate(vectors, axis=1))
        goal = body[:, 0]
        out[:, layout["goal"]] = goal
        out[:, layout["goal_direction"]] = unit_rows(goal)
        if self._count:
            robot_std = np.sqrt(np.trace(covs[:, :d, :d], axis1=1, axis2=2) / d)
            entity_std = np.concatenate([robot_std, self._obstacle_std])
            slots = np.zeros((n, self._k, 2 * d + SLOT_EXTRA))
            slots[:, : self._count, : 2 * d] = body[:, 1:].reshape(n, self._count, 2 * d)
            slots[:, : self._count, 2 * d] = entity_std[nearest]
            slots[:, : self._count, 2 * d + 1] = self._combined_radius[nearest]
            slots[:, : self._count, 2 * d + 2] = self._is_robot[nearest]
            slots[:, : self._count, 2 * d + 3] = 1.0
            out[:, layout["neighbours"]] = slots.reshape(n, -1)
        return out

    def _nearest(
        self, positions: np.ndarray, velocities: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Indices ``(n, count)`` of the nearest entities and their relative position and
        velocity, world frame, interleaved ``(n, 2 count, d)``."""
        n, d = positions.shape
        entity_pos = np.concatenate([positions, self._obstacle_means])
        relative = entity_pos[None, :, :] - positions[:, None, :]  # (n, n + m, d)
        gap = np.sqrt(np.einsum("ijk,ijk->ij", relative, relative)) - self._combined_radius
        gap[self._diagonal] = np.inf
        nearest = np.argsort(gap, axis=1, kind="stable")[:, : self._count]
        entity_vel = np.concatenate([velocities, self._zero_velocity])
        world = np.concatenate(
            [relative[self._rows, nearest], entity_vel[nearest] - velocities[:, None, :]], axis=2
        )
        return nearest, world.reshape(n, 2 * self._count, d)
