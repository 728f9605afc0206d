"""``pcc table1`` and ``pcc validity``: the collision-probability core against the paper.

``table1`` reproduces Table 1 of Thomas et al. 2021 beside the paper's numbers, ``validity``
sweeps 2-D/3-D cases against ``exact`` (which methods under-estimate the truth, how tight the
valid bounds are); ``pcc bench probability`` is :mod:`benchmarks.probability_bench`. numpy,
scipy and matplotlib are imported inside the command functions.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from agents.run import dumps
from pcc.options import output_file, positive, progress

# Table 1 of the paper: robot (0.38, 0) m, radius 0.2 m, covariance diag(0.04, 0.04) m^2;
# obstacle at the origin, radius 0.2 m, deterministic. Paper values per method (None: no row).
PAPER_TABLE1: dict[str, float | None] = {
    "exact": 0.1728,  # "Numerical integral" -- wrong, the truth is 0.4325
    "monte_carlo": None,
    "lambert2008": 0.4280,
    "bounding_volume": 1.0,
    "park2018": 1.0,
    "zhu2019": 0.5398,
    "hardy2013": 0.1601,
    "thomas2021": 0.1772,  # "Our approach"
    "ncx2_bound": None,
    "halfspace_bound": None,
    "pcc_bound": None,
}
_SAMPLING = ("monte_carlo", "lambert2008")
# a method "under-estimates" when it is below exact by more than this (exact's measured
# quadrature error is <= 4e-9, its guarantee 1e-6)
UNDERESTIMATE_TOLERANCE = 1e-7


def register(subparsers: argparse._SubParsersAction,
             bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``table1`` and ``validity`` to ``pcc``."""
    table = subparsers.add_parser(
        "table1", help="Table 1 of the paper beside the correct values",
        description="Collision probability of the paper's Table 1 case by every method, the "
        "paper's value, whether the method is a valid upper bound and its time per call.")
    table.add_argument("--json", action="store_true", help="print a JSON list of rows")
    table.add_argument("--repeats", type=int, default=20,
                       help="timed evaluations per method (default 20)")
    table.add_argument("--obstacle-cov", type=float, default=0.0, metavar="VAR",
                       help="obstacle covariance VAR * I in m^2 (default 0: the paper's case; "
                       "the paper's values are shown only for 0)")
    table.set_defaults(func=_table1)

    validity = subparsers.add_parser(
        "validity", help="which methods under-estimate the exact probability",
        description="Sweep 2-D and 3-D cases (distance, isotropic and anisotropic covariance "
        "up to ratio 10, random rotations, certain and uncertain obstacle) against 'exact': "
        "per method the fraction of cases where it under-estimates the truth and the median "
        "bound/true ratio where it does not.")
    validity.add_argument("--json", action="store_true", help="print a JSON list of rows")
    validity.add_argument("--plot", type=output_file, metavar="FILE",
                          help="write a PNG of bound/true against distance")
    validity.set_defaults(func=_validity)


# --- table1 -----------------------------------------------------------------------------------


def table1_rows(repeats: int = 20, obstacle_cov: float = 0.0) -> list[dict[str, Any]]:
    """Rows of Table 1 (keys of ``pcc table1 --json``)."""
    import numpy as np

    from safety_filter.probability import METHODS, VALID_UPPER_BOUND, collision_probability

    if obstacle_cov < 0:
        raise ValueError(f"--obstacle-cov must be >= 0, got {obstacle_cov}")
    case = ([0.38, 0.0], np.diag([0.04, 0.04]), [0.0, 0.0], obstacle_cov * np.eye(2), 0.2, 0.2)
    rows = []
    for method in progress(METHODS, len(METHODS), "table1"):
        times, value = [], collision_probability(*case, method=method)  # warm-up
        for _ in range(repeats):
            start = time.perf_counter()
            value = collision_probability(*case, method=method)
            times.append(1e3 * (time.perf_counter() - start))
        rows.append({
            "method": method,
            "probability": value,
            "paper": PAPER_TABLE1[method] if obstacle_cov == 0 else None,
            "valid_upper_bound": VALID_UPPER_BOUND[method],
            "time_ms_mean": float(np.mean(times)),
            "time_ms_std": float(np.std(times)),
        })
    return rows


