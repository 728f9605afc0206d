"""Probability that two uncertain spheres overlap, by the methods compared in Thomas et al. 2021.

Model (SI units): robot centre ``x ~ N(mu_robot, cov_robot)``, obstacle centre
``s ~ N(mu_obstacle, cov_obstacle)``, independent, radii ``radius_robot`` and
``radius_obstacle``. With ``w = x - s ~ N(mu, S)``, ``mu = mu_robot - mu_obstacle``,
``S = cov_robot + cov_obstacle`` and ``r = radius_robot + radius_obstacle``, the spheres
overlap iff ``||w|| <= r``, so the collision probability is ``P(||w||^2 <= r^2)``: the CDF of a
generalized chi-square ``sum_i l_i (z_i + b_i)^2`` with ``l = eig(S)``.

:func:`collision_probability` evaluates it by any method of :data:`METHODS`; each method's
docstring gives its source and whether it is a valid upper bound (recorded in
:data:`VALID_UPPER_BOUND`). The project's default for the safety filter is ``pcc_bound``.
Inputs broadcast over leading batch axes; a single pair returns a ``float``.

Everything is computed in the eigenbasis of ``S`` (``S = V diag(l) V^T``, ``l`` ascending,
``m = V^T mu``); eigenvalues below ``1e-13 * max(l_max, r^2)`` are rounding noise of a singular
``S`` and are set to exactly zero, so singular covariances are handled as the degenerate
Gaussians they are.
"""

from __future__ import annotations

import functools
import inspect
import math
import numbers
import warnings
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from scipy import special

from safety_filter import halfspace, methods
from safety_filter.validation import (
    _ATOL,
    SYMMETRY_RTOL,
    broadcast_batch,
    check_covariance,
    check_method,
    check_points,
    check_radius,
    symmetric_eigh,
)

_ZERO_EIGENVALUE_RTOL = 1e-13
_NEWTON_MAX_STEPS = 60

_SLOW_DRAWS = 1e10
"""Gaussian draws per dimension above which the sampling methods warn (minutes to hours)."""


# ----------------------------------------------------------------------------------------------
# Pairs in the eigenbasis
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pairs:
    """A flat batch of validated robot/obstacle pairs and their relative Gaussian.

    Attributes (``B`` pairs, dimension ``d``; metres and m^2):
        mu_robot, cov_robot, mu_obstacle, cov_obstacle: the inputs, ``(B, d)``/``(B, d, d)``.
        radius: combined radius ``r = radius_robot + radius_obstacle`` ``(B,)``.
        mean: relative mean ``mu = mu_robot - mu_obstacle`` ``(B, d)``.
        cov: relative covariance ``S = cov_robot + cov_obstacle`` ``(B, d, d)``.
        eigval: eigenvalues of ``S``, ascending, tiny ones set to 0 ``(B, d)``.
        eigvec: eigenvectors of ``S`` (columns) ``(B, d, d)``.
        m: the mean in the eigenbasis, ``V^T mu`` ``(B, d)``.
        batch_shape: shape of the caller's batch (``()`` for a single pair).
    """

    mu_robot: np.ndarray
    cov_robot: np.ndarray
    mu_obstacle: np.ndarray
    cov_obstacle: np.ndarray
    radius: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    eigval: np.ndarray
    eigvec: np.ndarray
    m: np.ndarray
    batch_shape: tuple[int, ...]

    @property
    def dim(self) -> int:
        """Spatial dimension (2 or 3)."""
        return self.mean.shape[-1]

    def to_eigenbasis(self, vectors: np.ndarray) -> np.ndarray:
        """Vectors ``(B, ..., d)`` in world coordinates expressed in the eigenbasis of ``S``."""
        return np.einsum("bji,b...j->b...i", self.eigvec, vectors)

    def to_world(self, vectors: np.ndarray) -> np.ndarray:
        """Vectors ``(B, ..., d)`` in the eigenbasis expressed in world coordinates."""
        return np.einsum("bij,b...j->b...i", self.eigvec, vectors)

    def take(self, index: np.ndarray) -> Pairs:
        """The pairs ``index`` (a flat batch, ``batch_shape`` ``(len(index),)``)."""
        values = {f.name: getattr(self, f.name)[index] for f in fields(self)
                  if f.name != "batch_shape"}
        return Pairs(**values, batch_shape=(len(index),))


def make_pairs(
    mu_robot: Any,
    cov_robot: Any,
    mu_obstacle: Any,
    cov_obstacle: Any,
    radius_robot: Any,
    radius_obstacle: Any,
) -> Pairs:
    """Validate and broadcast the inputs of :func:`collision_probability` into :class:`Pairs`.

    ``cov_obstacle=None`` means a deterministic obstacle (zero covariance).
    """
    mu_robot = check_points("mu_robot", mu_robot)
    dim = mu_robot.shape[-1]
    mu_obstacle = check_points("mu_obstacle", mu_obstacle, dim)
    cov_robot = check_covariance("cov_robot", cov_robot, dim)
    if cov_obstacle is None:
        cov_obstacle = np.zeros((dim, dim))
    cov_obstacle = check_covariance("cov_obstacle", cov_obstacle, dim)
    batch, arrays = broadcast_batch(
        mu_robot=(mu_robot, 1),
        cov_robot=(cov_robot, 2),
        mu_obstacle=(mu_obstacle, 1),
        cov_obstacle=(cov_obstacle, 2),
        radius_robot=(check_radius("radius_robot", radius_robot), 0),
        radius_obstacle=(check_radius("radius_obstacle", radius_obstacle), 0),
    )
    mux, covx, mus, covs, rx, rs = (a.reshape((-1,) + a.shape[len(batch):]) for a in arrays)
    return relative_pairs(mux - mus, covx + covs, rx + rs, batch, mux, covx, mus, covs)


def relative_pairs(
    mean: np.ndarray,
    cov: np.ndarray,
    radius: np.ndarray,
    batch_shape: tuple[int, ...],
    mu_robot: np.ndarray | None = None,
    cov_robot: np.ndarray | None = None,
    mu_obstacle: np.ndarray | None = None,
    cov_obstacle: np.ndarray | None = None,
) -> Pairs:
    """:class:`Pairs` from already validated flat relative quantities ``(B, d)``, ``(B, d, d)``,
    ``(B,)``; the robot/obstacle split defaults to a deterministic obstacle at the origin."""
    eigval, eigvec = symmetric_eigh(cov)
    scale = np.maximum(eigval[:, -1], radius**2)
    eigval = np.where(eigval > _ZERO_EIGENVALUE_RTOL * scale[:, None], eigval, 0.0)
    return Pairs(
        mu_robot=mean if mu_robot is None else mu_robot,
        cov_robot=cov if cov_robot is None else cov_robot,
        mu_obstacle=np.zeros_like(mean) if mu_obstacle is None else mu_obstacle,
        cov_obstacle=np.zeros_like(cov) if cov_obstacle is None else cov_obstacle,
        radius=radius,
        mean=mean,
        cov=cov,
        eigval=eigval,
        eigvec=eigvec,
        m=np.einsum("bji,bj->bi", eigvec, mean),
        batch_shape=batch_shape,
    )


