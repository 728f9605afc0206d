"""Shared input checks for the probability, constraint and MPC modules.

Every check raises :class:`ValueError` with a message that names the argument, says what is
wrong and, for batched inputs, gives the index of the first offending entry (e.g.
``cov_robot[3]``). Checks return the validated value as a float ``numpy`` array (or ``float``)
so callers can use the result directly.

Conventions: positions and radii in metres, covariances in m^2 with shape ``(..., d, d)``,
``d`` in ``{2, 3}``; ``epsilon`` is the maximum allowed probability that the two spheres
overlap.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

DIMENSIONS = (2, 3)

# relative tolerances of the symmetry and positive semi-definiteness checks (rounding noise of
# a covariance computed as A P A^T is ~1e-16 relative, so these only reject real errors)
SYMMETRY_RTOL = 1e-9
PSD_RTOL = 1e-9
_ATOL = 1e-15


def _where(name: str, mask: np.ndarray) -> str:
    """``name`` with the index of the first true entry of ``mask`` (``name`` if 0-d)."""
    if mask.ndim == 0:
        return name
    index = np.unravel_index(int(np.argmax(mask)), mask.shape)
    return f"{name}[{', '.join(str(int(i)) for i in index)}]"


def as_float_array(name: str, value: Any) -> np.ndarray:
    """``value`` as a float array; raises if it is not numeric or has a non-finite entry."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be numeric, got {value!r}") from error
    bad = ~np.isfinite(array)
    if bad.any():
        raise ValueError(f"{_where(name, bad)} is not finite ({array[bad].flat[0]})")
    return array


def eigh2(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, ...]:
    """Closed-form eigen-decomposition of the symmetric 2x2 matrices ``[[a, b], [b, c]]``
    (component arrays of any one shape): eigenvalues ``small <= big`` and ``(cos, sin)`` of the
    angle of the big one's eigenvector. The small eigenvalue comes from the determinant, so it
    stays accurate near singular matrices."""
    half_gap = np.hypot(0.5 * (a - c), b)
    big = 0.5 * (a + c) + half_gap
    with np.errstate(divide="ignore", invalid="ignore"):
        small = np.where(big > 0, (a * c - b * b) / big, 0.5 * (a + c) - half_gap)
    angle = 0.5 * np.arctan2(2.0 * b, a - c)
    return small, big, np.cos(angle), np.sin(angle)


def vector_norm(vector: np.ndarray) -> float:
    """The Euclidean norm of a 1-D float array: ``np.linalg.norm``'s number (it computes
    ``sqrt(x . x)`` for such an array) without its per-call dispatch."""
    return math.sqrt(float(vector.dot(vector)))


