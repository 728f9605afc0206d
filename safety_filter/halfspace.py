"""The candidate directions of the optimal half-space bound, as one CasADi function per batch.

For a pair in the eigenbasis of ``S`` (mean ``m``, eigenvalues ``l`` ascending, combined radius
``r``), the direction ``a`` that minimises ``Phi((r - a^T m) / sqrt(a^T L a))`` solves
``m = (r I + c L) a``: ``a_i = m_i / (r + c l_i)`` with ``||a|| = 1``, a secular equation in
``c``. :func:`candidates` returns its root's direction and four candidates for its degenerate
cases, with the numerator and denominator of each one's bound, for
:func:`safety_filter.probability.optimal_halfspace` to evaluate and choose from:

0. the root: monotone Newton steps on ``1/||x(c)|| - 1`` from a start left of the root (the
   larger of ``max_i (|m_i| - r) / l_i`` and the Jensen start ``(|m| - r) |m|^2 / m^T L m``,
   at least ``-r / l_max``), as :func:`safety_filter.probability._secular_root`;
1. the Zhu direction ``m / |m|``;
2. the top eigenvector (coincident means);
3. the "hard case" ``c = -r / l_max`` (``m`` without a component along the top eigenvector);
4. the null-space direction of a singular ``S``.

Candidates are NaN where undefined (IEEE arithmetic, NaN and infinity included, as in numpy).
Every pair takes :data:`NEWTON_STEPS` steps per call, and the pairs not converged then
(``|step| > 1e-12 (1 + |c|)``) take further calls, up to
:data:`safety_filter.probability._NEWTON_MAX_STEPS` steps in all; a converged pair's extra
steps change ``c`` by rounding. So a pair's numbers do not depend on the batch it is in
(tested), and a numpy loop that stepped the whole batch until every pair had converged,
which this replaced, agrees with it to rounding.

Why CasADi: the filter calls this on 10-200 pairs per step, where numpy's cost is its
per-operation overhead (some fifty small-array operations); CasADi runs the arithmetic
through its zero-copy buffers (:class:`pcc_envs.models.BufferedFunction`)
in one call. Batches are evaluated in blocks of at most :data:`BLOCK` pairs; a batch's last
block is padded to a multiple of 16 pairs, so each dimension needs at most 16 mapped functions,
built on first use and cached per thread (a buffer serves one call at a time). The pair
function is compiled to C in the background and cached on disk (:mod:`pcc_envs.codegen`,
which checks that the compiled function returns the interpreted one's numbers); until the
library is ready, CasADi interprets it.
"""

from __future__ import annotations

import functools
import threading

import casadi as ca
import numpy as np

from pcc_envs import codegen
from pcc_envs.models import BufferedFunction

NEWTON_STEPS = 4
"""Newton steps per call of the CasADi function (pairs that have not converged then take
further calls)."""

BLOCK = 256
"""Largest number of pairs per CasADi call."""

_CANDIDATES = 5
_GRANULE = 16  # a batch's last block is padded to a multiple of this
_TOLERANCE = 1e-12  # relative step at which a pair has converged


def _finite(x: ca.SX) -> ca.SX:
    """``isfinite(x)`` (false for NaN and +-inf)."""
    return ca.fabs(x) < ca.inf


def _maximum(a: ca.SX, b: ca.SX) -> ca.SX:
    """``np.maximum(a, b)`` for an ``a`` that is never NaN (``b`` if ``b`` is NaN)."""
    return ca.if_else(a >= b, a, b)


def _non_negative(x: ca.SX) -> ca.SX:
    """``np.maximum(x, 0)`` (NaN stays NaN)."""
    return ca.if_else(x < 0, 0.0, x)


def _newton(m2: ca.SX, l: ca.SX, r: ca.SX, c: ca.SX) -> tuple[ca.SX, ca.SX]:
    """:data:`NEWTON_STEPS` steps from ``c``; returns the new ``c`` and the last step."""
    step = ca.SX(0)
    for _ in range(NEWTON_STEPS):
        inverse = 1.0 / (r + c * l)
        x2 = m2 * inverse * inverse
        norm2 = ca.sum1(x2)
        inverse_norm = 1.0 / ca.sqrt(norm2)
        slope = ca.sum1(x2 * l * inverse) * inverse_norm / norm2
        step = (1.0 - inverse_norm) / slope
        step = ca.if_else(ca.logic_and(_finite(step), slope > 0), step, 0.0)
        c = c + step
    return c, step


def _start(m: ca.SX, m2: ca.SX, l: ca.SX, r: ca.SX) -> ca.SX:
    """The Newton start, left of the root: ``max_i (|m_i| - r) / l_i`` (over ``l_i > 0``),
    and Jensen's (``1 / (r + c l)^2`` is convex in ``l``, so with the Rayleigh quotient
    ``l_bar = m^T L m / |m|^2``, ``||x((|m| - r) / l_bar)|| >= 1`` too: a start closer to the
    root, exact for isotropic ``S``; not used where ``l_bar = 0`` or ``m = 0``), at least
    ``-r / l_max``; 0 where neither is defined."""
    dim = m.numel()
    start = ca.SX(-ca.inf)
    for i in range(dim):
        start = _maximum(start, ca.if_else(l[i] > 0, (ca.fabs(m[i]) - r) / l[i], -ca.inf))
    norm2 = ca.sum1(m2)
    jensen = (ca.sqrt(norm2) - r) * norm2 / ca.sum1(m2 * l)
    start = _maximum(start, ca.if_else(_finite(jensen), jensen, -ca.inf))
    return ca.if_else(_finite(start), _maximum(start, -r / l[dim - 1]), 0.0)