# ----------------------------------------------------------------------------------------------
# Shared numerical pieces
# ----------------------------------------------------------------------------------------------


def _ratio_cdf(numerator: np.ndarray, std: np.ndarray) -> np.ndarray:
    """``Phi(numerator / std)``, with the degenerate ``std = 0`` limit ``[numerator >= 0]``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        value = special.ndtr(numerator / std)
    return np.where(std > 0, value, (numerator >= 0).astype(float))


def _interval_probability(mean: np.ndarray, std: np.ndarray, half_width: np.ndarray) -> np.ndarray:
    """``P(|mean + std Z| <= half_width)`` for standard normal ``Z`` (``std = 0`` allowed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        value = special.ndtr((half_width - mean) / std) - special.ndtr((-half_width - mean) / std)
    if np.all(std > 0):  # the common case, without the full-size masks
        return value
    return np.where(std > 0, value, (np.abs(mean) <= half_width).astype(float))


def halfspace_probability(
    direction: np.ndarray, m: np.ndarray, eigval: np.ndarray, radius: np.ndarray
) -> np.ndarray:
    """``P(a^T w <= r) = Phi((r - a^T mu) / sqrt(a^T S a))`` for unit ``a`` (eigenbasis).

    ``direction`` is ``(B, ..., d)`` (several per pair allowed), ``m``, ``eigval`` ``(B, d)``,
    ``radius`` ``(B,)``. The ball ``||w|| <= r`` lies in the half-space ``a^T w <= r``, so
    this is a valid upper bound on the collision probability for every unit ``a``.
    """
    std = np.sqrt(np.einsum("b...i,bi->b...", direction * direction, eigval))
    centre = np.einsum("b...i,bi->b...", direction, m)
    radius = radius.reshape(radius.shape + (1,) * (centre.ndim - 1))
    return _ratio_cdf(radius - centre, std)


def _row_sum(rows: np.ndarray) -> np.ndarray:
    """``rows[0] + rows[1] + ...``: the sum over a short first axis (the order of ``sum``),
    without a reduction's per-call overhead."""
    total = rows[0]
    for row in rows[1:]:
        total = total + row
    return total


def _secular_root(
    m2: np.ndarray, eigval: np.ndarray, beta: np.ndarray, target: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """Root ``c`` of ``sum_i m2_i / (beta + c l_i)^2 = target^2``, starting left of it.

    ``m2``, ``eigval`` are component-first ``(d, B)``; ``beta``, ``target``, ``c`` ``(B,)``.
    ``1 / ||x(c)||`` with ``x_i = m_i / (beta + c l_i)`` is concave and increasing in ``c``
    (it is the More-Sorensen secular function of ``(diag(beta / l) + c)^-1 (m / l)``), so Newton
    steps on ``1/||x|| - 1/target`` from a start with ``||x|| >= target`` increase
    monotonically to the root (or to +inf if there is none; the callers handle that).
    """
    inverse_target = 1.0 / target
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for iteration in range(_NEWTON_MAX_STEPS):
            inverse = 1.0 / (beta + c * eigval)
            x2 = m2 * inverse * inverse
            norm2 = _row_sum(x2)
            inverse_norm = 1.0 / np.sqrt(norm2)
            slope = _row_sum(x2 * eigval * inverse) * inverse_norm / norm2
            step = (inverse_target - inverse_norm) / slope
            step = np.where(np.isfinite(step) & (slope > 0), step, 0.0)
            c = c + step
            # (the first step is a full one except for exact starts: test from the second on)
            if iteration and (np.abs(step) <= 1e-12 * (1.0 + np.abs(c))).all():
                break
    return c


def _unit(vectors: np.ndarray) -> np.ndarray:
    """Rows of ``vectors`` scaled to unit norm (NaN rows where the norm is 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def optimal_halfspace(pairs: Pairs) -> tuple[np.ndarray, np.ndarray]:
    """The optimal half-space bound ``min_a Phi((r - a^T mu) / sqrt(a^T S a))``.

    Returns ``(direction (B, d) in world coordinates, bound (B,))``. The maximiser of
    ``(a^T m - r) / sqrt(a^T L a)`` over unit ``a`` satisfies ``m = (r I + c L) a``
    (Lagrange), a secular equation in ``c`` solved by monotone Newton steps; the candidates of
    its degenerate cases (:mod:`safety_filter.halfspace`) are evaluated beside it and the
    least bound wins. The bound is the exact half-space probability of the returned
    direction, so it is a valid upper bound even where the optimiser is not exact.
    """
    candidates, numerator, std = halfspace.candidates(pairs.m, pairs.eigval, pairs.radius,
                                                      _NEWTON_MAX_STEPS)
    values = _ratio_cdf(numerator, std)
    values[np.isnan(numerator)] = np.inf  # an undefined (NaN) candidate
    best = values.argmin(1)
    rows = np.arange(len(best))
    return pairs.to_world(candidates[rows, best]), values[rows, best]


def halfspace_floor(pairs: Pairs) -> np.ndarray:
    """A lower bound ``(B,)`` of the optimal half-space bound (so of the half-space
    probability of every direction): for every unit ``a``, ``(r - a^T mu) / sqrt(a^T S a)
    >= (r - |mu|) / sqrt(lambda_min(S))`` where ``|mu| > r`` (a negative numerator over the
    smallest standard deviation), and ``>= 0`` (a bound ``>= 1/2``) where ``|mu| <= r``.
    Lets a caller skip :func:`optimal_halfspace` where it cannot be the smallest bound."""
    gap = pairs.radius - np.linalg.norm(pairs.mean, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        floor = special.ndtr(gap / np.sqrt(pairs.eigval[:, 0]))
    return np.where(gap < 0, np.where(np.isfinite(floor), floor, 0.0), 0.5)


def zhu_direction(pairs: Pairs) -> np.ndarray:
    """Zhu 2019's half-space normal ``mu / ||mu||`` (eigenbasis); the top eigenvector of ``S``
    where the means coincide (any unit vector gives a valid bound; this one the tightest)."""
    unit = _unit(pairs.m)
    return np.where(np.isnan(unit), np.eye(pairs.dim)[-1], unit)


def bounding_ellipsoid_matrix(
    cov_robot: np.ndarray, cov_obstacle: np.ndarray, radius: np.ndarray, k_sigma: float
) -> np.ndarray:
    """Shape matrix ``E (B, d, d)`` of the k-sigma bounding volume ``{w : w^T E^-1 w <= 1}``.

    The bounding-volume method enlarges the robot and the obstacle by their k-sigma
    ellipsoids; the enlarged bodies overlap iff ``mu`` lies in the Minkowski sum of the ball of
    radius ``r`` and the two ellipsoids ``k^2 cov_robot``, ``k^2 cov_obstacle``. We use the
    trace-minimal outer ellipsoid of that sum, ``E = (sum_j sqrt(tr E_j)) sum_j E_j /
    sqrt(tr E_j)`` (exact when all three are balls, e.g. Table 1), which keeps the MPC
    constraint a smooth quadratic.
    """
    dim = cov_robot.shape[-1]
    parts = [radius[:, None, None] ** 2 * np.eye(dim), k_sigma**2 * cov_robot,
             k_sigma**2 * cov_obstacle]
    roots = [np.sqrt(np.trace(part, axis1=-2, axis2=-1))[:, None, None] for part in parts]
    total = sum(roots)
    with np.errstate(divide="ignore", invalid="ignore"):
        scaled = [np.where(root > 0, part / root, 0.0) for part, root in zip(parts, roots,
                                                                              strict=True)]
    return total * sum(scaled)


def ellipsoid_quadratic(shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(E^-1 (B, d, d), singular (B,))`` for PSD shape matrices ``E``; a singular ``E`` (an
    ellipsoid with empty interior) gives ``E^-1 = 0`` and ``singular = True``."""
    eigval, eigvec = symmetric_eigh(shape)
    singular = eigval[:, 0] <= _ZERO_EIGENVALUE_RTOL * eigval[:, -1]
    with np.errstate(divide="ignore"):
        inverse = np.where(singular[:, None], 0.0, 1.0 / eigval)
    return np.einsum("bij,bj,bkj->bik", eigvec, inverse, eigvec), singular


def ncx2_threshold(pairs: Pairs) -> np.ndarray:
    """``alpha / lambda_min(S)`` (inf for singular ``S``), the ncx2 bound's CDF argument."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(pairs.eigval[:, 0] > 0, pairs.radius**2 / pairs.eigval[:, 0], np.inf)


def mahalanobis2(pairs: Pairs) -> np.ndarray:
    """``mu^T S^-1 mu`` (inf if ``mu`` has a component in the null space of a singular S)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(pairs.m == 0, 0.0, pairs.m**2 / pairs.eigval)
    return terms.sum(-1)


# ----------------------------------------------------------------------------------------------
# Methods
# ----------------------------------------------------------------------------------------------


def _tanh_sinh(step: float, t_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Tanh-sinh (double-exponential) nodes and weights on (0, 1)."""
    t = np.arange(-t_max, t_max + step / 2, step)
    s = 0.5 * np.pi * np.sinh(t)
    # strictly inside (0, 1) so that Phi^-1 of the nodes is finite
    nodes = np.clip(0.5 * (1.0 + np.tanh(s)), 2.0**-1000, 1.0 - 2.0**-53)
    weights = step * 0.25 * np.pi * np.cosh(t) / np.cosh(s) ** 2
    return nodes, weights / weights.sum()  # integrate constants exactly


# tanh-sinh rules per dimension (step, t_max; every level of a dimension uses its rule), chosen
# with a margin to stay within 1e-8 of a much finer rule, with the axis order of _axis_order, on
# random cases with variance ratios up to 1e6, singular S, means near the boundary, radii from
# 0.01 to 100 standard deviations and the mass well inside the ball (the hardest kind for the
# rule: the closed-form axis steps near the ends of the outer windows); tests/test_probability.py
# holds them to it
_EXACT_NODES = {2: _tanh_sinh(0.14, 2.7), 3: _tanh_sinh(0.16, 2.6)}
# pairs per block: about 2^16 quadrature points (512 kB per temporary, so that a level's few
# temporaries stay in the processor's caches; larger blocks were slower, and much smaller ones
# pay numpy's per-call overhead too often)
_EXACT_BLOCK_POINTS = 2**16


def _ball_probability(
    half: np.ndarray, m: np.ndarray, std: np.ndarray, nodes: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """``P(sum_i (m_i + std_i z_i)^2 <= half^2)`` by nested quadrature (one level per axis).

    The first axis is integrated over its window ``|m_0 + std_0 z| <= half`` after the
    probability-integral transform ``u = Phi(z)`` (so the Gaussian weight is exact and the
    nodes sit where the mass is) with tanh-sinh nodes (which absorb the square-root end points
    of the chord); the remaining axes see the chord ``sqrt(half^2 - w_0^2)``. The last axis
    is the closed form ``Phi((h - m)/s) - Phi((-h - m)/s)``. The caller orders the axes
    (:func:`_axis_order`) so that every level's integrand is smooth. ``std_0 = 0`` is a point
    mass: its window is all of (0, 1) or empty.
    """
    if m.shape[-1] == 1:
        return _interval_probability(m[..., 0], std[..., 0], half)
    x, w = nodes
    m0, s0 = m[..., 0], std[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        lower = np.where(s0 > 0, special.ndtr((-half - m0) / s0), 0.0)
        upper = np.where(s0 > 0, special.ndtr((half - m0) / s0), np.abs(m0) <= half)
    width = np.maximum(upper - lower, 0.0)
    # an empty window still needs finite nodes (0 * Phi^-1(0) would be NaN for std_0 = 0)
    u = np.where(width > 0, lower, 0.5)[..., None] + width[..., None] * x
    # u in [0, 1]; Phi^-1 = -+inf only where std_0 > 0 (a chord of length 0, zero weight)
    w0 = m0[..., None] + s0[..., None] * special.ndtri(u)
    chord = _chord(half[..., None], w0)
    inner = _ball_probability(chord, m[..., None, 1:], std[..., None, 1:], nodes)
    return (inner @ w) * width


def _chord(half: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Half-length ``sqrt(half^2 - offset^2)`` of a chord (0 where the line misses)."""
    return np.sqrt(np.maximum((half - offset) * (half + offset), 0.0))


def _axis_order(m: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Per pair, the order of the eigen-axes (outer to inner) for :func:`_ball_probability`.

    Ascending ``std_i (|m_i| + 3 std_i)``: point masses and axes tangent to the boundary near
    the mass go outside, the axis most normal to it (in standard deviations) is the closed-form
    innermost one, so no level's integrand has a steep step inside its window. The closed form
    of an axis steps where the chord passes ``|m_i|``, over a width of ``std_i``; the weight 3 on
    ``std_i`` puts the wider of two axes with comparable ``std_i |m_i|`` inside, whose step is
    the gentler one for the outer levels (ascending variance alone is far less accurate;
    tests/test_probability.py checks the accuracy this order gives).
    """
    return np.argsort(std * (np.abs(m) + 3.0 * std), axis=-1, kind="stable")


def _exact(pairs: Pairs) -> np.ndarray:
    """Exact probability (generalized chi-square CDF), absolute error <= 1e-8.

    Source: the definition, ``P(||w||^2 <= r^2)`` for ``w ~ N(mu, S)``, integrated in the
    eigenbasis of ``S`` by nested tanh-sinh quadrature over the probability-integral
    transformed axes with a closed-form innermost axis (see :func:`_ball_probability`; axis
    order from :func:`_axis_order`); for isotropic ``S = l I`` by its closed form, the
    non-central chi-square CDF ``F(r^2 / l; d, ||mu||^2 / l)``; in 3-D, for positive definite
    ``S``, by Ruben's series of central chi-square CDFs (:func:`_ruben`) wherever its
    computable truncation bound reaches ``_RUBEN_TOL`` within ``_RUBEN_MAX_TERMS`` terms (the
    quadrature keeps the rest: singular ``S``, large variance ratios, radii or
    non-centralities). Handles anisotropic, singular and zero covariances and coincident
    means. The reference value, counted as a valid upper bound (it is the truth to 1e-8).
    (The paper's "numerical integral" gives 0.1728 on Table 1; the truth is 0.4325.)
    """
    eigval = pairs.eigval
    isotropic = (eigval[:, 0] > 0) & (
        eigval[:, -1] - eigval[:, 0] <= _ISOTROPIC_RTOL * eigval[:, -1])
    if isotropic.all():
        return _isotropic(pairs.m, eigval[:, -1], pairs.radius)
    if not isotropic.any():
        return _series_or_quadrature(pairs.m, eigval, pairs.radius)
    values = np.empty(len(eigval))
    values[isotropic] = _isotropic(pairs.m[isotropic], eigval[isotropic, -1],
                                   pairs.radius[isotropic])
    rest = ~isotropic
    values[rest] = _series_or_quadrature(pairs.m[rest], eigval[rest], pairs.radius[rest])
    return values


def _series_or_quadrature(m: np.ndarray, eigval: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """In 3-D Ruben's series (:func:`_ruben`) where it reaches its bound within the cap,
    the nested quadrature (:func:`_quadrature`) for the rest and in 2-D."""
    if m.shape[-1] != 3:
        return _quadrature(m, eigval, radius)
    values = _ruben(m, eigval, radius)
    rest = np.isnan(values)
    if rest.any():
        values[rest] = _quadrature(m[rest], eigval[rest], radius[rest])
    return values


# relative eigenvalue spread of S below which _exact uses the closed form of S = l_max I: the
# probability changes by about this relative amount between the two
_ISOTROPIC_RTOL = 1e-12


def _isotropic(m: np.ndarray, variance: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """``P(||m + sqrt(variance) z||^2 <= r^2)``: the non-central chi-square CDF."""
    values = special.chndtr(radius**2 / variance, m.shape[-1], (m * m).sum(-1) / variance)
    return np.clip(values, 0.0, 1.0)


def _quadrature(m: np.ndarray, eigval: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """The nested quadrature of :func:`_exact` for eigenbasis means ``m`` and eigenvalues."""
    m = np.abs(m)  # the ball is symmetric under sign flips of any eigen-axis
    std = np.sqrt(eigval)
    dim = m.shape[-1]
    nodes = _EXACT_NODES[dim]
    block = max(1, _EXACT_BLOCK_POINTS // len(nodes[0]) ** (dim - 1))
    values = []
    for i in range(0, len(m), block):
        part = slice(i, i + block)
        order = _axis_order(m[part], std[part])
        values.append(_ball_probability(
            radius[part], np.take_along_axis(m[part], order, -1),
            np.take_along_axis(std[part], order, -1), nodes))
    return np.clip(np.concatenate(values), 0.0, 1.0) if values else np.zeros(0)


# Ruben's series (Ruben 1962, "Probability content of regions under spherical normal
# distributions, IV", Ann. Math. Statist. 33(2); also Kotz, Johnson, Boyd 1967): the CDF of
# Q = sum_j l_j (z_j + m_j / sqrt(l_j))^2 as a mixture of central chi-square CDFs. Constants:
# the truncation bound a pair's series must reach (a probability; half of it is the largest
# error of the returned midpoint), the term cap, how often the bound is checked (terms; both
# paths stop at the same term, so a single pair gives the batched number), and the smallest
# log of the first coefficient (below it c_0 would lose precision to underflow)
_RUBEN_TOL = 1e-10
_RUBEN_MAX_TERMS = 256
_RUBEN_CHECK_EVERY = 4
_RUBEN_MIN_LOG_C0 = -600.0
# log Gamma(d/2 + 1), the normalisation of the chi-square recursion's first density term
_RUBEN_LOG_GAMMA = {dim: math.lgamma(0.5 * dim + 1.0) for dim in (2, 3)}


def _ruben_terms_estimate(half_x: Any, mean_terms: Any, ratio: Any) -> Any:
    """A rough, optimistic estimate of the terms Ruben's series needs (a count; elementwise on
    floats or arrays): the central chi-square factor ``G_{d+2K}(2 half_x)`` is only small
    once ``K`` passes ``half_x`` by a few of its square roots, and the coefficients' tail only
    once ``K`` passes their mean ``mean_terms`` and the geometric decay ``(1 - 1/ratio)^K``
    has set in. Pairs whose estimate is past the term cap go to the quadrature without
    trying the series (it would only spend the cap and fail); the estimate only decides
    where time is spent, the accuracy comes from the bound checked in the loop."""
    return np.minimum(half_x + 4.0 * np.sqrt(half_x),
                      np.maximum(mean_terms + 4.0 * np.sqrt(mean_terms), 10.0 * (ratio - 1.0)))


def _ruben(m: np.ndarray, eigval: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """``P(||w||^2 <= r^2)`` by Ruben's series where it converges within the cap, else NaN.

    ``m``, ``eigval`` are ``(B, d)`` in the eigenbasis (eigenvalues ascending, m^2 and m),
    ``radius`` ``(B,)`` in m. With ``beta = l_min`` (m^2), ``gamma_j = 1 - beta / l_j`` and
    ``delta_j = m_j^2 / l_j``, ``P(Q <= t) = sum_k c_k G_{d+2k}(t / beta)`` (``G_v`` the
    central chi-square CDF with ``v`` degrees of freedom, ``t = r^2``) with
    ``c_0 = prod_j (beta / l_j)^(1/2) exp(-sum_j delta_j / 2)`` and
    ``c_k = (1 / 2k) sum_{i<k} g_{k-i} c_i``, ``g_n = sum_j (gamma_j^n + n delta_j (1 -
    gamma_j) gamma_j^(n-1))``. Every ``c_k >= 0`` and ``sum_k c_k = 1`` because
    ``0 <= gamma_j < 1``, and ``G_v`` falls with ``v``, so after ``K`` terms the rest lies in
    ``[0, (1 - sum_{k<K} c_k) G_{d+2K}(t / beta)]``: a computable bound; the returned value is
    the partial sum plus half of it. The convolution is carried by two running sums per axis
    (``A_j(k) = sum_{i<k} gamma_j^(k-i) c_i``, ``B_j(k) = sum_{i<k} (k-i) gamma_j^(k-i-1) c_i``,
    all non-negative, so no cancellation; the smallest axis has ``gamma = 0`` and contributes
    ``delta_0 c_{k-1}``), and ``G_{v+2} = G_v - p_v``, ``p_{v+2} = p_v (t / 2 beta) / (v/2 + 1)``,
    so each term costs a few multiply-adds per pair and no special function.

    A pair gets NaN (the caller uses the quadrature) where ``S`` is singular (``beta = 0``),
    where the series would need more than the cap (:func:`_ruben_terms_estimate`: large
    variance ratios, radii or non-centralities in units of ``sqrt(beta)``), where ``c_0``
    would underflow, or where the bound has not reached the tolerance within the cap. The
    bound is checked every few terms and a pair stops at the first check it passes.
    """
    count, dim = eigval.shape
    values = np.full(count, np.nan)
    beta = eigval[:, 0]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        scale = beta[:, None] / eigval  # beta / l_j in (0, 1]
        m2 = m * m
        delta = m2 / eigval
        half_x = 0.5 * radius * radius / beta
        mean_terms = 0.5 * (_row_sum((1.0 / scale - 1.0).T) + _row_sum(m2.T) / beta)
        log_c0 = 0.5 * (_row_sum(np.log(scale).T) - _row_sum(delta.T))
        estimate = _ruben_terms_estimate(half_x, mean_terms, eigval[:, -1] / beta)
    index = np.flatnonzero((beta > 0) & (estimate < _RUBEN_MAX_TERMS)
                           & (log_c0 > _RUBEN_MIN_LOG_C0))
    if not len(index):
        return values
    half_x, scale, delta = half_x[index], scale[index], delta[index]
    gamma = [1.0 - scale[:, j] for j in range(1, dim)]
    weight = [scale[:, j] * delta[:, j] for j in range(1, dim)]  # (1 - gamma_j) delta_j
    delta0 = delta[:, 0]
    c = np.exp(log_c0[index])
    with np.errstate(divide="ignore"):
        p = np.exp(0.5 * dim * np.log(half_x) - half_x - _RUBEN_LOG_GAMMA[dim])
    cdf = special.gammainc(0.5 * dim, half_x)
    total, mass = c * cdf, c.copy()
    a_sum = [np.zeros(len(index)) for _ in gamma]
    b_sum = [np.zeros(len(index)) for _ in gamma]
    for k in range(1, _RUBEN_MAX_TERMS):
        new = delta0 * c
        for j, (g, wt) in enumerate(zip(gamma, weight, strict=True)):
            s = a_sum[j] + c
            b_sum[j] = g * b_sum[j] + s
            a_sum[j] = g * s
            new = new + (a_sum[j] + wt * b_sum[j])
        c = new * (0.5 / k)
        cdf = cdf - p
        p = p * half_x / (0.5 * dim + k)
        total = total + c * cdf
        mass = mass + c
        if k % _RUBEN_CHECK_EVERY:
            continue
        bound = (1.0 - mass) * (cdf - p)  # (1 - sum_{i<=k} c_i) G_{d+2(k+1)}
        done = bound < _RUBEN_TOL
        if done.any():
            values[index[done]] = total[done] + 0.5 * bound[done]
            keep = ~done
            if not keep.any():
                break
            index, half_x, delta0, c, p, cdf, total, mass = (
                v[keep] for v in (index, half_x, delta0, c, p, cdf, total, mass))
            gamma, weight, a_sum, b_sum = ([v[keep] for v in group]
                                           for group in (gamma, weight, a_sum, b_sum))
    return np.clip(values, 0.0, 1.0)


def _ruben_single(m: list[float], eigval: list[float], radius: float) -> float | None:
    """:func:`_ruben` of one 3-D pair in Python floats (the same operations in the same order),
    or ``None`` where :func:`_ruben` gives NaN (the caller then uses the quadrature).
    ``m``, ``eigval`` in the eigenbasis, eigenvalues ascending (m, m^2); ``radius`` in m."""
    dim = len(eigval)
    beta = eigval[0]
    if not beta > 0:
        return None
    scale = [beta / v for v in eigval]
    m2 = [v * v for v in m]
    delta = [a / v for a, v in zip(m2, eigval, strict=True)]
    half_x = 0.5 * radius * radius / beta
    inverse = 0.0
    for v in scale:
        inverse = inverse + (1.0 / v - 1.0)
    mean_terms = 0.5 * (inverse + functools.reduce(float.__add__, m2) / beta)
    log_c0 = 0.5 * (functools.reduce(float.__add__, [math.log(v) for v in scale])
                    - functools.reduce(float.__add__, delta))
    if not (_ruben_terms_estimate(half_x, mean_terms, eigval[-1] / beta) < _RUBEN_MAX_TERMS
            and log_c0 > _RUBEN_MIN_LOG_C0):
        return None
    g1, g2 = 1.0 - scale[1], 1.0 - scale[2]
    w1, w2 = scale[1] * delta[1], scale[2] * delta[2]
    delta0 = delta[0]
    c = math.exp(log_c0)
    p = (math.exp(0.5 * dim * math.log(half_x) - half_x - _RUBEN_LOG_GAMMA[dim])
         if half_x > 0 else 0.0)
    cdf = float(special.gammainc(0.5 * dim, half_x))
    total, mass = c * cdf, c
    a1 = a2 = b1 = b2 = 0.0
    half_dim = 0.5 * dim
    for k in range(1, _RUBEN_MAX_TERMS):
        s = a1 + c
        b1 = g1 * b1 + s
        a1 = g1 * s
        new = delta0 * c + (a1 + w1 * b1)
        s = a2 + c
        b2 = g2 * b2 + s
        a2 = g2 * s
        c = (new + (a2 + w2 * b2)) * (0.5 / k)
        cdf = cdf - p
        p = p * half_x / (half_dim + k)
        total = total + c * cdf
        mass = mass + c
        if k % _RUBEN_CHECK_EVERY == 0:
            bound = (1.0 - mass) * (cdf - p)
            if bound < _RUBEN_TOL:
                return min(max(total + 0.5 * bound, 0.0), 1.0)
    return None


def _exact_single(
    mu_robot: Any, cov_robot: Any, mu_obstacle: Any, cov_obstacle: Any, radius_robot: Any,
    radius_obstacle: Any,
) -> float | None:
    """:func:`_exact` of one pair without the batch machinery, or ``None`` if the inputs are
    not plainly one valid pair (the caller then takes the general, fully validated path).

    "Plainly valid": numeric, finite, of the core shapes, radii >= 0, covariances symmetric
    to the validation's tolerance (and symmetrised as it does) with non-negative principal
    minors (so positive semi-definite; anything this accepts the general path accepts too, and
    the numbers are the same).
    """
    if np.ndim(radius_robot) or np.ndim(radius_obstacle):
        return None
    try:
        mean_r = np.asarray(mu_robot, dtype=float)
        mean_o = np.asarray(mu_obstacle, dtype=float)
        cov_r = np.asarray(cov_robot, dtype=float)
        cov_o = None if cov_obstacle is None else np.asarray(cov_obstacle, dtype=float)
        radius = float(radius_robot) + float(radius_obstacle)
        radii_ok = float(radius_robot) >= 0 and float(radius_obstacle) >= 0
    except (TypeError, ValueError):
        return None
    dim = mean_r.shape[-1] if mean_r.ndim == 1 else 0
    shape = (dim, dim)
    if (dim not in (2, 3) or mean_o.shape != (dim,) or cov_r.shape != shape
            or (cov_o is not None and cov_o.shape != shape) or not radii_ok):
        return None
    if not (np.isfinite(mean_r).all() and np.isfinite(mean_o).all() and np.isfinite(radius)):
        return None
    cov_r = _plainly_psd(cov_r)
    cov_o = None if cov_o is None else _plainly_psd(cov_o)
    if cov_r is None or (cov_obstacle is not None and cov_o is None):
        return None
    cov = cov_r if cov_o is None else cov_r + cov_o
    mean = mean_r - mean_o
    # in Python floats from here: the operations of the batched path, element by element
    if dim == 2:  # the closed form of symmetric_eigh, in scalars
        a, b, c = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])
        half_gap = math.hypot(0.5 * (a - c), b)
        big = 0.5 * (a + c) + half_gap
        small = (a * c - b * b) / big if big > 0 else 0.5 * (a + c) - half_gap
        angle = 0.5 * math.atan2(2.0 * b, a - c)
        cos, sin = math.cos(angle), math.sin(angle)
        x, y = float(mean[0]), float(mean[1])
        eigval, m = [small, big], [cos * y - sin * x, cos * x + sin * y]
    else:
        values, vectors = np.linalg.eigh(cov)
        eigval, m = values.tolist(), (vectors.T @ mean).tolist()
    scale = max(eigval[-1], radius**2)
    eigval = [v if v > _ZERO_EIGENVALUE_RTOL * scale else 0.0 for v in eigval]
    if eigval[0] > 0 and eigval[-1] - eigval[0] <= _ISOTROPIC_RTOL * eigval[-1]:
        return float(_isotropic(np.array(m), eigval[-1], radius))
    if dim == 3:
        value = _ruben_single(m, eigval, radius)
        if value is not None:
            return value
    std = [math.sqrt(v) for v in eigval]
    m = [abs(v) for v in m]
    key = [s * (v + 3.0 * s) for v, s in zip(m, std, strict=True)]  # the order of _axis_order
    order = sorted(range(dim), key=key.__getitem__)  # (a stable sort)
    value = _ball_single(radius, np.array([m[i] for i in order]),
                         np.array([std[i] for i in order]), _EXACT_NODES[dim])
    return min(max(value, 0.0), 1.0)


def _ball_single(
    half: float, m: np.ndarray, std: np.ndarray, nodes: tuple[np.ndarray, np.ndarray]
) -> float:
    """:func:`_ball_probability` of one pair, with its outermost level in scalars."""
    x, w = nodes
    m0, s0 = float(m[0]), float(std[0])
    if s0 > 0:
        lower, upper = special.ndtr((-half - m0) / s0), special.ndtr((half - m0) / s0)
    else:
        lower, upper = 0.0, float(abs(m0) <= half)
    width = max(upper - lower, 0.0)
    if width == 0:
        return 0.0
    chord = _chord(half, m0 + s0 * special.ndtri(lower + width * x))
    if len(m) == 2:
        inner = _interval_probability(m[1], std[1], chord)
    else:
        rest = (len(x), len(m) - 1)
        inner = _ball_probability(chord, np.broadcast_to(m[1:], rest),
                                  np.broadcast_to(std[1:], rest), nodes)
    return float(inner @ w) * float(width)


def _plainly_psd(cov: np.ndarray) -> np.ndarray | None:
    """``cov`` symmetrised as :func:`~safety_filter.validation.check_covariance` does, if it is
    finite, symmetric to that check's tolerance and has all principal minors >= 0 (so it is
    positive semi-definite); else ``None``. (In Python floats: the same IEEE operations as
    the array expressions, without their per-call overhead on a 2x2 or 3x3 matrix.)"""
    c = cov.tolist()
    n = len(c)
    entries = [v for row in c for v in row]
    if not all(math.isfinite(v) for v in entries):
        return None
    scale = max(abs(v) for v in entries)
    asymmetry = max(abs(c[i][j] - c[j][i]) for i in range(n) for j in range(n))
    if asymmetry > SYMMETRY_RTOL * scale + _ATOL:
        return None
    c = [[0.5 * (c[i][j] + c[j][i]) for j in range(n)] for i in range(n)]
    if n == 2:
        (a, b), (_, d) = c
        return np.array(c) if a >= 0 and d >= 0 and a * d - b * b >= 0 else None
    (a, b, e), (_, d, f), (_, _, g) = c
    if min(a, d, g, a * d - b * b, a * g - e * e, d * g - f * f) < 0:
        return None
    determinant = a * (d * g - f * f) - b * (b * g - f * e) + e * (b * f - d * e)
    return np.array(c) if determinant >= 0 else None


def _rng(rng: int | np.random.Generator | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _sample_fraction(
    terms: list[tuple[np.ndarray, np.ndarray]],
    radius: np.ndarray,
    n_samples: int,
    rng: int | np.random.Generator | None,
) -> np.ndarray:
    """Fraction of ``n_samples`` draws of ``w = sum_j (mean_j + L_j z_j)`` with ``||w|| <= r``.

    ``terms`` are ``(mean (B, d), square root (B, d, d))`` of independent Gaussians; draws
    are made in blocks of about 2^20 per component to bound memory.
    """
    if isinstance(n_samples, bool) or not isinstance(n_samples, numbers.Integral) \
            or n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    generator = _rng(rng)
    batch, dim = terms[0][0].shape
    draws = float(n_samples) * batch * len(terms)
    if draws > _SLOW_DRAWS:
        warnings.warn(
            f"sampling {batch} pairs x {n_samples} samples ({draws:.2g} Gaussian draws per "
            "dimension) takes a long time; method='exact' gives the probability faster and "
            "without sampling error", stacklevel=4)
    block = max(1, 2**20 // batch)
    hits = np.zeros(batch)
    for start in range(0, int(n_samples), block):
        size = min(block, int(n_samples) - start)
        z = generator.standard_normal((len(terms), dim, size, batch))
        norm2 = np.zeros((size, batch))
        for i in range(dim):  # component i of w: d^2 multiply-adds over (size, batch) arrays
            component = sum(mean[:, i] + sum(root[:, i, j] * z[t, j] for j in range(dim))
                            for t, (mean, root) in enumerate(terms))
            norm2 += component * component
        hits += (norm2 <= radius**2).sum(0)
    return hits / int(n_samples)


def _sqrt_psd(cov: np.ndarray) -> np.ndarray:
    """Symmetric square roots of PSD matrices ``(B, d, d)`` (singular allowed)."""
    eigval, eigvec = symmetric_eigh(cov)
    return np.einsum("bij,bj,bkj->bik", eigvec, np.sqrt(np.maximum(eigval, 0.0)), eigvec)


def _monte_carlo(
    pairs: Pairs, n_samples: int = 1_000_000, rng: int | np.random.Generator | None = 0
) -> np.ndarray:
    """Monte Carlo estimate: fraction of ``n_samples`` draws of ``w ~ N(mu, S)`` in the ball.

    Source: the definition. An estimate, NOT a bound (standard error
    ``sqrt(p (1 - p) / n_samples)``).
    ``rng`` is a ``numpy.random.Generator`` or a seed for ``default_rng`` (default 0).
    """
    return _sample_fraction([(pairs.mean, _sqrt_psd(pairs.cov))], pairs.radius, n_samples, rng)


def _lambert2008(
    pairs: Pairs, n_samples: int = 10_000, rng: int | np.random.Generator | None = 0
) -> np.ndarray:
    """Lambert, Gruyer, Saint Pierre 2008, "A fast Monte Carlo algorithm for collision
    probability estimation": the double sum over robot and obstacle samples approximated by a
    single sum over ``n_samples`` paired draws ``(x_i, s_i)``. An unbiased estimate, NOT a
    bound (the paper reports 0.4280 on Table 1; the truth is 0.4325 +- 0.005 at 1e4 draws).
    """
    terms = [(pairs.mu_robot, _sqrt_psd(pairs.cov_robot)),
             (-pairs.mu_obstacle, _sqrt_psd(pairs.cov_obstacle))]
    return _sample_fraction(terms, pairs.radius, n_samples, rng)


def _bounding_volume(pairs: Pairs, k_sigma: float = 3.0) -> np.ndarray:
    """Bounding volume (Park 2012 ITOMP; Kamel 2017): enlarge robot and obstacle by their
    ``k_sigma`` uncertainty ellipsoids; 1 if the enlarged bodies' interiors overlap, else 0.

    The overlap region is the outer ellipsoid of :func:`bounding_ellipsoid_matrix`. NOT a valid
    upper bound: it is 0 for any mean outside the enlarged volume, where the true probability
    is positive.
    """
    if not k_sigma >= 0:
        raise ValueError(f"k_sigma must be >= 0, got {k_sigma}")
    inverse, singular = ellipsoid_quadratic(
        bounding_ellipsoid_matrix(pairs.cov_robot, pairs.cov_obstacle, pairs.radius, k_sigma)
    )
    inside = np.einsum("bi,bij,bj->b", pairs.mean, inverse, pairs.mean) < 1.0
    return (inside & ~singular).astype(float)


def _park2018(pairs: Pairs) -> np.ndarray:
    """Park, Park, Manocha 2018, "Fast and bounded probabilistic collision detection": volume
    of the ball of radius ``r`` times the maximum of the density of ``w`` over the ball (at
    ``mu`` if inside, else at the Lagrange point on the sphere), clipped to 1. A valid upper
    bound (2.0 before clipping on Table 1). For singular ``S`` the density is unbounded on its
    support: 1 if the support meets the ball, else 0.
    """
    dim, m, eigval, radius = pairs.dim, pairs.m, pairs.eigval, pairs.radius
    outside = (m**2).sum(-1) > radius**2
    # closest point in the Mahalanobis metric: w_i = m_i / (1 + nu l_i), ||w|| = r, nu >= 0
    nu = _secular_root((m**2).T, eigval.T, np.ones_like(radius), np.maximum(radius, 1e-300),
                       np.zeros_like(radius))
    point = np.where(outside[:, None], m / (1.0 + nu[:, None] * eigval), m)
    singular = eigval[:, 0] == 0
    safe = np.where(singular[:, None], 1.0, eigval)
    log_density = -0.5 * (((point - m) ** 2 / safe).sum(-1) + np.log(safe).sum(-1)
                          + dim * np.log(2 * np.pi))
    log_volume = 0.5 * dim * np.log(np.pi) - special.gammaln(0.5 * dim + 1) + dim * np.log(
        np.maximum(radius, 1e-300))
    regular = np.minimum(1.0, np.exp(np.minimum(log_volume + log_density, 0.0)))
    null_distance2 = np.where(eigval > 0, 0.0, m**2).sum(-1)
    return np.where(singular, (null_distance2 <= radius**2).astype(float), regular)


def _zhu2019(pairs: Pairs) -> np.ndarray:
    """Zhu, Alonso-Mora 2019, "Chance-constrained collision avoidance for MAVs in dynamic
    environments": the linearised chance constraint ``P <= Phi((r - a^T mu)/sqrt(a^T S a))``
    with ``a = mu / ||mu||``. A valid upper bound (the ball lies in the half-space
    ``a^T w <= r``). Coincident means use the top eigenvector of ``S``.
    """
    return halfspace_probability(zhu_direction(pairs), pairs.m, pairs.eigval, pairs.radius)


def _hardy2013(pairs: Pairs) -> np.ndarray:
    """Hardy, Campbell 2013, "Contingency planning over probabilistic obstacle predictions":
    the ball replaced by its bounding box aligned with the eigenvectors of ``S`` (the
    minimum-area box in whitened coordinates); the probability of the box is the product of
    the 1-D interval probabilities. A valid upper bound (0.5152 on Table 1; the paper's 0.1601
    is below the truth 0.4325 and not reproducible by any valid box).
    """
    std = np.sqrt(pairs.eigval)
    return np.prod(_interval_probability(pairs.m, std, pairs.radius[:, None]), -1)


def _thomas2021(pairs: Pairs) -> np.ndarray:
    """Thomas, Mastrogiovanni, Baglietto 2021 (the paper): ``F_chi2_n(lambda_max(S^-1) (alpha -
    ||mu||^2))`` (0 if the argument is negative), i.e. the paper's corollary evaluated with the
    CDF at ``x = mu``; gives the paper's 0.1772 on Table 1. NOT a valid upper bound: Lemma 3
    treats the random ``x`` as fixed; the value is 0 whenever ``||mu|| >= r`` although the true
    probability is not (0.1772 < truth 0.4325 on Table 1).
    """
    gap = pairs.radius**2 - (pairs.mean**2).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        scaled = np.where(gap > 0, gap / pairs.eigval[:, 0], 0.0)
    return special.chdtr(pairs.dim, scaled)


def _ncx2_bound(pairs: Pairs) -> np.ndarray:
    """Non-central chi-square bound: ``||w||^2 >= lambda_min(S) ||S^-1/2 w||^2``, so
    ``P <= F_ncx2(alpha / lambda_min(S); n, mu^T S^-1 mu)``. A valid upper bound, exact for
    isotropic ``S`` (project notes; Table 1: equals the exact 0.4325). 1 for singular ``S``.
    """
    threshold = ncx2_threshold(pairs)
    finite = np.isfinite(threshold)
    value = special.chndtr(np.where(finite, threshold, 0.0), pairs.dim,
                           np.where(finite, mahalanobis2(pairs), 0.0))
    return np.where(finite, value, 1.0)


def _halfspace_bound(pairs: Pairs) -> np.ndarray:
    """Optimal half-space bound ``min_a Phi((r - a^T mu) / sqrt(a^T S a))`` over unit ``a``
    (Zhu 2019 is ``a = mu / ||mu||``). A valid upper bound for every ``a``; the optimum is a
    Lagrange-multiplier root in the eigenbasis (:func:`optimal_halfspace`). Tighter than the
    ncx2 bound for strongly anisotropic ``S``.
    """
    return optimal_halfspace(pairs)[1]


def _pcc_bound(pairs: Pairs) -> np.ndarray:
    """The project's bound: ``min(ncx2_bound, halfspace_bound)``. A valid upper bound (the
    minimum of two); the default constraint of the safety filter.
    """
    return np.minimum(_ncx2_bound(pairs), _halfspace_bound(pairs))


_METHODS: dict[str, Callable[..., np.ndarray]] = methods.functions(globals(), "probability")

#: Names of every method of :func:`collision_probability` (:data:`safety_filter.methods.METHODS`).
METHODS: tuple[str, ...] = tuple(_METHODS)

#: Whether each method is guaranteed ``>= exact`` for every input (estimates are not bounds).
VALID_UPPER_BOUND: dict[str, bool] = {
    name: method.valid_bound for name, method in methods.METHODS.items()}


def method_doc(method: str) -> str:
    """The docstring of ``method`` (its source and whether it is a valid upper bound)."""
    return inspect.getdoc(_METHODS[check_method(method, METHODS)]) or ""


@functools.cache
def _accepted_options(method: str) -> frozenset[str]:
    return frozenset(inspect.signature(_METHODS[method]).parameters) - {"pairs"}


def evaluate(pairs: Pairs, method: str = "exact", **options: Any) -> np.ndarray:
    """Collision probability of validated :class:`Pairs`, flat ``(B,)``."""
    function = _METHODS[check_method(method, METHODS)]
    accepted = _accepted_options(method)
    unknown = set(options) - accepted
    if unknown:
        raise ValueError(
            f"unknown option(s) {', '.join(sorted(unknown))} for method {method!r}; "
            f"accepted: {', '.join(sorted(accepted)) or 'none'}"
        )
    return function(pairs, **options)


def collision_probability(
    mu_robot: Any,
    cov_robot: Any,
    mu_obstacle: Any,
    cov_obstacle: Any,
    radius_robot: Any,
    radius_obstacle: Any,
    method: str = "exact",
    **options: Any,
) -> float | np.ndarray:
    """Probability that the robot sphere and the obstacle sphere overlap.

    Args:
        mu_robot, mu_obstacle: centre means ``(..., d)`` in metres, ``d`` in ``{2, 3}``.
        cov_robot, cov_obstacle: centre covariances ``(..., d, d)`` in m^2 (symmetric PSD;
            singular allowed; ``cov_obstacle=None`` for a deterministic obstacle).
        radius_robot, radius_obstacle: radii ``(...)`` in metres (>= 0).
        method: one of :data:`METHODS` (see each method's docstring via :func:`method_doc`).
        **options: method options (``n_samples``, ``rng`` for the sampling methods,
            ``k_sigma`` for ``bounding_volume``).

    Leading batch axes of all inputs broadcast together. Returns a ``float`` for a single pair,
    else an array of the batch shape. Raises ``ValueError`` for invalid input.
    """
    check_method(method, METHODS)
    if method == "exact" and not options:
        value = _exact_single(mu_robot, cov_robot, mu_obstacle, cov_obstacle, radius_robot,
                              radius_obstacle)
        if value is not None:
            return value
    pairs = make_pairs(mu_robot, cov_robot, mu_obstacle, cov_obstacle, radius_robot,
                       radius_obstacle)
    values = evaluate(pairs, method, **options).reshape(pairs.batch_shape)
    return float(values) if values.ndim == 0 else values
