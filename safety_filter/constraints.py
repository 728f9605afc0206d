"""Smooth MPC forms of the chance constraint ``P(collision) <= epsilon``.

For the relative mean ``d = p_robot - p_obstacle`` (metres) and covariances held fixed during
one MPC solve, every method of :data:`CONSTRAINT_METHODS` gives

    g(d) = d^T quadratic d + linear^T d - offset >= 0,

with ``quadratic`` positive semi-definite (so ``g`` is convex in ``d``). ``epsilon`` is the
maximum allowed probability that the two spheres overlap. Scaling (the MPC's L1 slack
penalty relies on ``g`` being O(1) near the boundary): the quadratic forms are normalised to
``offset = 1`` (``g = d^T A d - 1``, dimensionless), the linear forms to a unit-norm
``linear`` (``g`` = signed distance in metres to the half-space boundary). A constraint that
holds everywhere is ``(0, 0, -1)`` (``g = 1``), one that cannot hold is ``(0, 0, 1)``.

Forms (``S = cov_robot + cov_obstacle``, ``r = radius_robot + radius_obstacle``,
``alpha = r^2``, ``z = Phi^-1(1 - epsilon)``):

* ``ncx2_bound``: ``d^T S^-1 d >= kappa``, ``kappa`` the non-centrality at which
  ``F_ncx2(alpha / lambda_min(S); n, kappa) = epsilon`` (``kappa = 0`` -- always satisfied --
  if the central chi-square already gives ``<= epsilon``; cannot hold for singular ``S``).
* ``halfspace_bound``: ``a^T d >= r + z sqrt(a^T S a)`` with ``a`` the optimal half-space
  direction at ``d_ref``.
* ``zhu2019``: the same with ``a = d_ref / ||d_ref||``.
* ``pcc_bound``: per pair, the ``ncx2_bound`` or ``halfspace_bound`` form, whichever bound is
  smaller (less conservative) at ``d_ref``.
* ``thomas2021``: the paper's ``||d||^2 >= alpha - F_chi2^-1(epsilon) / lambda_max(S^-1)``.
  NOT valid: it allows ``||d|| < r`` (inside the combined radius); at ``epsilon = 0.1``,
  ``S = 0.04 I``, ``r = 0.4`` its boundary has a true collision probability of 0.42.
* ``bounding_volume``: ``d^T E^-1 d >= 1``, ``E`` the k-sigma bounding ellipsoid
  (:func:`safety_filter.probability.bounding_ellipsoid_matrix`); ignores ``epsilon``.
  NOT valid (a geometric margin, not a probability bound).

Every valid method's region ``g(d) >= 0`` implies ``P_exact(collision) <= epsilon``.

One call serves a whole filter step (every planned step x neighbour), so the batch is small
(30-200 pairs) and the cost is numpy's per-operation overhead: 2x2 eigen-decompositions in
closed form, a fast accept of exactly symmetric positive definite covariances (validation's
eigenvalues otherwise), the half-space candidates as one CasADi call
(:mod:`safety_filter.halfspace`), the ncx2 table as one cubic per interval.
``pcc bench constraints`` times it against the implementation before these changes (same
numbers to ~1e-14, tested to 1e-10).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import casadi
import numpy as np
from scipy import special

from safety_filter import methods, probability
from safety_filter.validation import (
    broadcast_batch,
    check_covariance,
    check_epsilon,
    check_method,
    check_points,
    check_radius,
)

#: The methods with an MPC form (:data:`safety_filter.methods.METHODS`).
CONSTRAINT_METHODS: tuple[str, ...] = methods.CONSTRAINT_METHODS


@dataclass(frozen=True)
class ConstraintCoefficients:
    """``g(d) = d^T quadratic d + linear^T d - offset >= 0`` on ``d = p_robot - p_obstacle``.

    Attributes: ``quadratic (..., d, d)`` (PSD), ``linear (..., d)``, ``offset (...)``.
    """

    quadratic: np.ndarray
    linear: np.ndarray
    offset: np.ndarray

    def values(self, d: Any) -> np.ndarray:
        """``g`` at relative means ``d (..., d)`` (broadcast against the batch)."""
        d = np.asarray(d, dtype=float)
        return (
            np.einsum("...i,...ij,...j->...", d, self.quadratic, d)
            + np.einsum("...i,...i->...", self.linear, d)
            - self.offset
        )


def _select(mask: np.ndarray, first: tuple, second: tuple) -> tuple:
    """Per pair, the coefficients ``first`` where ``mask`` else ``second``."""
    return tuple(
        np.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
        for a, b in zip(first, second, strict=True)
    )


def _quadratic_form(matrix: np.ndarray, kappa: np.ndarray, possible: np.ndarray | None = None
                    ) -> tuple:
    """``d^T matrix d >= kappa`` normalised to offset 1; ``kappa <= 0`` always holds, and
    where ``possible`` is False the constraint can never hold (``(0, 0, 1)``)."""
    batch, dim = matrix.shape[0], matrix.shape[-1]
    positive = kappa > 0
    if possible is not None:
        positive &= possible
    with np.errstate(divide="ignore", invalid="ignore"):
        scaled = matrix / np.where(positive, kappa, 1.0)[:, None, None]
    offset = np.where(positive, 1.0, -1.0)  # -1: always holds
    if possible is not None:
        offset[~possible] = 1.0
    return np.where(positive[:, None, None], scaled, 0.0), np.zeros((batch, dim)), offset


_KAPPA_NODES = 600
# thresholds beyond: the large-ball expansion (chndtrinc takes milliseconds there; the
# expansion's CDF error is < 2e-8 beyond 1e7 and on the safe side for eps < 0.5)
_KAPPA_ASYMPTOTIC = 1e7
TABLE_EPSILONS = 8
"""Most distinct values of ``epsilon`` one :func:`ncx2_noncentrality` call serves from the
cached tables (each value costs a table); more take ``scipy.special.chndtrinc`` per pair."""


def _kappa_scale(threshold: np.ndarray, epsilon: float) -> np.ndarray:
    return (np.sqrt(threshold) + abs(special.ndtri(1.0 - epsilon)) + 1.0) ** 2


def _kappa_nodes(t: np.ndarray, central: np.ndarray, dim: int, epsilon: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``q`` and ``dq/dt`` of :class:`_KappaTable` at nodes ``t``; ``kappa = 0`` where
    ``central`` (the table's first node, the central chi-square quantile)."""
    x = np.exp(t)
    kappa = np.zeros_like(x)
    kappa[~central] = special.chndtrinc(x[~central], dim, epsilon)
    y = np.sqrt(kappa * x)
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.sqrt(kappa / x) * special.ive(0.5 * dim - 1, y) / special.ive(0.5 * dim, y)
    slope = np.where(kappa > 0, slope, dim / x)  # the central chi-square limit
    scale = _kappa_scale(x, epsilon)
    dscale = np.sqrt(scale / x)  # d scale / dx
    return kappa / scale, x * (slope / scale - kappa * dscale / scale**2)


