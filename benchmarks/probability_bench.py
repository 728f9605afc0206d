"""``pcc bench probability``: microseconds per pair of every collision-probability method.

Single call and batched, in 2-D and 3-D, and ``exact`` against ``monte_carlo`` (speed ratio and
error) in the same run.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from agents.run import dumps
from pcc.options import positive, progress

_SAMPLING = ("monte_carlo", "lambert2008")


def register(subparsers: argparse._SubParsersAction,
             bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``probability`` to ``pcc bench``."""
    bench = bench_subparsers.add_parser(
        "probability", help="time every collision-probability method",
        description="Microseconds per pair of every method, single call and batched, in 2-D "
        "and 3-D; exact against monte_carlo (speed ratio and error) in the same run.")
    bench.add_argument("--json", action="store_true", help="print the result as JSON")
    bench.add_argument("--pairs", type=int, default=10_000,
                       help="pairs of the batched calls (default 10000; sampling methods use "
                       "a hundredth)")
    bench.add_argument("--mc-samples", type=int, default=1_000_000,
                       help="samples of monte_carlo (default 1000000)")
    bench.set_defaults(func=_bench)



def _bench_pairs(dim: int, count: int, seed: int) -> tuple:
    """Random anisotropic pairs near the combined radius (the regime an MPC sees)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    rotation = np.linalg.qr(rng.normal(size=(count, dim, dim)))[0]
    eig = 0.2**2 / 10 ** rng.uniform(0, 1, size=(count, dim))
    cov = np.einsum("bij,bj,bkj->bik", rotation, eig, rotation)
    direction = rng.normal(size=(count, dim))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    mean = direction * rng.uniform(0.2, 1.2, size=(count, 1))
    return mean, cov, np.zeros(dim), 0.5 * cov, 0.2, 0.2


# exact against monte_carlo: Table 1 in 2-D; in 3-D an anisotropic robot near an uncertain
# obstacle (true probability 0.438)
_COMPARISON_CASES = {
    2: ([0.38, 0.0], [[0.04, 0.0], [0.0, 0.04]], [0.0, 0.0], [[0.0, 0.0], [0.0, 0.0]], 0.2, 0.2),
    3: ([0.35, 0.1, 0.05], [[0.04, 0.01, 0.0], [0.01, 0.02, 0.0], [0.0, 0.0, 0.01]],
        [0.0, 0.0, 0.0], [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]], 0.2, 0.2),
}


def _first_pair(batch: tuple) -> tuple:
    """The first pair of a :func:`_bench_pairs` batch."""
    mean, cov, mu_obstacle, cov_obstacle, radius_robot, radius_obstacle = batch
    return mean[0], cov[0], mu_obstacle, cov_obstacle[0], radius_robot, radius_obstacle


def _seconds(function: Any, repeats: int) -> float:
    """Median wall time of ``function()`` over ``repeats`` calls (s)."""
    import numpy as np

    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def bench_result(pairs: int = 10_000, mc_samples: int = 1_000_000) -> dict[str, Any]:
    """Result of ``pcc bench probability --json``."""
    import numpy as np

    from safety_filter.probability import METHODS, collision_probability

    rows = []
    jobs = [(dim, method) for dim in (2, 3) for method in METHODS]
    for dim, method in progress(jobs, len(jobs), "bench probability"):
        options = {"n_samples": mc_samples} if method == "monte_carlo" else {}
        count = max(1, pairs // 100) if method in _SAMPLING else pairs
        batch = _bench_pairs(dim, count, seed=dim)
        single = _first_pair(batch)
        single_s = _seconds(lambda s=single, m=method, o=options:
                            collision_probability(*s, method=m, **o),
                            3 if method in _SAMPLING else 50)
        batched_s = _seconds(lambda b=batch, m=method, o=options:
                             collision_probability(*b, method=m, **o), 1 if count > 1000 else 3)
        rows.append({
            "method": method, "dim": dim, "single_us": 1e6 * single_s,
            "batched_us_per_pair": 1e6 * batched_s / count,
            "batched_pairs_per_s": count / batched_s, "batch_pairs": count,
            "n_samples": options.get("n_samples"),
        })
    comparison = []
    for dim, case in _COMPARISON_CASES.items():
        exact_s = _seconds(lambda c=case: collision_probability(*c), 20)
        start = time.perf_counter()
        sampled = collision_probability(*case, method="monte_carlo", n_samples=mc_samples, rng=0)
        mc_s = time.perf_counter() - start
        exact = collision_probability(*case)
        comparison.append({
            "dim": dim, "exact": exact, "monte_carlo": sampled, "n_samples": mc_samples,
            "abs_error": abs(sampled - exact),
            "monte_carlo_stderr": float(np.sqrt(exact * (1 - exact) / mc_samples)),
            "exact_us": 1e6 * exact_s, "monte_carlo_us": 1e6 * mc_s,
            "speed_ratio": mc_s / exact_s,
        })
    return {"methods": rows, "exact_vs_monte_carlo": comparison}


def _format_bench(result: dict[str, Any]) -> str:
    lines = [f"{'method':<16} {'dim':>3} {'single us':>11} {'batched us/pair':>16} "
             f"{'pairs/s':>12} {'batch':>7}"]
    for row in result["methods"]:
        lines.append(f"{row['method']:<16} {row['dim']:>3} {row['single_us']:>11.1f} "
                     f"{row['batched_us_per_pair']:>16.3f} {row['batched_pairs_per_s']:>12.0f} "
                     f"{row['batch_pairs']:>7}")
    for row in result["exact_vs_monte_carlo"]:
        lines.append(
            f"{row['dim']}-D exact {row['exact']:.6f} in {row['exact_us']:.0f} us vs monte_carlo "
            f"({row['n_samples']} samples) {row['monte_carlo']:.6f} in "
            f"{row['monte_carlo_us'] / 1e3:.0f} ms: {row['speed_ratio']:.0f}x slower, error "
            f"{row['abs_error']:.1e} (stderr {row['monte_carlo_stderr']:.1e})")
    return "\n".join(lines)


def _bench(args: argparse.Namespace) -> int:
    result = bench_result(positive("--pairs", args.pairs),
                          positive("--mc-samples", args.mc_samples))
    print(dumps(result, indent=2) if args.json else _format_bench(result))
    return 0