def _format_table1(rows: list[dict[str, Any]], obstacle_cov: float) -> str:
    by_name = {row["method"]: row for row in rows}
    exact = by_name["exact"]["probability"]
    lines = [
        "Table 1: robot (0.38, 0) m, r = 0.2 m, cov diag(0.04, 0.04) m^2; obstacle (0, 0), "
        f"r = 0.2 m, cov {obstacle_cov:g} I m^2",
        f"{'method':<16} {'ours':>8} {'paper':>8} {'valid bound':>12} {'below truth':>12} "
        f"{'time ms':>18}",
    ]
    for row in rows:
        paper = "-" if row["paper"] is None else f"{row['paper']:.4f}"
        # sampling estimates scatter around the truth; flag only the deterministic methods
        below = row["probability"] < exact - UNDERESTIMATE_TOLERANCE
        under = "yes" if below and row["method"] not in _SAMPLING else ""
        lines.append(
            f"{row['method']:<16} {row['probability']:>8.4f} {paper:>8} "
            f"{'yes' if row['valid_upper_bound'] else 'NO':>12} {under:>12} "
            f"{row['time_ms_mean']:>9.3f} +- {row['time_ms_std']:<6.3f}")
    lines.append("")
    lines.append(f"exact (generalized chi-square CDF, abs error <= 1e-6) = {exact:.4f}; "
                 f"monte_carlo (1e6 samples) = {by_name['monte_carlo']['probability']:.4f}.")
    if obstacle_cov == 0:
        thomas = by_name["thomas2021"]["probability"]
        lines += [
            f"The paper's numerical integral 0.1728 is wrong: the truth is {exact:.4f} "
            "(and its Lambert 2008 row, 0.4280, is close to the truth, not 'much higher').",
            f"thomas2021 (the paper's approach) gives {thomas:.4f} < truth {exact:.4f}: it "
            "under-estimates the collision probability, so it is NOT an upper bound.",
            f"The paper's Hardy 2013 value 0.1601 is below the truth too; the box bound is "
            f"{by_name['hardy2013']['probability']:.4f}. Our valid bound pcc_bound = "
            f"{by_name['pcc_bound']['probability']:.4f}.",
        ]
    return "\n".join(lines)


def _table1(args: argparse.Namespace) -> int:
    rows = table1_rows(positive("--repeats", args.repeats), args.obstacle_cov)
    print(dumps(rows, indent=2) if args.json else _format_table1(rows, args.obstacle_cov))
    return 0


# --- validity ---------------------------------------------------------------------------------


def validity_cases(dim: int, seed: int = 0) -> dict[str, Any]:
    """The sweep of one dimension: combined radius 0.4 m; sigma 0.1, 0.2, 0.3 m; eigenvalue
    ratio 1, 3, 10; obstacle share of the covariance 0 or 0.5; random rotation and mean
    direction; 12 distances from 0 to r + 4 sigma. Returns the arrays and the normalised
    clearance ``(||mu|| - r) / sigma`` of every case."""
    import itertools

    import numpy as np

    rng = np.random.default_rng(seed + dim)
    means, robot, obstacle, clearance = [], [], [], []
    radius = 0.4
    for sigma, ratio, share in itertools.product((0.1, 0.2, 0.3), (1.0, 3.0, 10.0), (0.0, 0.5)):
        for distance in np.linspace(0.0, radius + 4 * sigma, 12):
            rotation = np.linalg.qr(rng.normal(size=(dim, dim)))[0]
            eig = sigma**2 / ratio ** np.linspace(0.0, 1.0, dim)
            cov = rotation @ np.diag(eig) @ rotation.T
            direction = rng.normal(size=dim)
            means.append(distance * direction / np.linalg.norm(direction))
            robot.append((1 - share) * cov)
            obstacle.append(share * cov)
            clearance.append((distance - radius) / sigma)
    return {"mu": np.array(means), "cov_robot": np.array(robot),
            "cov_obstacle": np.array(obstacle), "radius": radius,
            "clearance": np.array(clearance)}