@functools.cache
def _pair_function(dim: int, fresh: bool) -> ca.Function:
    """``(m, l, r[, c]) -> (c, converged, candidates (d x 5), numerators (5), denominators
    (5))`` of one pair, from the start (``fresh``) or from a given ``c``."""
    m, l, r = ca.SX.sym("m", dim), ca.SX.sym("l", dim), ca.SX.sym("r")
    m2 = m * m
    c0 = _start(m, m2, l, r) if fresh else ca.SX.sym("c")
    c, step = _newton(m2, l, r, c0)
    converged = ca.fabs(step) <= _TOLERANCE * (1.0 + ca.fabs(c))
    lower = -r / l[dim - 1]
    perp = m[: dim - 1] / (r + lower * l[: dim - 1])
    top = ca.SX.zeros(dim)
    top[dim - 1] = 1.0
    raw = [m / (r + c * l), m, top,
           ca.vertcat(perp, ca.sqrt(_non_negative(1.0 - ca.sum1(perp * perp)))),
           ca.vertcat(*[ca.if_else(l[i] > 0, 0.0, m[i]) for i in range(dim)])]
    units = [v / ca.sqrt(ca.sum1(v * v)) for v in raw]
    std = [ca.sqrt(ca.sum1(a * a * l)) for a in units]
    centre = [ca.sum1(a * m) for a in units]
    inputs = [m, l, r] + ([] if fresh else [c0])
    return ca.Function(f"pcc_halfspace_{dim}d", inputs,
                       [c, converged, ca.vertcat(*units), r - ca.vertcat(*centre),
                        ca.vertcat(*std)])


@functools.cache
def _build(dim: int, fresh: bool) -> codegen.Build:
    """The C build of :func:`_pair_function` (started on first use, cached on disk)."""
    return codegen.build(_pair_function(dim, fresh))


_LOCAL = threading.local()


def _evaluator(dim: int, fresh: bool, size: int) -> BufferedFunction:
    """The buffered function of ``size`` pairs (cached per thread): the compiled pair function
    mapped once its library is ready, the interpreted one until then (the same numbers)."""
    cache = getattr(_LOCAL, "cache", None)
    if cache is None:
        cache = _LOCAL.cache = {}
    compiled = _build(dim, fresh).poll()
    key = (dim, fresh, size, compiled is not None)
    if key not in cache:
        function = _pair_function(dim, fresh) if compiled is None else compiled
        shapes = [(size, dim), (size, dim), (size,)] + ([] if fresh else [(size,)])
        cache[key] = BufferedFunction(
            function.map(size), shapes,
            [(size,), (size,), (size, _CANDIDATES, dim), (size, _CANDIDATES),
             (size, _CANDIDATES)])
    return cache[key]


def _padded(size: int) -> int:
    return -(-size // _GRANULE) * _GRANULE


def _evaluate(m: np.ndarray, eigval: np.ndarray, radius: np.ndarray,
              c: np.ndarray | None) -> list[np.ndarray]:
    """The pair function on a batch, block by block (``c=None``: from the start)."""
    batch, dim = m.shape
    outputs = [np.empty(batch), np.empty(batch), np.empty((batch, _CANDIDATES, dim)),
               np.empty((batch, _CANDIDATES)), np.empty((batch, _CANDIDATES))]
    for first in range(0, batch, BLOCK):
        part = slice(first, min(first + BLOCK, batch))
        count = part.stop - part.start
        size = BLOCK if count == BLOCK else _padded(count)
        arguments = [m[part], eigval[part], radius[part]] + ([] if c is None else [c[part]])
        if size != count:  # the padding pairs are never read
            arguments = [np.concatenate([a, np.ones((size - count,) + a.shape[1:])])
                         for a in arguments]
        results = _evaluator(dim, c is None, size).evaluate(*arguments)
        for output, result in zip(outputs, results, strict=True):
            output[part] = result[:count]
    return outputs


def candidates(m: np.ndarray, eigval: np.ndarray, radius: np.ndarray, max_steps: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit candidate directions ``(B, 5, d)`` (eigenbasis; module docstring) and, per
    candidate ``a``, ``r - a^T m`` and ``sqrt(a^T L a)`` ``(B, 5)``.

    ``m``, ``eigval`` ``(B, d)``, ``radius`` ``(B,)``; at most ``max_steps`` Newton steps.
    """
    c, converged, directions, numerator, std = _evaluate(m, eigval, radius, None)
    steps = NEWTON_STEPS
    while steps < max_steps and not converged.all():
        rest = np.flatnonzero(~converged.astype(bool))
        c_rest, converged_rest, *results = _evaluate(m[rest], eigval[rest], radius[rest],
                                                     c[rest])
        c[rest], converged[rest] = c_rest, converged_rest
        for output, result in zip((directions, numerator, std), results, strict=True):
            output[rest] = result
        steps += NEWTON_STEPS
    return directions, numerator, std
