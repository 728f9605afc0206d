"""Random inputs shaped like the safety filter's, for tests and benchmarks of the constraint forms.

Kept in the library (as ``numpy.testing`` is) so that ``tests/`` and ``benchmarks/`` draw the
same batches without one importing the other.
"""

from __future__ import annotations

import numpy as np


def filter_like_inputs(n: int, k: int, dim: int, seed: int = 0) -> tuple:
    """``constraint_coefficients`` arguments (after ``method``) shaped like a filter step:
    ``N`` planned steps x ``k`` neighbours."""
    rng = np.random.default_rng(seed)

    def covariance(shape: tuple[int, ...]) -> np.ndarray:
        rotation = np.linalg.qr(rng.normal(size=shape + (dim, dim)))[0]
        std = rng.uniform(0.05, 0.15, size=shape + (1,)) * 3 ** rng.uniform(size=shape + (dim,))
        cov = np.einsum("...ij,...j,...kj->...ik", rotation, std**2, rotation)
        return 0.5 * (cov + np.swapaxes(cov, -1, -2))  # exactly symmetric, as in the filter

    cov_robot = np.broadcast_to(covariance((n, 1)), (n, k, dim, dim))
    direction = rng.normal(size=(n, k, dim))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    d_ref = direction * np.exp(rng.uniform(np.log(0.5), np.log(5.0), size=(n, k, 1)))
    radii = np.broadcast_to(rng.uniform(0.1, 0.3, size=k), (n, k))
    return d_ref, cov_robot, covariance((n, k)), 0.2, radii, 0.1