def symmetric_eigh(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigen-decomposition of symmetric ``(..., d, d)`` matrices, eigenvalues ascending.

    Closed form (:func:`eigh2`) for ``d = 2``, LAPACK for 3 (a closed-form 3x3 solver takes
    some two hundred small-array operations and is no faster on the filter's batches). Returns
    ``(eigenvalues (..., d), eigenvectors (..., d, d))`` with eigenvectors as columns.
    """
    if matrix.shape[-1] != 2:
        return np.linalg.eigh(matrix)
    small, big, cos, sin = eigh2(matrix[..., 0, 0], matrix[..., 0, 1], matrix[..., 1, 1])
    values, vectors = np.empty(matrix.shape[:-1]), np.empty(matrix.shape)
    values[..., 0], values[..., 1] = small, big
    vectors[..., 0, 0], vectors[..., 1, 0] = -sin, cos
    vectors[..., 0, 1], vectors[..., 1, 1] = cos, sin
    return values, vectors


def symmetric_eigvalsh(matrix: np.ndarray) -> np.ndarray:
    """Ascending eigenvalues of symmetric ``(..., d, d)`` matrices (the covariance check's):
    closed form for ``d = 2`` (mean -+ half gap), LAPACK otherwise (a closed-form cubic loses
    about sqrt(machine eps) at repeated eigenvalues)."""
    if matrix.shape[-1] != 2:
        return np.linalg.eigvalsh(matrix)
    a, b, c = matrix[..., 0, 0], matrix[..., 0, 1], matrix[..., 1, 1]
    mean, half_gap = 0.5 * (a + c), np.hypot(0.5 * (a - c), b)
    return np.stack([mean - half_gap, mean + half_gap], -1)


def check_dimension(dim: int, name: str = "dimension") -> int:
    """``dim`` if it is 2 or 3 (planar or spatial robots)."""
    if dim not in DIMENSIONS:
        raise ValueError(f"{name} must be 2 or 3, got {dim}")
    return int(dim)


def check_points(name: str, value: Any, dim: int | None = None) -> np.ndarray:
    """Positions ``(..., d)`` in metres; ``d`` must be 2 or 3 (and ``dim`` if given)."""
    array = as_float_array(name, value)
    if array.ndim == 0:
        raise ValueError(f"{name} must have shape (..., d) with d in (2, 3), got a scalar")
    check_dimension(array.shape[-1], f"the last axis of {name} (the dimension)")
    if dim is not None and array.shape[-1] != dim:
        raise ValueError(f"{name} has dimension {array.shape[-1]}, expected {dim}")
    return array


def check_covariance(name: str, value: Any, dim: int) -> np.ndarray:
    """Covariances ``(..., dim, dim)`` in m^2: finite, symmetric and positive semi-definite.

    Symmetry and PSD are checked to a relative tolerance of 1e-9 of the largest entry; the
    returned matrices are exactly symmetrised.
    """
    array = as_float_array(name, value)
    if array.ndim < 2 or array.shape[-2:] != (dim, dim):
        raise ValueError(f"{name} must have shape (..., {dim}, {dim}), got {array.shape}")
    scale = np.abs(array).max(axis=(-2, -1))
    asym = np.abs(array - np.swapaxes(array, -1, -2)).max(axis=(-2, -1))
    bad = asym > SYMMETRY_RTOL * scale + _ATOL
    if bad.any():
        raise ValueError(
            f"{_where(name, bad)} is not symmetric (max |C - C^T| = {asym[bad].flat[0]:.3g})"
        )
    array = 0.5 * (array + np.swapaxes(array, -1, -2))
    smallest = symmetric_eigvalsh(array)[..., 0]
    bad = smallest < -(PSD_RTOL * scale + _ATOL)
    if bad.any():
        raise ValueError(
            f"{_where(name, bad)} is not positive semi-definite "
            f"(smallest eigenvalue {smallest[bad].flat[0]:.3g})"
        )
    return array


def check_radius(name: str, value: Any) -> np.ndarray:
    """Sphere radii (metres): finite and >= 0 (a zero radius is a point)."""
    array = as_float_array(name, value)
    bad = array < 0
    if bad.any():
        raise ValueError(f"{_where(name, bad)} is negative ({array[bad].flat[0]})")
    return array


def check_epsilon(value: Any, name: str = "epsilon") -> np.ndarray | float:
    """Collision-probability threshold(s) strictly inside (0, 1).

    ``epsilon`` is the maximum allowed probability that the two spheres overlap. Returns a
    ``float`` for a scalar, else a float array.
    """
    array = as_float_array(name, value)
    bad = (array <= 0) | (array >= 1)
    if bad.any():
        raise ValueError(f"{_where(name, bad)} must be in (0, 1), got {array[bad].flat[0]}")
    return float(array) if array.ndim == 0 else array


def check_method(method: Any, methods: Iterable[str], name: str = "method") -> str:
    """``method`` if it is one of ``methods``; the error lists the valid names."""
    methods = tuple(methods)
    if method not in methods:
        raise ValueError(f"unknown {name} {method!r}; valid names: {', '.join(methods)}")
    return method


def broadcast_batch(
    flat: bool = False, **arrays: tuple[np.ndarray, int]
) -> tuple[tuple[int, ...], list[np.ndarray]]:
    """Broadcast the leading (batch) axes of several arrays.

    Each keyword is ``name=(array, core_ndim)`` where the last ``core_ndim`` axes are not
    batched (1 for points, 2 for covariances, 0 for radii). Returns the common batch shape and
    the arrays broadcast to ``batch + core shape`` (``flat``: flattened to ``(B,) + core
    shape``, with 0-d arrays left as scalars for numpy to broadcast); raises a ``ValueError``
    that lists every batch shape if they do not broadcast.
    """
    batches = {
        name: array.shape[: array.ndim - core] for name, (array, core) in arrays.items()
    }
    try:
        batch = np.broadcast_shapes(*batches.values())
    except ValueError:
        listed = ", ".join(f"{name} {shape}" for name, shape in batches.items())
        raise ValueError(f"batch shapes do not broadcast: {listed}") from None
    out = []
    for (array, core), shape in zip(arrays.values(), batches.values(), strict=True):
        if flat and array.ndim == 0:
            out.append(array)
            continue
        if not flat or shape != batch:
            array = np.broadcast_to(array, batch + array.shape[array.ndim - core:])
        out.append(array.reshape((-1,) + array.shape[len(batch):]) if flat else array)
    return batch, out
