"""``pcc bench constraints [--json]``: time of ``constraint_coefficients`` per filter step.

Every filter step computes the chance-constraint coefficients of all (planned step, neighbour)
pairs in one call. This benchmark times that call at the batch shapes of the swaps
(``(N, k)`` = ``(10, 3)``, ``(10, 15)`` unicycles in 2-D; ``(20, 5)``, ``(20, 9)`` quadrotors in
3-D) for every method of :data:`safety_filter.constraints.CONSTRAINT_METHODS`, beside the
baseline of checking the same pairs instead, i.e. evaluating the exact collision probability
(``collision_probability(..., method="exact")``) of every pair, in the same process,
interleaved, and reports median and p95 per call and the ratio exact / coefficients.

Inputs (seeded) are filter-like (as recorded from the swaps): a robot covariance per step
shared by the neighbours, rotated covariances with standard deviations 0.05-0.45 m and axis
ratios up to 3, distances 0.5-5 m (log-uniform), radii 0.2 m + 0.1-0.3 m, ``epsilon = 0.1``.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from agents.run import dumps

SHAPES: dict[int, tuple[tuple[int, int], ...]] = {2: ((10, 3), (10, 15)), 3: ((20, 5), (20, 9))}


def register(subparsers: argparse._SubParsersAction,
             bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``constraints`` to ``pcc bench``."""
    bench = bench_subparsers.add_parser(
        "constraints", help="constraint_coefficients per filter step vs the exact probability",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bench.add_argument("--json", action="store_true", help="print the result as JSON")
    bench.add_argument("--repeats", type=int, default=300,
                       help="timed calls per shape, method and implementation (default 300)")
    bench.add_argument("--methods", nargs="+", metavar="METHOD",
                       help="methods to time (default: all constraint methods)")
    bench.set_defaults(func=_run)


def _exact(d_ref: Any, cov_robot: Any, cov_obstacle: Any, radius: float, radii: Any,
           epsilon: float) -> Any:
    """The baseline: the exact collision probability of every pair of the same batch."""
    import numpy as np

    from safety_filter.probability import collision_probability

    zeros = np.zeros_like(d_ref)
    return collision_probability(d_ref, cov_robot, zeros, cov_obstacle, radius, radii)


def bench_result(repeats: int = 300, methods: list[str] | None = None) -> dict[str, Any]:
    """Result of ``pcc bench constraints --json``: one row per (dim, shape, method)."""
    import numpy as np

    from safety_filter.constraints import CONSTRAINT_METHODS, constraint_coefficients
    from safety_filter.testing import filter_like_inputs

    methods = list(methods or CONSTRAINT_METHODS)
    for method in methods:
        if method not in CONSTRAINT_METHODS:
            raise ValueError(f"unknown method {method!r}; valid: {', '.join(CONSTRAINT_METHODS)}")
    rows = []
    for dim, shapes in SHAPES.items():
        for n, k in shapes:
            args = filter_like_inputs(n, k, dim)
            for method in methods:
                constraint_coefficients(method, *args)  # warm-up (tables, caches)
                _exact(*args)
                wall: dict[str, list[float]] = {"coefficients": [], "exact": []}
                for _ in range(repeats):  # interleaved: machine load affects both alike
                    for name in ("coefficients", "exact"):
                        start = time.perf_counter()
                        if name == "exact":
                            _exact(*args)
                        else:
                            constraint_coefficients(method, *args)
                        wall[name].append(1e3 * (time.perf_counter() - start))
                median = {name: float(np.median(t)) for name, t in wall.items()}
                p95 = {name: float(np.percentile(t, 95)) for name, t in wall.items()}
                rows.append({
                    "dim": dim, "horizon": n, "neighbours": k, "pairs": n * k,
                    "method": method, "median_ms": median["coefficients"],
                    "p95_ms": p95["coefficients"], "exact_median_ms": median["exact"],
                    "exact_p95_ms": p95["exact"],
                    "ratio_median": median["exact"] / median["coefficients"],
                })
    return {"repeats": repeats, "rows": rows}


def _format(result: dict[str, Any]) -> str:
    lines = [f"{'dim':>3} {'N x k':>7} {'method':<16} {'median':>7} {'p95':>7} "
             f"{'| exact':>8} {'p95':>7} {'| ratio':>7}"]
    for row in result["rows"]:
        lines.append(
            f"{row['dim']:>3} {row['horizon']:>3} x {row['neighbours']:<2} {row['method']:<16} "
            f"{row['median_ms']:>7.3f} {row['p95_ms']:>7.3f} {row['exact_median_ms']:>8.3f} "
            f"{row['exact_p95_ms']:>7.3f} {row['ratio_median']:>6.1f}x")
    lines.append(f"(ms per call, wall median and p95, {result['repeats']} calls each, "
                 "interleaved; exact = the exact probability of the same pairs; "
                 "ratio = exact / coefficients)")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    if args.repeats < 1:
        raise ValueError(f"--repeats must be a positive integer, got {args.repeats}")
    result = bench_result(args.repeats, args.methods)
    print(dumps(result, indent=2) if args.json else _format(result))
    return 0