class _KappaTable:
    """Cubic Hermite table of the ncx2 non-centrality over ``t = log(threshold)``.

    Tabulates ``q = kappa / (sqrt(x) + |z| + 1)^2``, smooth from ``kappa = 0`` at the central
    quantile to ``kappa ~ (sqrt(x) + z)^2``, with its exact derivative from ``dkappa/dx =
    sqrt(kappa / x) I_{k/2-1}(sqrt(kappa x)) / I_{k/2}(sqrt(kappa x))``, on ``_KAPPA_NODES``
    nodes, as one cubic per interval in powers of the position ``s`` in the interval. The
    nodes come from ``scipy.special.chndtrinc`` (slow per value, too slow for every MPC
    step), so they are computed lazily: an interval's nodes when a threshold first falls in
    it (a filter step needs a few of the intervals; a new ``epsilon`` of the risk budget
    costs those, not the whole table). Every node and coefficient is the number the whole
    table would have; the interpolated CDF is within 1e-9 of ``epsilon`` (tested).
    """

    def __init__(self, dim: int, epsilon: float):
        self.dim, self.epsilon = dim, epsilon
        self.quantile = special.chdtri(dim, 1.0 - epsilon)  # F_chi2^-1(epsilon; dim)
        self._t = np.linspace(np.log(self.quantile), np.log(_KAPPA_ASYMPTOTIC), _KAPPA_NODES)
        self._step = self._t[1] - self._t[0]
        self.t0, self.inverse_step = self._t[0], 1.0 / self._step
        self.shift = abs(special.ndtri(1.0 - epsilon)) + 1.0
        self.intervals = _KAPPA_NODES - 1
        self._q, self._dq = np.zeros(_KAPPA_NODES), np.zeros(_KAPPA_NODES)
        self._node_ready = np.zeros(_KAPPA_NODES, dtype=bool)
        self._coefficients = np.zeros((self.intervals, 4))
        self._ready = np.zeros(self.intervals, dtype=bool)

    def coefficients(self, interval: np.ndarray) -> np.ndarray:
        """The cubic's coefficients ``(len(interval), 4)`` of every interval index."""
        ready = self._ready[interval]
        if not ready.all():
            missing = np.unique(interval[~ready])
            nodes = np.union1d(missing, missing + 1)
            new = nodes[~self._node_ready[nodes]]
            if new.size:
                self._q[new], self._dq[new] = _kappa_nodes(self._t[new], new == 0, self.dim,
                                                           self.epsilon)
                self._node_ready[new] = True
            q0, q1 = self._q[missing], self._q[missing + 1]
            m0, m1 = self._step * self._dq[missing], self._step * self._dq[missing + 1]
            self._coefficients[missing] = np.stack(
                [q0, m0, 3 * (q1 - q0) - 2 * m0 - m1, 2 * (q0 - q1) + m0 + m1], -1)
            self._ready[missing] = True
        return self._coefficients[interval]