def validity_rows(seed: int = 0) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Rows of ``pcc validity --json`` and the per-case ratios for the plot."""
    import numpy as np

    from safety_filter.probability import METHODS, VALID_UPPER_BOUND, collision_probability

    methods = [method for method in METHODS if method != "exact"]
    results: dict[int, dict[str, Any]] = {}
    for dim in progress((2, 3), 2, "validity"):
        case = validity_cases(dim, seed)
        args = (case["mu"], case["cov_robot"], np.zeros(dim), case["cov_obstacle"],
                0.5 * case["radius"], 0.5 * case["radius"])
        exact = collision_probability(*args)
        values = {}
        for method in methods:
            options = {"n_samples": 100_000} if method == "monte_carlo" else {}
            values[method] = collision_probability(*args, method=method, **options)
        results[dim] = {"exact": exact, "values": values, "clearance": case["clearance"]}
    rows = []
    for method in methods:
        row: dict[str, Any] = {"method": method, "valid_upper_bound": VALID_UPPER_BOUND[method]}
        under_all = []
        for dim, result in results.items():
            value, exact = result["values"][method], result["exact"]
            under = value < exact - UNDERESTIMATE_TOLERANCE
            usable = ~under & (exact > 1e-12)
            row[f"underestimate_fraction_{dim}d"] = float(under.mean())
            row[f"median_ratio_{dim}d"] = (float(np.median(value[usable] / exact[usable]))
                                           if usable.any() else None)
            under_all.append(under)
        row["underestimate_fraction"] = float(np.concatenate(under_all).mean())
        row["cases"] = int(sum(len(u) for u in under_all))
        rows.append(row)
    return rows, results


def _format_validity(rows: list[dict[str, Any]]) -> str:
    lines = [
        f"{rows[0]['cases']} cases (2-D and 3-D, distance 0 to r + 4 sigma, covariance ratio "
        "1-10, random rotations, certain/uncertain obstacle) against exact",
        f"{'method':<16} {'valid bound':>11} {'under truth 2D':>14} {'3D':>6} {'all':>6} "
        f"{'median bound/true 2D':>21} {'3D':>6}",
    ]
    for row in rows:
        medians = ["-" if row[f"median_ratio_{d}d"] is None else f"{row[f'median_ratio_{d}d']:.2f}"
                   for d in (2, 3)]
        lines.append(
            f"{row['method']:<16} {'yes' if row['valid_upper_bound'] else 'NO':>11} "
            f"{row['underestimate_fraction_2d']:>14.1%} {row['underestimate_fraction_3d']:>6.1%} "
            f"{row['underestimate_fraction']:>6.1%} {medians[0]:>21} {medians[1]:>6}")
    return "\n".join(lines)


def _plot_validity(results: dict[int, dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    figure, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for axis, (dim, result) in zip(axes, results.items(), strict=True):
        exact, clearance = result["exact"], result["clearance"]
        levels = np.unique(np.round(clearance, 6))
        for method, value in result["values"].items():
            if method == "monte_carlo":
                continue
            ratio = np.where(exact > 1e-12, value / np.maximum(exact, 1e-300), np.nan)
            median = [np.nanmedian(ratio[np.isclose(clearance, level)]) for level in levels]
            axis.plot(levels, np.clip(median, 1e-3, 1e3), marker=".", label=method)
        axis.axhline(1.0, color="k", lw=0.8)
        axis.set_yscale("log")
        axis.set_title(f"{dim}-D: median bound / exact (below 1 = under-estimates)")
        axis.set_xlabel("clearance (||mu|| - r) / sigma")
    axes[0].set_ylabel("bound / exact (clipped to [1e-3, 1e3])")
    axes[1].legend(fontsize=7, ncol=2)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)


def _validity(args: argparse.Namespace) -> int:
    rows, results = validity_rows()
    if args.plot is not None:
        _plot_validity(results, args.plot)
    print(dumps(rows, indent=2) if args.json else _format_validity(rows))
    if args.plot is not None and not args.json:
        print(f"wrote {args.plot}")
    return 0
