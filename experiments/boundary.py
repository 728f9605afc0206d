"""Where each constraint method puts the edge of its safe set, and the true risk there.

For one robot/obstacle pair along the x axis (robot covariance ``variance I``, deterministic
obstacle, radii 0.2 m each: the setting of the paper's Table 1 and of NOTES.md), the boundary
of ``g(d) >= 0`` (:func:`safety_filter.constraints.constraint_coefficients`) is the least
centre distance a plan may reach; the exact collision probability there
(:func:`safety_filter.probability.collision_probability`) is what the method really allows. A
valid bound gives at most ``epsilon``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

METHODS = ("thomas2021", "pcc_bound", "zhu2019", "bounding_volume")
EPSILONS = (0.01, 0.05, 0.1, 0.2, 0.3)


def boundary_rows(methods: tuple[str, ...] = METHODS, epsilons: tuple[float, ...] = EPSILONS,
                  variance: float = 0.04, radius: float = 0.2,
                  reference: float = 1.0) -> list[dict[str, Any]]:
    """Per (method, eps): ``boundary`` (m, least allowed centre distance along x, coefficients
    taken at ``d_ref = (reference, 0)``), ``probability`` (exact, at the boundary) and
    ``ratio`` = probability / eps."""
    from safety_filter.constraints import constraint_coefficients
    from safety_filter.probability import collision_probability

    axis = np.array([1.0, 0.0])
    cov = variance * np.eye(2)
    rows = []
    for method in methods:
        for epsilon in epsilons:
            c = constraint_coefficients(method, reference * axis, cov, None, radius, radius,
                                        epsilon)
            distance = float(_largest_root(axis @ c.quadratic @ axis, c.linear @ axis,
                                           float(c.offset)))
            p = collision_probability(distance * axis, cov, np.zeros(2), None, radius, radius)
            rows.append({"method": method, "epsilon": epsilon, "boundary": distance,
                         "combined_radius": 2 * radius, "probability": p,
                         "ratio": p / epsilon})
    return rows


def _largest_root(a: float, b: float, c: float) -> float:
    """Largest ``t >= 0`` with ``a t^2 + b t - c = 0`` (``a >= 0``): beyond it ``g >= 0``."""
    if a > 0:
        return max(0.0, (-b + np.sqrt(b * b + 4 * a * c)) / (2 * a))
    return max(0.0, c / b) if b > 0 else (0.0 if c <= 0 else np.inf)