@functools.lru_cache(maxsize=256)
def _kappa_table(dim: int, epsilon: float) -> _KappaTable:
    """The (lazily filled) table of ``(dim, epsilon)``, shared by every caller."""
    return _KappaTable(dim, epsilon)


def _interpolated_kappa(threshold: np.ndarray, tables: list[_KappaTable], group: np.ndarray
                        ) -> np.ndarray:
    """The tables' ``kappa`` (meaningful where the central chi-square exceeds ``epsilon``):
    pair ``j`` reads ``tables[group[j]]``."""
    t0, inverse_step, shift = (np.array([getattr(t, name) for t in tables])[group]
                               for name in ("t0", "inverse_step", "shift"))
    position = (np.log(threshold) - t0) * inverse_step
    i = np.minimum(np.maximum(position, 0.0), _KAPPA_NODES - 2).astype(int)
    s = position - i
    if len(tables) == 1:
        c = tables[0].coefficients(i).T
    else:
        c = np.empty((len(i), 4))
        for g, table in enumerate(tables):
            rows = group == g
            c[rows] = table.coefficients(i[rows])
        c = c.T
    value = ((c[3] * s + c[2]) * s + c[1]) * s + c[0]
    return np.maximum(value * (np.sqrt(threshold) + shift) ** 2, 0.0)


def _above_central_quantile(threshold: np.ndarray, dim: int, epsilon: np.ndarray,
                            tables: list[_KappaTable], group: np.ndarray) -> np.ndarray:
    """``F_chi2(threshold; dim) > epsilon``: against the tables' quantiles, with
    ``scipy.special.chndtr`` only within 1e-9 of them (the two agree far closer than that)."""
    quantile = np.array([t.quantile for t in tables])[group]
    needed = threshold > quantile * (1.0 + 1e-9)
    close = (threshold >= quantile * (1.0 - 1e-9)) & ~needed
    if close.any():
        needed[close] = special.chndtr(threshold[close], dim, 0.0) > epsilon[close]
    return needed


