"""``pcc swap``: robots on a circle swap places (the paper's Fig. 2 and 3), beside its numbers.

Every robot runs the safety filter over a goal-seeking nominal (or, ``mode="mpc-only"``, the
paper's goal-tracking MPC) and treats every other robot as a moving obstacle through the plans
they communicate. Metrics are those of :mod:`experiments.runner`; the summary gains
``paper`` (:data:`experiments.paper.SWAP`, ``None`` beyond the paper's sizes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from agents.run import RunSpec
from experiments import RISK_SAMPLES, paper
from experiments.parallel import Executor
from experiments.runner import ExperimentResult, run
from experiments.tables import cell, markdown_table, percent, versus
from pcc_envs.models import kinematics
from pcc_envs.rendering import draw_episode
from safety_filter.config import FilterConfig

SWAP = RunSpec(scenario="swap", n_agents=4, filter=FilterConfig(), keep_right=0.8,
               risk_samples=RISK_SAMPLES)
"""The default swap: 4 unicycles, the goal-seeking nominal aiming 0.8 m right of its goal
through the safety filter with its default options (``pcc_bound``, an episode budget
eps = 0.05, no margin), so that robots meeting head-on pass on the same side like traffic in a
roundabout (unfiltered, the 0.8 m nominal still collides in most swaps: ``--mode nominal``)."""


def run_swap(spec: RunSpec, runs: int, seed: int = 0, progress: bool = True,
             executor: Executor | None = None) -> ExperimentResult:
    """Run the swap of ``spec`` (its ``scenario`` must be ``"swap"``) and attach the paper's."""
    if spec.scenario != "swap":
        raise ValueError(f"scenario: the swap experiment needs 'swap', got {spec.scenario!r}")
    result = run(spec, runs, seed, progress, executor=executor)
    result.summary["paper"] = paper.swap(spec.model, spec.n_agents)
    return result


def swap_table(summaries: list[dict[str, Any]]) -> str:
    """One row per swap summary: ours beside the paper's (``-`` where it has no number)."""
    rows = []
    for s in summaries:
        spec, published = s["spec"], s.get("paper") or {}
        margin = "filter's" if spec["margin"] is None else f"{spec['margin']:g} m"
        per = {"step": "step", "horizon": "plan", "episode": "episode"}.get(
            spec.get("risk_allocation"), "step")
        what = "no filter" if spec["mode"] == "nominal" else (
            f"{spec['mode']}, {spec['method']}, eps {spec['epsilon']:g} per {per}, "
            f"margin {margin}")
        rows.append([
            f"{spec['model']} x{spec['n_agents']}",
            what,
            str(s["runs"]),
            versus(percent(s["success_rate"]), percent(published.get("success_rate"))),
            versus(str(s["collisions"]), cell(published.get("collisions"))),
            versus(cell(s["min_separation"]), cell(published.get("min_separation"))),
            versus(cell(s["mpc_ms_mean"]), cell(published.get("mpc_ms_mean"))),
            cell(s["mpc_ms_p95"]),
            f"{cell(s['mpc_cpu_ms_mean'])} / {cell(s['mpc_cpu_ms_p95'])}",
            cell(s["path_length_mean"]),
            cell(s["duration_mean"], 1),
            percent(s["fallback_rate"]),
            cell(s.get("step_collision_probability_max"), 3),
        ])
    headers = ["robots", "driver", "runs", "success", "collisions", "min separation (m)",
               "MPC ms mean", "MPC ms p95", "CPU ms mean / p95", "path (m)", "duration (s)",
               "fallback steps", "max step P"]
    return markdown_table(headers, rows)


