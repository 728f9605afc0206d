"""Robot body frames and world-frame velocities from (batched) states.

The body frame of a unicycle is the planar rotation by its heading ``theta``; that of a
quadrotor the rotation ``R(q)`` of its unit quaternion ``q = (w, x, y, z)``. A vector ``v_world``
is expressed in the body frame as ``R^T v_world``.
"""

from __future__ import annotations

import numpy as np


def body_rotations(model: str, states: np.ndarray) -> np.ndarray:
    """Rotation matrices body -> world, ``(n, d, d)``, of states ``(n, nx)``."""
    if model == "unicycle":
        c, s = np.cos(states[:, 2]), np.sin(states[:, 2])
        return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    w, x, y, z = states[:, 3], states[:, 4], states[:, 5], states[:, 6]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(row, -1) for row in rows], -2)


def world_to_body(model: str, states: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """World-frame vectors ``(n, ..., d)`` of robots with states ``(n, nx)`` in body frames."""
    if model == "unicycle":
        c, s = np.cos(states[:, 2]), np.sin(states[:, 2])
        shape = (-1,) + (1,) * (vectors.ndim - 2)
        c, s = c.reshape(shape), s.reshape(shape)
        x, y = vectors[..., 0], vectors[..., 1]
        body = np.empty_like(vectors)
        body[..., 0] = c * x + s * y
        body[..., 1] = c * y - s * x
        return body
    return np.einsum("nji,n...j->n...i", body_rotations(model, states), vectors)


def velocities(model: str, states: np.ndarray, speeds: np.ndarray) -> np.ndarray:
    """World-frame velocities ``(n, d)`` (m/s).

    Unicycle: ``speeds`` (the last applied forward speed ``v``) along the heading; quadrotor:
    the velocity part of the state (``speeds`` unused).
    """
    if model == "unicycle":
        return speeds[:, None] * np.column_stack([np.cos(states[:, 2]), np.sin(states[:, 2])])
    return states[:, 7:10]