def ncx2_noncentrality(threshold: np.ndarray, dim: int, epsilon: np.ndarray) -> np.ndarray:
    """``kappa`` with ``F_ncx2(threshold; dim, kappa) = epsilon``, 0 where the central
    chi-square already gives ``F(threshold; dim, 0) <= epsilon`` (the constraint always holds).

    For at most :data:`TABLE_EPSILONS` distinct values of ``epsilon`` (one, or the few values
    of the risk budget's grid the filter plans with): a cached table per ``(dim, epsilon)``
    (:func:`_kappa_table`), every pair reading its value's table (so a pair gets the number a
    uniform ``epsilon`` gives it) and, beyond ``threshold = 1e7``, the large-ball expansion
    ``sqrt(kappa) = R + z - (n - 1) / (2 (R + z))`` (``R = sqrt(threshold)``,
    ``z = Phi^-1(1 - eps)``; CDF error O(1/R^2)); ``scipy.special.chndtrinc`` per pair for
    more distinct values.
    """
    threshold, epsilon = np.asarray(threshold, float), np.asarray(epsilon, float)
    shape = np.broadcast_shapes(threshold.shape, epsilon.shape)
    threshold = np.broadcast_to(threshold, shape).ravel()
    epsilon = np.broadcast_to(epsilon, shape).ravel()
    if len(epsilon) and (epsilon == epsilon[0]).all():
        values, group = epsilon[:1], np.zeros(len(epsilon), dtype=int)
    else:
        values, group = np.unique(epsilon, return_inverse=True)
    if len(values) > TABLE_EPSILONS:
        kappa = np.zeros(len(threshold))
        needed = special.chndtr(threshold, dim, 0.0) > epsilon
        kappa[needed] = special.chndtrinc(threshold[needed], dim, epsilon[needed])
        return kappa.reshape(shape)
    tables = [_kappa_table(dim, float(value)) for value in values]
    needed = _above_central_quantile(threshold, dim, epsilon, tables, group)
    if not needed.any():
        return np.zeros(shape)
    with np.errstate(divide="ignore", invalid="ignore"):  # garbage where not needed
        kappa = _interpolated_kappa(threshold, tables, group)
    far = threshold > _KAPPA_ASYMPTOTIC
    if far.any():
        shifted = np.sqrt(threshold) + special.ndtri(1.0 - epsilon)
        kappa = np.where(far, (shifted - 0.5 * (dim - 1) / shifted) ** 2, kappa)
    return np.where(needed, kappa, 0.0).reshape(shape)


def _ncx2_form(pairs: probability.Pairs, epsilon: np.ndarray) -> tuple:
    threshold = probability.ncx2_threshold(pairs)
    finite = np.isfinite(threshold)  # singular S: the bound is 1, the constraint never holds
    kappa = ncx2_noncentrality(np.where(finite, threshold, 1.0), pairs.dim, epsilon)
    with np.errstate(divide="ignore"):
        inverse_eig = np.where(pairs.eigval > 0, 1.0 / pairs.eigval, 0.0)
    inverse = (pairs.eigvec * inverse_eig[:, None, :]) @ pairs.eigvec.transpose(0, 2, 1)
    return _quadratic_form(inverse, kappa, finite)


def _linear_form(pairs: probability.Pairs, direction: np.ndarray, epsilon: np.ndarray) -> tuple:
    """``a^T d >= r + Phi^-1(1 - eps) sqrt(a^T S a)`` for unit world ``direction``."""
    std = np.sqrt(np.maximum(np.einsum("bi,bij,bj->b", direction, pairs.cov, direction), 0.0))
    offset = pairs.radius + special.ndtri(1.0 - epsilon) * std
    batch, dim = direction.shape
    return np.zeros((batch, dim, dim)), direction, offset


def _halfspace_form(pairs: probability.Pairs, epsilon: np.ndarray) -> tuple:
    return _linear_form(pairs, probability.optimal_halfspace(pairs)[0], epsilon)


def _zhu_form(pairs: probability.Pairs, epsilon: np.ndarray) -> tuple:
    return _linear_form(pairs, pairs.to_world(probability.zhu_direction(pairs)), epsilon)


