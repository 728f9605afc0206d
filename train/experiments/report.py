"""``pcc report``: rerun every experiment with fixed seeds and write ``results.md``.

:func:`build_report` runs the swaps the paper shows (unicycles 2 and 4, quadrotors 4 and 6, with
``pcc_bound`` at eps = 0.1) plus an unfiltered baseline, the swaps beyond the paper (unicycles 8
and 16, quadrotors 10), Table 2 and the epsilon sweep, and writes ``OUT/results.json`` (every
number), ``OUT/figures/*.png`` and ``OUT/results.md``. :func:`render_report` rewrites the
markdown and the JSON-derived figures from ``results.json`` alone, so every number in the
markdown comes from the run that wrote the JSON; nothing is typed by hand.

The JSON records the command's plan, the git commit and the machine (CPU model and count,
Python, CasADi and numpy versions) -- nothing else about the environment.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from train.experiments import RISK_SAMPLES, paper
from train.experiments.epsilon_sweep import EPSILONS, plot_sweep, run_epsilon_sweep, sweep_table
from train.experiments.runner import ExperimentSpec
from train.experiments.swap import plot_scaling, plot_swap, robot_table, run_swap, swap_table
from train.experiments.table2 import plot_table2, run_table2, table2_table
from train.experiments.tables import cell, markdown_table, percent

SWAPS = (("unicycle", 2), ("unicycle", 4), ("quadrotor", 4), ("quadrotor", 6))
SCALE = (("unicycle", 8), ("unicycle", 16), ("quadrotor", 10))
BASELINE = ("unicycle", 4)
"""The unfiltered goal-seeking swap shown beside the filtered ones."""


@dataclass(frozen=True)
class ReportPlan:
    """How much :func:`build_report` runs (the defaults are the committed report's).

    Attributes:
        runs: seeded runs per swap of :data:`SWAPS` (and the baseline).
        scale_runs: runs per swap of :data:`SCALE`.
        table2_runs: runs per Table 2 cell.
        sweep_runs: runs per epsilon-sweep point.
        horizon: MPC steps (``None``: the filter's defaults).
        max_steps: episode step limit.
        seed: run ``i`` of every experiment uses ``seed + i``.
        epsilon: threshold of the swaps and Table 2.
        sweep_model, sweep_agents: the swap the epsilon sweep runs.
        swaps, scale: ``(model, robots)`` of the paper's swaps and of the larger ones.
        epsilons: the sweep's thresholds.
    """

    runs: int = 20
    scale_runs: int = 5
    table2_runs: int = 20
    sweep_runs: int = 10
    horizon: int | None = None
    max_steps: int = 400
    seed: int = 0
    epsilon: float = 0.1
    sweep_model: str = "unicycle"
    sweep_agents: int = 4
    swaps: tuple[tuple[str, int], ...] = SWAPS
    scale: tuple[tuple[str, int], ...] = SCALE
    epsilons: tuple[float, ...] = EPSILONS


def build_report(out: str | Path, plan: ReportPlan = ReportPlan(),
                 progress: bool = True) -> Path:
    """Run everything of ``plan``; write ``results.json``, the figures and ``results.md``."""
    out = Path(out)
    figures = out / "figures"
    common = {"epsilon": plan.epsilon, "horizon": plan.horizon, "max_steps": plan.max_steps}
    swaps = [("paper", m, n, plan.runs, "filter") for m, n in plan.swaps]
    swaps += [("baseline", *BASELINE, plan.runs, "nominal")]
    swaps += [("scale", m, n, plan.scale_runs, "filter") for m, n in plan.scale]
    bar = tqdm(total=len(swaps) + 2, desc="report", unit="experiment", disable=not progress,
               dynamic_ncols=True)
    results: dict[str, Any] = {"plan": asdict(plan), "machine": machine(), "swaps": []}
    for group, model, n, runs, mode in swaps:
        spec = ExperimentSpec(model=model, n_agents=n, mode=mode, risk_samples=RISK_SAMPLES,
                              **common)
        result = run_swap(spec, runs, plan.seed, progress)
        result.summary["group"] = group
        result.summary["figure"] = f"figures/swap_{model}_{n}_{mode}.png"
        plot_swap(result, out / result.summary["figure"])
        results["swaps"].append(result.summary)
        bar.update()
    crossing = ExperimentSpec(scenario="crossing", n_agents=1, mode="mpc-only",
                              risk_samples=RISK_SAMPLES, **common)
    results["table2"] = run_table2(crossing, plan.table2_runs, plan.seed, progress=progress)
    bar.update()
    sweep = ExperimentSpec(model=plan.sweep_model, n_agents=plan.sweep_agents,
                           risk_samples=RISK_SAMPLES, horizon=plan.horizon,
                           max_steps=plan.max_steps)
    results["epsilon_sweep"] = run_epsilon_sweep(sweep, plan.sweep_runs, plan.seed,
                                                 epsilons=plan.epsilons, progress=progress)
    bar.update()
    bar.close()
    figures.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    return render_report(out)


def render_report(out: str | Path) -> Path:
    """Draw the JSON-derived figures and write ``results.md`` from ``out/results.json``."""
    out = Path(out)
    results = json.loads((out / "results.json").read_text())
    figures = out / "figures"
    plot_scaling([s for s in results["swaps"] if s["group"] != "baseline"],
                 figures / "scaling.png")
    plot_table2(results["table2"], figures / "table2.png")
    plot_sweep(results["epsilon_sweep"], figures / "epsilon_sweep.png")
    path = out / "results.md"
    path.write_text(markdown(results))
    return path


def markdown(results: dict[str, Any]) -> str:
    """The report text; every number is read from ``results``."""
    plan, m = results["plan"], results["machine"]
    swaps = [s for s in results["swaps"] if s["group"] in ("paper", "baseline")]
    scale = [s for s in results["swaps"] if s["group"] == "scale"]
    table2, sweep = results["table2"], results["epsilon_sweep"]
    options = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in plan.items()
                       if k in ("runs", "scale_runs", "table2_runs", "sweep_runs", "max_steps",
                                "seed") and v is not None)
    lines = [
        "# Results: the paper's experiments, rerun",
        "",
        f"Generated by `pcc report {options}` at commit `{m['commit']}` on {m['cpu']} "
        f"({m['cpus']} CPUs; Python {m['python']}, CasADi {m['casadi']}). Every number comes "
        "from `results.json`, written by the same run; rerun the command to regenerate this "
        "page (`pcc report --render-only` rewrites it from the JSON). The paper's numbers "
        f"come from its text (MPC times: {paper.HARDWARE}).",
        "",
        "Conventions: *success* = every robot reached its goal and no two true spheres (robots "
        "of radius 0.2 m, obstacles) ever overlapped; *collisions* = robots that collided, "
        "summed over runs; *min separation* = least true surface gap (m) over all runs; "
        "*MPC ms* = wall time of one MPC solve (QP data and QP) per robot and step; *step "
        "P(collision)* = collision probability of a pair under the robots' EKF beliefs at one "
        f"step (Monte Carlo, {RISK_SAMPLES} draws), whose peak over an encounter the chance "
        "constraint promises to keep below eps. Run *i* uses seed *i* in every experiment.",
        "",
        "## Where we beat the paper",
        "",
        *_findings(results),
        "",
        "## Swaps (the paper's Fig. 2 and 3)",
        "",
        "Robots evenly spaced on a circle drive to the antipodal points; each runs the safety "
        "filter (`pcc_bound`, eps = "
        f"{plan['epsilon']:g}) over a goal-seeking nominal and treats the others as moving "
        "obstacles through their communicated plans. `no filter` is the same nominal "
        "unfiltered.",
        "",
        swap_table(swaps),
        "",
    ]
    for s in swaps:
        lines += [f"![{_name(s)}]({s['figure']})", ""]
    lines += [
        "## Beyond the paper: more robots",
        "",
        "Solve time per robot and step against the number of neighbours (every robot "
        "constrains itself against every other robot at every planned step).",
        "",
        swap_table(scale),
        "",
        "![scaling](figures/scaling.png)",
        "",
    ]
    for s in scale:
        lines += [f"Per robot, {s['spec']['model']} x{s['spec']['n_agents']}:", "",
                  robot_table(s), "", f"![{_name(s)}]({s['figure']})", ""]
    lines += [
        "## Table 2: crossing an uncertain obstacle",
        "",
        "One robot from (0, 0) to (3, 0) past an obstacle of radius 0.2 m at (1.5, 0) with "
        "measurement noise Sigma, 4 Sigma and 16 Sigma, running the paper's goal-tracking MPC. "
        "d = least true centre distance robot-obstacle (m), l = path length (m), T = duration "
        f"(s), means over {table2['runs']} runs; the paper's values in brackets (its \"our "
        "method\" is `thomas2021`). The robot is faster than the paper's (0.5 m/s top speed), "
        "so compare orderings, not absolute l and T.",
        "",
        table2_table(table2),
        "",
        *_ordering_lines(table2),
        "",
        "![table2](figures/table2.png)",
        "",
        "## Epsilon sweep",
        "",
        f"{sweep['spec']['model']} swap with {sweep['spec']['n_agents']} robots, "
        f"{sweep['runs']} runs per point. *Mean peak P* = mean over runs and robot pairs of the "
        "pair's highest per-step collision probability under the beliefs; a valid constraint "
        "keeps it at or below eps.",
        "",
        f"The paper: {sweep['paper']}.",
        "",
        sweep_table(sweep),
        "",
        "![epsilon sweep](figures/epsilon_sweep.png)",
        "",
        "## Targets of issue 5",
        "",
        _targets(results),
        "",
    ]
    return "\n".join(lines)


def machine() -> dict[str, Any]:
    """CPU model and count, versions and the git commit (nothing else of the environment)."""
    import casadi
    import numpy

    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        names = [line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                 if line.startswith("model name")]
        cpu = names[0] if names else cpu
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, check=True, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    return {"cpu": cpu, "cpus": os.cpu_count(), "python": platform.python_version(),
            "casadi": casadi.__version__, "numpy": numpy.__version__, "commit": commit}


def _findings(results: dict[str, Any]) -> list[str]:
    """Bullet points comparing our measurements with the paper's claims."""
    lines = []
    for s in results["swaps"]:
        published = s.get("paper")
        if s["spec"]["mode"] != "filter" or published is None:
            continue
        lines.append(
            f"- {s['spec']['model']} x{s['spec']['n_agents']} swap: {percent(s['success_rate'])}"
            f" success, {s['collisions']} collisions over {s['runs']} runs (paper: "
            f"{percent(published['success_rate'])} over {published['runs'] or 'unstated'} "
            f"runs); MPC {cell(s['mpc_ms_mean'])} ms mean, {cell(s['mpc_ms_p95'])} ms p95 "
            f"(paper {cell(published['mpc_ms_mean'])} ms)."
        )
    rows = results["epsilon_sweep"]["rows"]
    by = {(r["method"], r["epsilon"]): r for r in rows}
    for epsilon in sorted({r["epsilon"] for r in rows}):
        theirs, ours = by.get(("thomas2021", epsilon)), by.get(("pcc_bound", epsilon))
        if theirs and ours and epsilon == results["plan"]["epsilon"]:
            peak = cell(theirs["peak_collision_probability_mean"], 3)
            lines.append(
                f"- At eps = {epsilon:g} the paper's constraint (`thomas2021`) let the robots' "
                f"per-step collision probability reach {peak} on average at each encounter "
                f"({cell(theirs['peak_over_epsilon'], 1)} x eps; "
                f"{percent(theirs['pairs_above_epsilon_fraction'])} of encounters above eps); "
                f"`pcc_bound` {cell(ours['peak_collision_probability_mean'], 3)} "
                f"({cell(ours['peak_over_epsilon'], 1)} x eps, "
                f"{percent(ours['pairs_above_epsilon_fraction'])} above eps)."
            )
    ratios = [r["peak_over_epsilon"] for r in rows if r["method"] == "thomas2021"]
    if ratios:
        lines.append(
            f"- Over the sweep, `thomas2021`'s mean peak collision probability was "
            f"{cell(min(ratios), 1)}-{cell(max(ratios), 1)} x eps: its bound is not an upper "
            "bound (it is 0 whenever the mean is outside the combined radius), so failures at "
            "large eps come from the constraint, not from eps."
        )
    for o in results["table2"]["ordering"]:
        lines.append(
            f"- Table 2 at {o['noise_scale']:g} Sigma: `pcc_bound` path length "
            f"{'below' if o['l_below_bounding_volume'] else 'NOT below'} and duration "
            f"{'below' if o['T_below_bounding_volume'] else 'NOT below'} the bounding volume's."
        )
    return lines


def _ordering_lines(table2: dict[str, Any]) -> list[str]:
    return [
        f"- {o['noise_scale']:g} Sigma: pcc_bound l < bounding_volume l: "
        f"{cell(o['l_below_bounding_volume'])}; T < bounding_volume T: "
        f"{cell(o['T_below_bounding_volume'])}"
        for o in table2["ordering"]
    ]


def _targets(results: dict[str, Any]) -> str:
    """The issue's targets with the measured numbers and whether each was met."""
    epsilon = results["plan"]["epsilon"]
    rows = []
    for s in results["swaps"]:
        if s["group"] != "paper":
            continue
        met = s["success_rate"] == 1.0 and s["collisions"] == 0 and s["runs"] >= 20
        rows.append([f"{s['spec']['model']} x{s['spec']['n_agents']} swap: 100% success, 0 "
                     "collisions, >= 20 runs",
                     f"{percent(s['success_rate'])}, {s['collisions']} collisions, "
                     f"{s['runs']} runs", cell(met)])
    for s in results["swaps"]:
        if s["group"] == "scale":
            rows.append([f"{s['spec']['model']} x{s['spec']['n_agents']} swap reported",
                         f"{percent(s['success_rate'])} success, {cell(s['mpc_ms_mean'])} ms "
                         "per solve", "reported"])
    for o in results["table2"]["ordering"]:
        met = o["l_below_bounding_volume"] and o["T_below_bounding_volume"]
        rows.append([f"Table 2 {o['noise_scale']:g} Sigma: pcc_bound l and T below bounding "
                     "volume", f"l {cell(o['l_below_bounding_volume'])}, T "
                     f"{cell(o['T_below_bounding_volume'])}", cell(met)])
    ours = [r for r in results["table2"]["rows"] if r["method"] == "pcc_bound"]
    if ours:
        worst_rate = max(r["collision_rate"] for r in ours)
        worst_p = max(r["step_collision_probability_max"] for r in ours)
        rows.append([f"Table 2: pcc_bound empirical collision rate <= eps = {epsilon:g}",
                     f"runs with a collision {percent(worst_rate)}, max step P(collision) "
                     f"{cell(worst_p, 3)}", cell(worst_rate <= epsilon and worst_p <= epsilon)])
    return markdown_table(["target", "measured", "met"], rows)


def _name(summary: dict[str, Any]) -> str:
    spec = summary["spec"]
    return f"{spec['model']} x{spec['n_agents']} swap ({spec['mode']})"
