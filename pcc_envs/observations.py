"""Per-robot observation vectors (float32), built for all robots at once.

Layout (``d`` = 2 unicycle / 3 quadrotor, ``nx`` = 3 / 10, ``K`` = ``k_nearest``), in order:

1. ``own_state`` -- belief mean, world frame: unicycle ``(x, y, cos theta, sin theta)``;
   quadrotor ``(p (3), q (4), v (3))``.
2. ``own_std`` -- standard deviations ``sqrt(diag(cov))`` of all ``nx`` state components.
3. ``own_corr`` -- correlation coefficients of the position components, pairs
   ``(x, y)`` (2D) or ``(x, y), (x, z), (y, z)`` (3D).
4. ``goal`` -- goal minus belief position, in the robot's body frame (m).
5. ``neighbours`` -- ``K`` slots, nearest first by belief-mean surface distance
   ``|p_j - p_i| - r_i - r_j``, over other robots and static obstacles; each slot is
   ``(relative position (d), relative velocity (d), position std (1), combined radius (1),
   is_robot (1), mask (1))``: relative quantities are ``neighbour - self`` in the body frame,
   position std is ``sqrt(trace(cov_pos) / d)`` of the neighbour, combined radius ``r_i + r_j``;
   unused slots are all zero (mask 0).
"""

from __future__ import annotations

import numpy as np

from pcc_envs.frames import body_rotations

_OWN_STATE = {"unicycle": 4, "quadrotor": 10}
_DIMS = {"unicycle": (2, 3), "quadrotor": (3, 10)}
SLOT_SIZE_EXTRA = 4  # position std, combined radius, is_robot, mask


def observation_layout(model: str, k_nearest: int) -> dict[str, slice]:
    """Slices of the observation vector by block name (see the module docstring)."""
    d, nx = _DIMS[model]
    sizes = {
        "own_state": _OWN_STATE[model],
        "own_std": nx,
        "own_corr": d * (d - 1) // 2,
        "goal": d,
        "neighbours": k_nearest * (2 * d + SLOT_SIZE_EXTRA),
    }
    layout, start = {}, 0
    for name, size in sizes.items():
        layout[name] = slice(start, start + size)
        start += size
    return layout


def observation_size(model: str, k_nearest: int) -> int:
    """Length of the observation vector."""
    return observation_layout(model, k_nearest)["neighbours"].stop


def build_observations(
    model: str,
    means: np.ndarray,
    covs: np.ndarray,
    goals: np.ndarray,
    velocities: np.ndarray,
    robot_radius: float,
    obstacle_means: np.ndarray,
    obstacle_covs: np.ndarray,
    obstacle_radii: np.ndarray,
    k_nearest: int,
) -> np.ndarray:
    """Observations ``(n, size)`` of all ``n`` robots (see the module docstring).

    Args:
        means, covs: belief means ``(n, nx)`` and covariances ``(n, nx, nx)``.
        goals: ``(n, d)``; velocities: world-frame robot velocities ``(n, d)``.
        obstacle_means, obstacle_covs, obstacle_radii: ``(m, d)``, ``(m, d, d)``, ``(m,)``.
    """
    n = len(means)
    d, _ = _DIMS[model]
    positions = means[:, :d]
    if model == "unicycle":
        own_state = np.column_stack([positions, np.cos(means[:, 2]), np.sin(means[:, 2])])
    else:
        own_state = means
    variances = np.diagonal(covs, axis1=1, axis2=2)
    std = np.sqrt(np.maximum(variances, 0.0))
    rows, cols = np.triu_indices(d, 1)
    corr = covs[:, rows, cols] / np.maximum(std[:, rows] * std[:, cols], 1e-300)
    rotation = body_rotations(model, means)  # body -> world; R^T maps world -> body
    goal = np.einsum("nji,nj->ni", rotation, goals - positions)
    blocks = [own_state, std, corr, goal]
    if k_nearest:
        blocks.append(
            _neighbour_slots(
                positions,
                velocities,
                covs[:, :d, :d],
                robot_radius,
                rotation,
                obstacle_means,
                obstacle_covs,
                obstacle_radii,
                k_nearest,
            ).reshape(n, -1)
        )
    return np.concatenate(blocks, axis=1).astype(np.float32)


def _neighbour_slots(
    positions: np.ndarray,
    velocities: np.ndarray,
    position_covs: np.ndarray,
    robot_radius: float,
    rotation: np.ndarray,
    obstacle_means: np.ndarray,
    obstacle_covs: np.ndarray,
    obstacle_radii: np.ndarray,
    k_nearest: int,
) -> np.ndarray:
    n, d = positions.shape
    m = len(obstacle_means)
    entity_pos = np.concatenate([positions, obstacle_means])
    entity_vel = np.concatenate([velocities, np.zeros((m, d))])
    entity_cov = np.concatenate([position_covs, obstacle_covs])
    entity_std = np.sqrt(np.trace(entity_cov, axis1=1, axis2=2) / d)
    entity_radius = np.concatenate([np.full(n, robot_radius), obstacle_radii])
    entity_robot = np.concatenate([np.ones(n), np.zeros(m)])

    relative = entity_pos[None, :, :] - positions[:, None, :]  # (n, n + m, d)
    gap = np.linalg.norm(relative, axis=2) - entity_radius[None, :] - robot_radius
    gap[np.arange(n), np.arange(n)] = np.inf
    count = min(k_nearest, n - 1 + m)
    nearest = np.argsort(gap, axis=1, kind="stable")[:, :count]  # (n, count)

    rows = np.arange(n)[:, None]
    rel_pos = np.einsum("nji,nkj->nki", rotation, relative[rows, nearest])
    rel_vel = np.einsum("nji,nkj->nki", rotation, entity_vel[nearest] - velocities[:, None, :])
    slots = np.zeros((n, k_nearest, 2 * d + SLOT_SIZE_EXTRA))
    slots[:, :count, :d] = rel_pos
    slots[:, :count, d : 2 * d] = rel_vel
    slots[:, :count, 2 * d] = entity_std[nearest]
    slots[:, :count, 2 * d + 1] = entity_radius[nearest] + robot_radius
    slots[:, :count, 2 * d + 2] = entity_robot[nearest]
    slots[:, :count, 2 * d + 3] = 1.0
    return slots