def _pcc_form(pairs: probability.Pairs, epsilon: np.ndarray) -> tuple:
    ncx2 = probability.evaluate(pairs, "ncx2_bound")
    direction, halfspace = probability.optimal_halfspace(pairs)
    return _select(ncx2 < halfspace, _ncx2_form(pairs, epsilon),
                   _linear_form(pairs, direction, epsilon))


def _thomas_form(pairs: probability.Pairs, epsilon: np.ndarray) -> tuple:
    quantile = special.chdtri(pairs.dim, 1.0 - epsilon)  # F_chi2^-1(eps)
    kappa = pairs.radius**2 - quantile * pairs.eigval[:, 0]
    return _quadratic_form(np.broadcast_to(np.eye(pairs.dim), pairs.cov.shape), kappa)


def _bounding_volume_form(pairs: probability.Pairs, k_sigma: float) -> tuple:
    shape = probability.bounding_ellipsoid_matrix(pairs.cov_robot, pairs.cov_obstacle,
                                                  pairs.radius, k_sigma)
    inverse, singular = probability.ellipsoid_quadratic(shape)
    return _quadratic_form(inverse, np.where(singular, 0.0, 1.0))


def _positive_definite(matrix: np.ndarray) -> bool:
    """Whether every symmetric ``(..., d, d)`` matrix has a floating-point Cholesky (LDL^T)
    factorisation with positive pivots (unrolled for d = 2, 3)."""
    a00, a01, a11 = matrix[..., 0, 0], matrix[..., 0, 1], matrix[..., 1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        l10 = a01 / a00
        p1 = a11 - l10 * a01
        positive = (a00 > 0) & (p1 > 0)
        if matrix.shape[-1] == 3:
            a02, a12, a22 = matrix[..., 0, 2], matrix[..., 1, 2], matrix[..., 2, 2]
            l20 = a02 / a00
            l21 = (a12 - l20 * a01) / p1
            positive &= a22 - l20 * a02 - l21 * l21 * p1 > 0
    return bool(positive.all())


def plainly_valid_covariance(value: Any, dim: int) -> bool:
    """Whether ``value`` is a finite, exactly symmetric float array of ``(dim, dim)`` matrices
    that all have a Cholesky factorisation in floating point: positive semi-definite to
    ``O(eps ||C||)`` (Cholesky is backward stable), far inside
    :func:`~safety_filter.validation.check_covariance`'s tolerance (``1e-9`` of the largest
    entry), which returns such an array unchanged. Singular or zero covariances are not
    plainly valid (the check itself decides them)."""
    if not (isinstance(value, np.ndarray) and value.dtype == float and value.ndim >= 2
            and value.shape[-2:] == (dim, dim) and value.size):
        return False
    return bool(np.isfinite(value).all() and (value == np.swapaxes(value, -1, -2)).all()
                and _positive_definite(value))


def checked_covariance(name: str, value: Any, dim: int) -> np.ndarray:
    """:func:`~safety_filter.validation.check_covariance` with a fast accept: a
    :func:`plainly_valid_covariance` array is returned as it is (what the check would return),
    without the check's eigenvalues. Anything else (singular or zero covariances included)
    goes through the check itself (same errors)."""
    if isinstance(value, np.ndarray) and value.dtype != float:
        value = value.astype(float)
    if plainly_valid_covariance(value, dim):
        return value
    return check_covariance(name, value, dim)


_FORMS = methods.functions(globals(), "constraint_form")


def constraint_coefficients(
    method: str,
    d_ref: Any,
    cov_robot: Any,
    cov_obstacle: Any,
    radius_robot: Any,
    radius_obstacle: Any,
    epsilon: Any,
    *,
    k_sigma: float = 3.0,
) -> ConstraintCoefficients:
    """Coefficients of the smooth chance constraint ``g(d) >= 0`` (see the module docstring).

    Args:
        method: one of :data:`CONSTRAINT_METHODS`.
        d_ref: reference relative mean ``p_robot - p_obstacle`` ``(..., d)`` (metres), e.g.
            from the last loop's plan; sets the half-space direction and ``pcc_bound``'s choice.
        cov_robot, cov_obstacle: position covariances ``(..., d, d)`` (m^2), fixed for the
            solve (``cov_obstacle=None``: deterministic obstacle).
        radius_robot, radius_obstacle: radii ``(...)`` (metres).
        epsilon: maximum allowed overlap probability, in (0, 1), scalar or ``(...)``.
        k_sigma: the enlargement of ``bounding_volume`` (default 3).

    Leading axes broadcast; returns arrays of shape ``batch + (d, d)``, ``batch + (d,)``,
    ``batch``. Raises ``ValueError`` for invalid input.
    """
    check_method(method, CONSTRAINT_METHODS)
    d_ref = check_points("d_ref", d_ref)
    dim = d_ref.shape[-1]
    cov_robot = checked_covariance("cov_robot", cov_robot, dim)
    cov_obstacle = checked_covariance(
        "cov_obstacle", np.zeros((dim, dim)) if cov_obstacle is None else cov_obstacle, dim
    )
    batch, (d_ref, covx, covs, rx, rs, eps) = broadcast_batch(
        flat=True,
        d_ref=(d_ref, 1),
        cov_robot=(cov_robot, 2),
        cov_obstacle=(cov_obstacle, 2),
        radius_robot=(check_radius("radius_robot", radius_robot), 0),
        radius_obstacle=(check_radius("radius_obstacle", radius_obstacle), 0),
        epsilon=(np.asarray(check_epsilon(epsilon)), 0),
    )
    radius = rx + rs
    if radius.shape != (len(d_ref),):
        radius = np.full(len(d_ref), radius)
    form = pair_coefficients(method, d_ref, covx, covs, radius, eps, k_sigma=k_sigma)
    quadratic, linear, offset = (np.ascontiguousarray(a).reshape(batch + a.shape[1:])
                                 for a in form)
    return ConstraintCoefficients(quadratic, linear, offset)


def pair_coefficients(
    method: str,
    d_ref: np.ndarray,
    cov_robot: np.ndarray,
    cov_obstacle: np.ndarray,
    radius: np.ndarray,
    epsilon: np.ndarray,
    *,
    k_sigma: float = 3.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`constraint_coefficients` of a flat batch of already validated pairs, without
    the validation and broadcasting (for a caller that validated its inputs once, as the
    safety filter does): ``d_ref (B, d)``, covariances ``(B, d, d)`` as
    :func:`checked_covariance` returns them, combined radii ``(B,)``, ``epsilon`` a 0-d or
    ``(B,)`` array. Returns ``quadratic (B, d, d), linear (B, d), offset (B,)``."""
    pairs = probability.relative_pairs(d_ref, cov_robot + cov_obstacle, radius, (len(d_ref),),
                                       d_ref, cov_robot, np.zeros_like(d_ref), cov_obstacle)
    if method == "bounding_volume":
        return _bounding_volume_form(pairs, k_sigma)
    return _FORMS[method](pairs, epsilon)


def _as_casadi(value: Any) -> Any:
    """CasADi symbols pass through; numbers become ``casadi.DM`` (``numpy - MX`` would build
    an object array)."""
    if isinstance(value, (casadi.SX, casadi.MX, casadi.DM)):
        return value
    return casadi.DM(np.asarray(value, dtype=float))


def casadi_constraint(d: Any, quadratic: Any, linear: Any, offset: Any) -> Any:
    """CasADi expression of ``g(d) = d^T quadratic d + linear^T d - offset`` for one pair.

    ``d`` is a CasADi ``SX``/``MX`` (or numeric) column of length ``dim``; the coefficients are
    numpy arrays ``(dim, dim)``, ``(dim,)``, scalar, or CasADi expressions of those shapes
    (e.g. MPC parameters). Returns a 1x1 expression of the same kind as ``d``.
    """
    d = _as_casadi(d)
    quadratic, linear, offset = (_as_casadi(v) for v in (quadratic, linear, offset))
    if linear.shape[0] == 1 and linear.shape[1] != 1:
        linear = linear.T
    return casadi.bilin(quadratic, d, d) + casadi.dot(linear, d) - offset
