"""``pcc table2``: the paper's Table 2 -- one robot from (0, 0) to (3, 0) past an uncertain
obstacle of radius 0.2 m at (1.5, 0), at measurement noise Sigma, 4 Sigma and 16 Sigma.

Per (method, noise scale), averaged over the runs: ``d`` the least true centre distance between
robot and obstacle (m), ``l`` the robot's path length (m), ``T`` its duration (s), beside the
paper's values (:data:`experiments.paper.TABLE2`; the paper's "our method" is
``thomas2021``). Rows also give ground-truth ``collisions`` and ``collision_rate`` (runs with a
collision / runs) and the largest per-step collision probability under the beliefs
(``step_collision_probability_max``, Monte Carlo; ``certified_...`` over the steps without a
fallback), which a valid method keeps near or below ``epsilon``. The default spec is
:data:`CROSSING`.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from agents.run import RunSpec
from experiments import paper
from experiments.parallel import Executor
from experiments.runner import run_grid
from experiments.swap import SWAP
from experiments.tables import cell, markdown_table, percent, versus

METHODS = ("bounding_volume", "thomas2021", "pcc_bound")
CROSSING = replace(SWAP, scenario="crossing", n_agents=1, keep_right=1.0,
                   route_around_obstacles=False)
"""The default Table 2 spec: the goal-seeking nominal through the filter, aiming 1 m right of
the goal, without a route around the obstacle (the table measures how the filter and the
paper's MPC pass it). The obstacle sits on the straight line; with a smaller offset the
nominal heads into it and the filter stops the robot in front of it, and the paper's
goal-tracking MPC (``--mode mpc-only``, one RTI step per control step) stops there too."""


def run_table2(base: RunSpec, runs: int, seed: int = 0,
               methods: tuple[str, ...] = METHODS,
               noise_scales: tuple[float, ...] = paper.TABLE2_NOISE_SCALES,
               progress: bool = True, executor: Executor | None = None) -> dict[str, Any]:
    """Every (method, noise scale) cell of ``base`` (a ``crossing`` spec; same seeds in every
    cell).

    Returns ``{"spec", "runs", "rows", "ordering"}``: ``rows`` as in the module docstring (each
    with ``paper``: the published ``d, l, T`` or ``None``, and ``runs_lost``: episodes a
    parallel executor lost), ``ordering`` per noise scale whether
    ``pcc_bound``'s ``l`` and ``T`` are below ``bounding_volume``'s (the paper's claim for its
    method), when both were run.
    """
    cells = [{"method": m, "measurement_noise_scale": float(s)}
             for s in noise_scales for m in methods]
    rows = []
    summaries = run_grid(base, cells, runs, seed, progress, executor)
    for changes, s in zip(cells, summaries, strict=True):
        method, scale = changes["method"], changes["measurement_noise_scale"]
        rows.append({
            "method": method,
            "noise_scale": scale,
            "d": s["min_distance_mean"],
            "l": s["path_length_mean"],
            "T": s["duration_mean"],
            "collisions": s["collisions"],
            "collision_rate": s["collision_rate"],
            "success_rate": s["success_rate"],
            "min_separation": s["min_separation"],
            "step_collision_probability_max": s.get("step_collision_probability_max"),
            "certified_step_collision_probability_max":
                s.get("certified_step_collision_probability_max"),
            "mpc_ms_mean": s["mpc_ms_mean"],
            "runs_lost": s["runs_lost"],
            "d_std": float(np.std([r["min_distance"] for r in s["per_run"]])),
            "paper": paper.table2(method, scale),
        })
    return {"spec": base.describe(), "runs": runs, "seed": seed, "rows": rows,
            "ordering": _ordering(rows)}


def _ordering(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    by_cell = {(r["method"], r["noise_scale"]): r for r in rows}
    result = []
    for scale in sorted({r["noise_scale"] for r in rows}):
        ours, volume = by_cell.get(("pcc_bound", scale)), by_cell.get(("bounding_volume", scale))
        if ours and volume:
            result.append({"noise_scale": scale,
                           "l_below_bounding_volume": bool(ours["l"] < volume["l"]),
                           "T_below_bounding_volume": bool(ours["T"] < volume["T"])})
    return result


def table2_table(result: dict[str, Any]) -> str:
    """The rows, ours beside the paper's (``-`` where the paper has no number)."""
    epsilon = result["spec"]["epsilon"]
    rows = []
    for r in result["rows"]:
        published = r["paper"] or {}
        rows.append([
            r["method"],
            f"{r['noise_scale']:g} Sigma",
            versus(cell(r["d"]), cell(published.get("d"))),
            versus(cell(r["l"]), cell(published.get("l"))),
            versus(cell(r["T"]), cell(published.get("T"))),
            f"{r['collisions']} ({percent(r['collision_rate'])})",
            cell(r["step_collision_probability_max"], 3),
            percent(r["success_rate"]),
        ])
    headers = ["method", "noise", "d (m)", "l (m)", "T (s)", "collisions (runs)",
               f"max step P(collision) (eps {epsilon:g})", "success"]
    return markdown_table(headers, rows)


def plot_table2(result: dict[str, Any], path: str | Path) -> Path:
    """``d``, ``l``, ``T`` per noise level: bars per method, the paper's values as markers."""
    rows = result["rows"]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    scales = sorted({r["noise_scale"] for r in rows})
    by_cell = {(r["method"], r["noise_scale"]): r for r in rows}
    figure = Figure(figsize=(12.0, 3.8), layout="constrained")
    axes = figure.subplots(1, 3)
    width = 0.8 / len(methods)
    x = np.arange(len(scales))
    for ax, key, unit in zip(axes, ("d", "l", "T"), ("m", "m", "s"), strict=True):
        for j, method in enumerate(methods):
            offset = x + (j - (len(methods) - 1) / 2) * width
            ours = [by_cell[(method, s)][key] if (method, s) in by_cell else np.nan
                    for s in scales]
            ax.bar(offset, ours, width, color=f"C{j}", label=method)
            published = [(by_cell.get((method, s), {}).get("paper") or {}).get(key, np.nan)
                         for s in scales]
            ax.plot(offset, published, "kx", markersize=8,
                    label="paper" if j == 0 else None)
        ax.set_xticks(x, [f"{s:g} Sigma" for s in scales])
        ax.set_title(f"{key} ({unit})")
    axes[0].legend(fontsize=8)
    figure.suptitle(f"Table 2 crossing, {result['runs']} run(s) per cell (x: paper)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    return path
