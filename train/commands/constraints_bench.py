"""``pcc bench constraints [--json]``: time of ``constraint_coefficients`` per filter step.

Every filter step computes the chance-constraint coefficients of all (planned step, neighbour)
pairs in one call. This benchmark times that call at the batch shapes of the swaps
(``(N, k)`` = ``(10, 3)``, ``(10, 15)`` unicycles in 2-D; ``(20, 5)``, ``(20, 9)`` quadrotors in
3-D) for every method of :data:`safety_filter.constraints.CONSTRAINT_METHODS`, beside
:func:`reference_coefficients` -- the implementation before the closed-form speed-up, kept
here verbatim as the baseline -- in the same process, interleaved, and reports median and
p95 per call and their ratios (and the largest difference between the two results).
``--swap`` adds the whole ``certify_action`` in the swaps of ``pcc bench mpc``, the filter
switching between the two implementations every step (the imports of CasADi and the
environments happen only then).

Inputs (seeded) are filter-like (as recorded from the swaps): a robot covariance per step
shared by the neighbours, rotated covariances with standard deviations 0.05-0.45 m and axis
ratios up to 3, distances 0.5-5 m (log-uniform), radii 0.2 m + 0.1-0.3 m, ``epsilon = 0.1``.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

SHAPES: dict[int, tuple[tuple[int, int], ...]] = {2: ((10, 3), (10, 15)), 3: ((20, 5), (20, 9))}


def register(subparsers: argparse._SubParsersAction,
             bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``constraints`` to ``pcc bench``."""
    bench = bench_subparsers.add_parser(
        "constraints", help="constraint_coefficients per filter step vs the pre-speed-up code",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bench.add_argument("--json", action="store_true", help="print the result as JSON")
    bench.add_argument("--repeats", type=int, default=300,
                       help="timed calls per shape, method and implementation (default 300)")
    bench.add_argument("--methods", nargs="+", metavar="METHOD",
                       help="methods to time (default: all constraint methods)")
    bench.add_argument("--swap", action="store_true",
                       help="also time the whole certify_action in the 4-unicycle and "
                       "6-quadrotor swaps (pcc bench mpc's setting, seed 0), switching the "
                       "filter between the new and the baseline coefficients every step")
    bench.set_defaults(func=_run)


def filter_like_inputs(n: int, k: int, dim: int, seed: int = 0) -> tuple:
    """``constraint_coefficients`` arguments (after ``method``) shaped like a filter step:
    ``N`` planned steps x ``k`` neighbours."""
    import numpy as np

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


def _max_difference(first: Any, second: Any) -> float:
    """Largest ``|a - b| / max(|a|, 1)`` over the three coefficient arrays."""
    import numpy as np

    worst = 0.0
    for name in ("quadratic", "linear", "offset"):
        a, b = getattr(first, name), getattr(second, name)
        worst = max(worst, float((np.abs(a - b) / np.maximum(np.abs(a), 1.0)).max()))
    return worst


def bench_result(repeats: int = 300, methods: list[str] | None = None) -> dict[str, Any]:
    """Result of ``pcc bench constraints --json``: one row per (dim, shape, method)."""
    import numpy as np

    from safety_filter.constraints import CONSTRAINT_METHODS, constraint_coefficients

    methods = list(methods or CONSTRAINT_METHODS)
    for method in methods:
        if method not in CONSTRAINT_METHODS:
            raise SystemExit(f"pcc: unknown method {method!r}; valid: "
                             f"{', '.join(CONSTRAINT_METHODS)}")
    rows = []
    for dim, shapes in SHAPES.items():
        for n, k in shapes:
            args = filter_like_inputs(n, k, dim)
            for method in methods:
                new = constraint_coefficients(method, *args)  # warm-up (tables, caches)
                old = reference_coefficients(method, *args)
                wall: dict[str, list[float]] = {"new": [], "old": []}
                cpu: dict[str, list[float]] = {"new": [], "old": []}
                for _ in range(repeats):  # interleaved: machine load affects both alike
                    for name, function in (("new", constraint_coefficients),
                                           ("old", reference_coefficients)):
                        start, start_cpu = time.perf_counter(), time.process_time()
                        function(method, *args)
                        cpu[name].append(1e3 * (time.process_time() - start_cpu))
                        wall[name].append(1e3 * (time.perf_counter() - start))
                median = {name: float(np.median(t)) for name, t in wall.items()}
                p95 = {name: float(np.percentile(t, 95)) for name, t in wall.items()}
                cpu_median = {name: float(np.median(t)) for name, t in cpu.items()}
                rows.append({
                    "dim": dim, "horizon": n, "neighbours": k, "pairs": n * k,
                    "method": method,
                    "median_ms": median["new"], "p95_ms": p95["new"],
                    "cpu_median_ms": cpu_median["new"],
                    "baseline_median_ms": median["old"], "baseline_p95_ms": p95["old"],
                    "baseline_cpu_median_ms": cpu_median["old"],
                    "speedup_median": median["old"] / median["new"],
                    "speedup_p95": p95["old"] / p95["new"],
                    "speedup_cpu_median": cpu_median["old"] / cpu_median["new"],
                    "max_relative_difference": _max_difference(old, new),
                })
    return {"repeats": repeats, "rows": rows}


def swap_result(seed: int = 0) -> dict[str, Any]:
    """Whole ``certify_action`` per robot per step (ms) in the swaps of ``pcc bench mpc``,
    the filter's coefficient call alternating step by step between the library and
    :func:`reference_coefficients` (the trajectories agree: the numbers do to ~1e-14)."""
    import numpy as np

    import pcc_envs
    import safety_filter.filter as filter_module
    from agents.goal_seeking import GoalSeeking
    from safety_filter.wrappers import SafetyFilterWrapper

    library = filter_module.constraint_coefficients
    result = {}
    try:
        for model, n_agents in (("unicycle", 4), ("quadrotor", 6)):
            env = SafetyFilterWrapper(pcc_envs.parallel_env(model=model, n_agents=n_agents,
                                                            scenario="swap"))
            policy = GoalSeeking(keep_right=0.5)
            observations, _ = env.reset(seed=seed)
            times: dict[str, list[float]] = {"new": [], "baseline": []}
            beyond: dict[str, list[float]] = {"new": [], "baseline": []}
            step = 0
            while env.agents:
                label = "new" if step % 2 else "baseline"
                filter_module.constraint_coefficients = (
                    library if label == "new" else reference_coefficients)
                observations, _, _, _, infos = env.step(policy.act(observations, env))
                for info in infos.values():
                    report = info["filter"]
                    times[label].append(1e3 * report["total_time"])
                    beyond[label].append(1e3 * (report["total_time"] - report["solve_time"]))
                step += 1
            result[model] = {
                f"{label}_{name}": float(np.median(values[label]))
                for label in ("new", "baseline")
                for name, values in (("median_ms", times), ("beyond_solve_median_ms", beyond))
            } | {"solves": sum(len(t) for t in times.values())}
    finally:
        filter_module.constraint_coefficients = library
    return result


def _format(result: dict[str, Any]) -> str:
    lines = [f"{'dim':>3} {'N x k':>7} {'method':<16} {'median':>7} {'p95':>7} {'cpu':>7} "
             f"{'| base':>7} {'p95':>7} {'cpu':>7} {'| ratio':>7} {'p95':>6} {'cpu':>6} "
             f"{'max diff':>9}"]
    for row in result["rows"]:
        lines.append(
            f"{row['dim']:>3} {row['horizon']:>3} x {row['neighbours']:<2} {row['method']:<16} "
            f"{row['median_ms']:>7.3f} {row['p95_ms']:>7.3f} {row['cpu_median_ms']:>7.3f} "
            f"{row['baseline_median_ms']:>7.3f} {row['baseline_p95_ms']:>7.3f} "
            f"{row['baseline_cpu_median_ms']:>7.3f} {row['speedup_median']:>6.2f}x "
            f"{row['speedup_p95']:>5.2f}x {row['speedup_cpu_median']:>5.2f}x "
            f"{row['max_relative_difference']:>9.1e}")
    lines.append(f"(ms per call: wall median, wall p95, CPU median; {result['repeats']} calls "
                 "each, interleaved; base = reference_coefficients, the implementation before "
                 "the speed-up; ratio = base / new)")
    for model, row in result.get("swap", {}).items():
        lines.append(
            f"{model} swap, whole certify_action median: {row['new_median_ms']:.2f} ms "
            f"(baseline {row['baseline_median_ms']:.2f}); beyond the solve "
            f"{row['new_beyond_solve_median_ms']:.2f} ms (baseline "
            f"{row['baseline_beyond_solve_median_ms']:.2f}); {row['solves']} solves")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    if args.repeats < 1:
        raise SystemExit(f"pcc: --repeats must be a positive integer, got {args.repeats}")
    result = bench_result(args.repeats, args.methods)
    if args.swap:
        result["swap"] = swap_result()
    print(json.dumps(result, indent=2) if args.json else _format(result))
    return 0


# --- the baseline: the implementation before the speed-up ------------------------------------
# Kept verbatim (only renamed) from safety_filter.constraints / safety_filter.probability as of
# commit c0cdc7e; the pieces that did not change are imported from the library. Also the
# reference of the equivalence test in tests/test_constraints.py.


def _reference_secular_root(m2: Any, eigval: Any, beta: Any, target: Any, c: Any) -> Any:
    import numpy as np

    beta, inverse_target = beta[:, None], 1.0 / target
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(60):
            inverse = 1.0 / (beta + c[:, None] * eigval)
            x2 = m2 * inverse * inverse
            norm2 = x2.sum(-1)
            inverse_norm = 1.0 / np.sqrt(norm2)
            slope = (x2 * eigval * inverse).sum(-1) * inverse_norm / norm2
            step = (inverse_target - inverse_norm) / slope
            step[~(np.isfinite(step) & (slope > 0))] = 0.0
            c = c + step
            if np.all(np.abs(step) <= 1e-12 * (1.0 + np.abs(c))):
                break
    return c


def _reference_unit(vectors: Any) -> Any:
    import numpy as np

    with np.errstate(divide="ignore", invalid="ignore"):
        return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def _reference_halfspace_candidates(m: Any, eigval: Any, radius: Any) -> Any:
    import numpy as np

    dim = m.shape[-1]
    m2 = m * m
    top = eigval[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        start = np.where(eigval > 0, (np.abs(m) - radius[:, None]) / eigval, -np.inf).max(-1)
        lower = -radius / top
    start = np.where(np.isfinite(start), np.maximum(start, lower), 0.0)
    c = _reference_secular_root(m2, eigval, radius, np.ones_like(radius), start)
    with np.errstate(divide="ignore", invalid="ignore"):
        newton = _reference_unit(m / (radius[:, None] + c[:, None] * eigval))
        perp = m[:, :-1] / (radius[:, None] + lower[:, None] * eigval[:, :-1])
    hard = np.concatenate(
        [perp, np.sqrt(np.maximum(1.0 - (perp**2).sum(-1, keepdims=True), 0.0))], -1
    )
    top_vector = np.broadcast_to(np.eye(dim)[-1], m.shape)
    null = _reference_unit(np.where(eigval > 0, 0.0, m))
    return np.stack([newton, _reference_unit(m), top_vector, _reference_unit(hard), null], 1)


def _reference_optimal_halfspace(pairs: Any) -> tuple[Any, Any]:
    import numpy as np

    from safety_filter.probability import halfspace_probability

    candidates = _reference_halfspace_candidates(pairs.m, pairs.eigval, pairs.radius)
    values = halfspace_probability(candidates, pairs.m, pairs.eigval, pairs.radius)
    values[np.isnan(candidates).any(-1)] = np.inf
    best = values.argmin(-1)
    rows = np.arange(len(best))
    return pairs.to_world(candidates[rows, best]), values[rows, best]


def _reference_always(dim: int, batch: int, sign: float) -> tuple:
    import numpy as np

    return np.zeros((batch, dim, dim)), np.zeros((batch, dim)), np.full(batch, -sign)


def _reference_quadratic_form(matrix: Any, kappa: Any) -> tuple:
    import numpy as np

    from safety_filter.constraints import _select

    batch, dim = matrix.shape[0], matrix.shape[-1]
    positive = kappa > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        scaled = matrix / np.where(positive, kappa, 1.0)[:, None, None]
    form = (scaled, np.zeros((batch, dim)), np.ones(batch))
    return _select(positive, form, _reference_always(dim, batch, 1.0))


def _reference_noncentrality(threshold: Any, dim: int, epsilon: Any) -> Any:
    import numpy as np
    from scipy import special

    from safety_filter.constraints import _KAPPA_ASYMPTOTIC, _kappa_scale, _kappa_table

    threshold, epsilon = np.broadcast_arrays(np.asarray(threshold, float), epsilon)
    kappa = np.zeros(threshold.shape)
    needed = special.chndtr(threshold, dim, 0.0) > epsilon
    if not needed.any():
        return kappa
    if not np.all(epsilon == epsilon.flat[0]):
        kappa[needed] = special.chndtrinc(threshold[needed], dim, epsilon[needed])
        return kappa
    eps = float(epsilon.flat[0])
    far = needed & (threshold > _KAPPA_ASYMPTOTIC)
    shifted = np.sqrt(threshold[far]) + special.ndtri(1.0 - eps)
    kappa[far] = (shifted - 0.5 * (dim - 1) / shifted) ** 2
    near = needed & ~far
    t_nodes, q, dq = _kappa_table(dim, eps)
    step = t_nodes[1] - t_nodes[0]
    t = np.log(threshold[near])
    i = np.clip(((t - t_nodes[0]) / step).astype(int), 0, len(t_nodes) - 2)
    s = (t - t_nodes[i]) / step
    value = ((1 + 2 * s) * (1 - s) ** 2 * q[i] + s * (1 - s) ** 2 * step * dq[i]
             + s * s * (3 - 2 * s) * q[i + 1] + s * s * (s - 1) * step * dq[i + 1])
    kappa[near] = np.maximum(value * _kappa_scale(threshold[near], eps), 0.0)
    return kappa


def _reference_ncx2_form(pairs: Any, epsilon: Any) -> tuple:
    import numpy as np

    from safety_filter import probability
    from safety_filter.constraints import _select

    threshold = probability.ncx2_threshold(pairs)
    finite = np.isfinite(threshold)
    threshold = np.where(finite, threshold, 1.0)
    kappa = _reference_noncentrality(threshold, pairs.dim, epsilon)
    with np.errstate(divide="ignore"):
        inverse_eig = np.where(pairs.eigval > 0, 1.0 / pairs.eigval, 0.0)
    inverse = np.einsum("bij,bj,bkj->bik", pairs.eigvec, inverse_eig, pairs.eigvec)
    form = _reference_quadratic_form(inverse, kappa)
    return _select(finite, form, _reference_always(pairs.dim, len(threshold), -1.0))


def _reference_form(method: str, pairs: Any, epsilon: Any, k_sigma: float) -> tuple:
    import numpy as np
    from scipy import special

    from safety_filter import probability
    from safety_filter.constraints import _linear_form, _select

    if method == "ncx2_bound":
        return _reference_ncx2_form(pairs, epsilon)
    if method == "halfspace_bound":
        return _linear_form(pairs, _reference_optimal_halfspace(pairs)[0], epsilon)
    if method == "zhu2019":
        return _linear_form(pairs, pairs.to_world(probability.zhu_direction(pairs)), epsilon)
    if method == "pcc_bound":
        ncx2 = probability.evaluate(pairs, "ncx2_bound")
        direction, halfspace = _reference_optimal_halfspace(pairs)
        return _select(ncx2 < halfspace, _reference_ncx2_form(pairs, epsilon),
                       _linear_form(pairs, direction, epsilon))
    if method == "thomas2021":
        quantile = special.chdtri(pairs.dim, 1.0 - epsilon)
        kappa = pairs.radius**2 - quantile * pairs.eigval[:, 0]
        return _reference_quadratic_form(np.broadcast_to(np.eye(pairs.dim), pairs.cov.shape),
                                         kappa)
    shape = probability.bounding_ellipsoid_matrix(pairs.cov_robot, pairs.cov_obstacle,
                                                  pairs.radius, k_sigma)
    inverse, singular = probability.ellipsoid_quadratic(shape)
    return _reference_quadratic_form(inverse, np.where(singular, 0.0, 1.0))


def reference_coefficients(method: str, d_ref: Any, cov_robot: Any, cov_obstacle: Any,
                           radius_robot: Any, radius_obstacle: Any, epsilon: Any, *,
                           k_sigma: float = 3.0) -> Any:
    """``constraint_coefficients`` as implemented before the speed-up (LAPACK 3x3
    eigen-decompositions, validation by eigenvalues, batch-last half-space optimiser)."""
    import numpy as np

    from safety_filter import probability
    from safety_filter.constraints import CONSTRAINT_METHODS, ConstraintCoefficients
    from safety_filter.validation import (
        broadcast_batch,
        check_covariance,
        check_epsilon,
        check_method,
        check_points,
        check_radius,
    )

    check_method(method, CONSTRAINT_METHODS)
    d_ref = check_points("d_ref", d_ref)
    dim = d_ref.shape[-1]
    cov_robot = check_covariance("cov_robot", cov_robot, dim)
    cov_obstacle = check_covariance(
        "cov_obstacle", np.zeros((dim, dim)) if cov_obstacle is None else cov_obstacle, dim
    )
    batch, arrays = broadcast_batch(
        d_ref=(d_ref, 1),
        cov_robot=(cov_robot, 2),
        cov_obstacle=(cov_obstacle, 2),
        radius_robot=(check_radius("radius_robot", radius_robot), 0),
        radius_obstacle=(check_radius("radius_obstacle", radius_obstacle), 0),
        epsilon=(np.asarray(check_epsilon(epsilon)), 0),
    )
    d_ref, covx, covs, rx, rs, eps = (a.reshape((-1,) + a.shape[len(batch):]) for a in arrays)
    pairs = probability.relative_pairs(d_ref, covx + covs, rx + rs, batch, d_ref, covx,
                                       np.zeros_like(d_ref), covs)
    form = _reference_form(method, pairs, eps, k_sigma)
    quadratic, linear, offset = (np.ascontiguousarray(a).reshape(batch + a.shape[1:])
                                 for a in form)
    return ConstraintCoefficients(quadratic, linear, offset)