def robot_table(summary: dict[str, Any]) -> str:
    """Per robot over all runs: goals reached, mean path length and duration, MPC ms."""
    runs = summary["per_run"]
    rows = []
    for i, (mean, p95) in enumerate(
        zip(summary["mpc_ms_per_robot"], summary["mpc_ms_p95_per_robot"], strict=True)
    ):
        rows.append([
            f"robot_{i}",
            f"{sum(r['reached'][i] for r in runs)}/{len(runs)}",
            cell(float(np.mean([r["path_length"][i] for r in runs]))),
            cell(float(np.mean([r["duration"][i] for r in runs])), 1),
            cell(mean),
            cell(p95),
        ])
    return markdown_table(
        ["robot", "reached", "path (m)", "duration (s)", "MPC ms mean", "MPC ms p95"], rows)


def plot_swap(result: ExperimentResult, path: str | Path) -> Path:
    """Trajectories of the first run with belief ellipses (unicycles: x-y; quadrotors: top and
    side views) beside bars of the mean (and p95) MPC time per robot over all runs (no bars
    without a filter)."""
    summary = result.summary
    history = result.episodes[0].history
    panels = kinematics(history.model).view_panels
    solved = summary["mpc_ms_mean"] is not None
    figure = Figure(figsize=(5.0 * panels + 4.0 * solved, 5.4), layout="constrained")
    left, right = figure.subfigures(1, 2, width_ratios=[5.0 * panels, 4.0]) if solved else (
        figure, None)
    spec = summary["spec"]
    run = summary["per_run"][0]
    outcome = "success" if run["success"] else f"{run['collisions']} collision(s)"
    draw_episode(left, history, ellipse_every=10,
                 title=f"{history.model} swap, seed {run['seed']}: {outcome}, "
                 f"min separation {run['min_separation']:.2f} m")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if right is None:
        figure.savefig(path, dpi=110)
        return path
    ax = right.subplots()
    means = np.array([np.nan if m is None else m for m in summary["mpc_ms_per_robot"]])
    p95 = np.array([np.nan if m is None else m for m in summary["mpc_ms_p95_per_robot"]])
    robots = np.arange(len(means))
    ax.bar(robots, means, color=[f"C{i % 10}" for i in robots], label="mean")
    ax.plot(robots, p95, "k_", markersize=14, label="p95")
    published = summary.get("paper") or {}
    if published.get("mpc_ms_mean") is not None:
        ax.axhline(published["mpc_ms_mean"], color="0.3", ls="--",
                   label=f"paper mean {published['mpc_ms_mean']:.2f} ms")
    ax.set_xticks(robots, [str(i) for i in robots])
    ax.set_xlabel("robot")
    ax.set_ylabel("MPC solve time (ms)")
    ax.set_title(f"{summary['runs']} run(s), {spec['method']}")
    ax.legend(fontsize=8)
    figure.savefig(path, dpi=110)
    return path


def plot_scaling(summaries: list[dict[str, Any]], path: str | Path) -> Path:
    """MPC time per solve against the number of neighbours, one colour per model: wall-clock
    mean, and CPU-time mean and p95 (CPU time is insensitive to other jobs on the machine)."""
    figure = Figure(figsize=(6.0, 4.0), layout="constrained")
    ax = figure.subplots()
    for k, model in enumerate(sorted({s["spec"]["model"] for s in summaries})):
        rows = sorted((s for s in summaries if s["spec"]["model"] == model),
                      key=lambda s: s["spec"]["n_agents"])
        neighbours = [s["spec"]["n_agents"] - 1 for s in rows]
        ax.plot(neighbours, [s["mpc_ms_mean"] for s in rows], "o-", color=f"C{k}",
                label=f"{model} wall mean")
        ax.plot(neighbours, [s["mpc_cpu_ms_mean"] for s in rows], "^:", color=f"C{k}",
                label=f"{model} CPU mean")
        ax.plot(neighbours, [s["mpc_cpu_ms_p95"] for s in rows], "s--", color=f"C{k}",
                alpha=0.6, label=f"{model} CPU p95")
    ax.set_xlabel("neighbours per robot")
    ax.set_ylabel("MPC solve time per robot and step (ms)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    return path
