"""``pcc epsilon-sweep``: success and the *empirical* per-step collision probability against eps.

The paper reports success below 100% above eps = 0.2 (mobile robots) and blames eps. The sweep
runs the same seeded swaps for ``thomas2021`` and ``pcc_bound`` at every eps and measures, per
run, each pair's peak over time of the collision probability under the robots' beliefs (Monte
Carlo, :func:`agents.episode.belief_collision_probability`). A constraint that does
what it says keeps that peak at or below eps; ``thomas2021``'s exceeds it by a factor, at every
eps, so failures come from its constraint, not from eps.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from agents.run import RunSpec
from experiments import paper
from experiments.parallel import Executor
from experiments.runner import run_grid
from experiments.swap import SWAP
from experiments.tables import cell, markdown_table, percent

EPSILONS = (0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3)
METHODS = ("thomas2021", "pcc_bound")
PAPER_READING = {"risk_allocation": "step", "margin": 0.0}
"""The filter options of the paper's reading: eps bounds one neighbour at one planned step, and
no margin, so that the chance constraint alone sets how close robots come."""
SWEEP = SWAP.replace(**PAPER_READING)
"""The default sweep spec: 4-unicycle swaps under the paper's reading (:data:`PAPER_READING`),
which is what its per-step measure (peak per-step collision probability against eps) tests."""


def run_epsilon_sweep(base: RunSpec, runs: int, seed: int = 0,
                      epsilons: tuple[float, ...] = EPSILONS,
                      methods: tuple[str, ...] = METHODS,
                      progress: bool = True, executor: Executor | None = None) -> dict[str, Any]:
    """Every (method, eps) of ``base`` with the same seeds; ``base.risk_samples`` must be > 0.

    Returns ``{"spec", "runs", "seed", "rows", "paper"}``; each row has ``method``, ``epsilon``,
    ``success_rate``, ``collisions``, ``collision_rate``, ``step_collision_probability_max``
    (largest over runs, pairs and steps), ``peak_collision_probability_mean`` (mean over runs
    and pairs of each pair's peak), ``pairs_above_epsilon_fraction``, ``peak_over_epsilon``
    (the mean peak divided by eps), the same peaks over *certified* steps only
    (``certified_peak_collision_probability_mean``, ``certified_step_collision_probability_max``:
    steps where neither robot of the pair had fallen back, so the constraint was in force;
    :meth:`agents.episode.EpisodeRecord.certified`), ``mpc_ms_mean`` and ``runs_lost``
    (episodes a parallel executor lost).
    """
    if not base.risk_samples:
        raise ValueError("risk_samples: the epsilon sweep needs Monte Carlo samples (> 0)")
    cells = [{"method": m, "epsilon": float(e)} for m in methods for e in epsilons]
    rows = []
    summaries = run_grid(base, cells, runs, seed, progress, executor)
    for changes, s in zip(cells, summaries, strict=True):
        method, epsilon = changes["method"], changes["epsilon"]
        rows.append({
            "method": method,
            "epsilon": epsilon,
            "success_rate": s["success_rate"],
            "collisions": s["collisions"],
            "collision_rate": s["collision_rate"],
            "step_collision_probability_max": s["step_collision_probability_max"],
            "peak_collision_probability_mean": s["peak_collision_probability_mean"],
            "pairs_above_epsilon_fraction": s["pairs_above_epsilon_fraction"],
            "peak_over_epsilon": s["peak_collision_probability_mean"] / epsilon,
            "certified_peak_collision_probability_mean":
                s["certified_peak_collision_probability_mean"],
            "certified_step_collision_probability_max":
                s["certified_step_collision_probability_max"],
            "min_separation": s["min_separation"],
            "mpc_ms_mean": s["mpc_ms_mean"],
            "runs_lost": s["runs_lost"],
        })
    return {"spec": base.describe(), "runs": runs, "seed": seed, "rows": rows,
            "paper": paper.EPSILON_SWEEP.get(base.model)}


def sweep_table(result: dict[str, Any]) -> str:
    """One row per (method, eps)."""
    rows = [[
        r["method"],
        f"{r['epsilon']:g}",
        percent(r["success_rate"]),
        str(r["collisions"]),
        cell(r["peak_collision_probability_mean"], 3),
        cell(r["peak_over_epsilon"], 2),
        cell(r["step_collision_probability_max"], 3),
        percent(r["pairs_above_epsilon_fraction"]),
        cell(r["certified_peak_collision_probability_mean"], 3),
        cell(r["certified_step_collision_probability_max"], 3),
        cell(r["min_separation"]),
    ] for r in result["rows"]]
    headers = ["method", "eps", "success", "collisions", "mean peak P", "mean peak P / eps",
               "max step P", "pairs with peak > eps", "certified: mean peak P",
               "certified: max step P", "min separation (m)"]
    return markdown_table(headers, rows)


def plot_sweep(result: dict[str, Any], path: str | Path) -> Path:
    """Left: success rate against eps. Right: mean peak per-step collision probability under
    the beliefs against eps, over all steps and over certified steps, with the line
    ``P = eps`` a valid method stays under while certified."""
    figure = Figure(figsize=(11.0, 4.2), layout="constrained")
    success_ax, risk_ax = figure.subplots(1, 2)
    methods = list(dict.fromkeys(r["method"] for r in result["rows"]))
    for k, method in enumerate(methods):
        rows = [r for r in result["rows"] if r["method"] == method]
        eps = np.array([r["epsilon"] for r in rows])
        success_ax.plot(eps, [r["success_rate"] for r in rows], "o-", color=f"C{k}",
                        label=method)
        risk_ax.plot(eps, [r["peak_collision_probability_mean"] for r in rows], "o-",
                     color=f"C{k}", label=f"{method} mean peak")
        risk_ax.plot(eps, [r["certified_peak_collision_probability_mean"] for r in rows], "s--",
                     color=f"C{k}", alpha=0.7, label=f"{method} mean peak, certified steps")
    grid = np.array([0.0, max(r["epsilon"] for r in result["rows"])])
    risk_ax.plot(grid, grid, "k--", lw=1, label="P = eps")
    success_ax.set_ylim(-0.05, 1.05)
    success_ax.set_xlabel("eps")
    success_ax.set_ylabel("success rate")
    risk_ax.set_xlabel("eps")
    risk_ax.set_ylabel("per-step collision probability (beliefs, MC)")
    for ax in (success_ax, risk_ax):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    spec = result["spec"]
    figure.suptitle(f"{spec['model']} swap x{spec['n_agents']}, {spec['mode']}, "
                    f"{result['runs']} run(s) per point")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    return path
