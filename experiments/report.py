"""``pcc report``: rerun every experiment with fixed seeds and write ``results.md``.

:func:`build_report` runs the swaps the paper shows (unicycles 2 and 4, quadrotors 4 and 6, with
the filter's defaults) plus the 4-unicycle swap unfiltered and under the paper's per-step reading,
the swaps beyond the paper (unicycles 8 and 16, quadrotors 10), Table 2, the epsilon sweep and
the constraint-boundary table (:mod:`experiments.boundary`), and writes
``OUT/results.json`` (every number), ``OUT/figures/*.png`` and ``OUT/results.md``.
:func:`render_report` rewrites the markdown and the JSON-derived figures from ``results.json``
alone, so every measured number in the markdown comes from the run that wrote the JSON.

The JSON records the command's plan, the git commit and the machine (CPU model and count,
Python, CasADi and numpy versions) -- nothing else about the environment.
"""

from __future__ import annotations

import json
import string
from dataclasses import asdict, dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from agents.run import RunSpec, dumps
from experiments import RISK_SAMPLES, calibration, paper
from experiments.boundary import boundary_rows
from experiments.epsilon_sweep import (
    EPSILONS,
    PAPER_READING,
    SWEEP,
    plot_sweep,
    run_epsilon_sweep,
    sweep_table,
)
from experiments.parallel import Executor
from experiments.provenance import machine
from experiments.runner import with_mode
from experiments.swap import SWAP, plot_scaling, plot_swap, robot_table, run_swap, swap_table
from experiments.table2 import CROSSING, plot_table2, run_table2, table2_table
from experiments.tables import cell, markdown_table, percent

SWAPS = (("unicycle", 2), ("unicycle", 4), ("quadrotor", 4), ("quadrotor", 6))
SCALE = (("unicycle", 8), ("unicycle", 16), ("quadrotor", 10))
_DETOUR = 3.0  # a path longer than this many straight-line distances is reported
BASELINE = ("unicycle", 4)
"""The swap also run unfiltered (the nominal alone) and under the paper's per-step reading
(``experiments.epsilon_sweep.PAPER_READING``)."""
CALIBRATION = "calibration"
"""Directory (under the report's) whose ``NAME/calibration.json`` results the report renders."""
TEMPLATE = "templates/results.md"
"""The report's prose, with ``${name}`` fields for the numbers and tables (``string.Template``)."""


@dataclass(frozen=True)
class ReportPlan:
    """How much :func:`build_report` runs (the defaults are the committed report's).

    Attributes:
        swap: the spec of every swap (model and robots are set per swap); ``mode`` ``filter``.
        crossing: the spec of Table 2 (method and noise are set per cell).
        sweep: the spec of the epsilon sweep (method and eps are set per point).
        runs: seeded runs per swap of ``swaps`` (and of the unfiltered baseline).
        scale_runs: runs per swap of ``scale``.
        table2_runs: runs per Table 2 cell.
        sweep_runs: runs per epsilon-sweep point.
        seed: run ``i`` of every experiment uses ``seed + i``.
        swaps, scale: ``(model, robots)`` of the paper's swaps and of the larger ones.
        epsilons: the sweep's thresholds.
    """

    swap: RunSpec = SWAP
    crossing: RunSpec = CROSSING
    sweep: RunSpec = SWEEP
    runs: int = 20
    scale_runs: int = 5
    table2_runs: int = 20
    sweep_runs: int = 10
    seed: int = 0
    swaps: tuple[tuple[str, int], ...] = SWAPS
    scale: tuple[tuple[str, int], ...] = SCALE
    epsilons: tuple[float, ...] = EPSILONS

    def shortened(self, horizon: int | None, max_steps: int | None) -> ReportPlan:
        """The plan with every spec's ``horizon`` and/or ``max_steps`` replaced (if given)."""
        changes = {k: v for k, v in (("horizon", horizon), ("max_steps", max_steps))
                   if v is not None}
        return replace(self, **{name: getattr(self, name).replace(**changes)
                                for name in ("swap", "crossing", "sweep")})

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the specs as their flat :meth:`RunSpec.describe` views."""
        values = asdict(self)
        values.update({name: getattr(self, name).describe()
                       for name in ("swap", "crossing", "sweep")})
        return values


def build_report(out: str | Path, plan: ReportPlan = ReportPlan(),
                 progress: bool = True, executor: Executor | None = None) -> Path:
    """Run everything of ``plan``; write ``results.json``, the figures and ``results.md``."""
    out = Path(out)
    model, n = BASELINE
    swaps = [("paper", replace(plan.swap, model=m, n_agents=k), plan.runs) for m, k in plan.swaps]
    swaps += [("baseline", with_mode(replace(plan.swap, model=model, n_agents=n), "nominal"),
               plan.runs),
              ("ablation", replace(plan.swap, model=model, n_agents=n).replace(
                  **PAPER_READING), plan.runs)]
    swaps += [("scale", replace(plan.swap, model=m, n_agents=k), plan.scale_runs)
              for m, k in plan.scale]
    bar = tqdm(total=len(swaps) + 2, desc="report", unit="experiment", disable=not progress,
               dynamic_ncols=True)
    results: dict[str, Any] = {"plan": plan.to_dict(), "machine": machine(),
                               "boundary": boundary_rows(), "swaps": []}
    executor = executor or Executor(progress=progress)
    for group, spec, runs in swaps:
        result = run_swap(spec, runs, plan.seed, progress, executor)
        result.summary["group"] = group
        kind = "filter_per_step" if group == "ablation" else spec.mode
        result.summary["figure"] = f"figures/swap_{spec.model}_{spec.n_agents}_{kind}.png"
        plot_swap(result, out / result.summary["figure"])
        results["swaps"].append(result.summary)
        bar.update()
    results["table2"] = run_table2(plan.crossing, plan.table2_runs, plan.seed, progress=progress,
                                   executor=executor)
    bar.update()
    results["epsilon_sweep"] = run_epsilon_sweep(plan.sweep, plan.sweep_runs, plan.seed,
                                                 epsilons=plan.epsilons, progress=progress,
                                                 executor=executor)
    bar.update()
    bar.close()
    (out / "results.json").write_text(dumps(results, indent=1))
    return render_report(out)


def render_report(out: str | Path) -> Path:
    """Draw the JSON-derived figures and write ``results.md`` from ``out/results.json``."""
    out = Path(out)
    results = json.loads((out / "results.json").read_text())
    figures = out / "figures"
    plot_scaling([s for s in results["swaps"] if s["group"] in ("paper", "scale")],
                 figures / "scaling.png")
    plot_table2(results["table2"], figures / "table2.png")
    plot_sweep(results["epsilon_sweep"], figures / "epsilon_sweep.png")
    calibrations = {path.parent.name: json.loads(path.read_text())
                    for path in sorted(out.glob(f"{CALIBRATION}/*/calibration.json"))}
    path = out / "results.md"
    path.write_text(markdown(results, calibrations))
    return path


def markdown(results: dict[str, Any], calibrations: dict[str, dict[str, Any]] | None = None) -> str:
    """The report text: :data:`TEMPLATE` filled in; every number is read from ``results`` and
    from ``calibrations`` (``pcc calibrate`` results by name, :func:`calibration_text`)."""
    plan, m = results["plan"], results["machine"]
    swaps = [s for s in results["swaps"] if s["group"] in ("paper", "baseline", "ablation")]
    scale = [s for s in results["swaps"] if s["group"] == "scale"]
    table2, sweep = results["table2"], results["epsilon_sweep"]
    template = string.Template(resources.files(__package__).joinpath(TEMPLATE).read_text())
    return template.substitute(
        options=_options(plan), commit=m["commit"], cpu=m["cpu"], cpus=m["cpus"],
        python=m["python"], casadi=m["casadi"], hardware=paper.HARDWARE,
        risk_samples=RISK_SAMPLES, max_steps=plan["swap"]["max_steps"],
        findings="\n".join(_findings(results)), shortfalls="\n".join(_shortfalls(results)),
        boundary_table=_boundary_table(results["boundary"]),
        swap_driver=_driver(plan["swap"]), swap_table=swap_table(swaps),
        swap_figures="".join(f"![{_name(s)}]({s['figure']})\n\n" for s in swaps),
        scale_table=swap_table(scale),
        scale_robots="".join(
            f"Per robot, {s['spec']['model']} x{s['spec']['n_agents']}:\n\n{robot_table(s)}\n\n"
            f"![{_name(s)}]({s['figure']})\n\n" for s in scale),
        table2_driver=_driver(table2["spec"], swept=True), table2_runs=table2["runs"],
        table2_table=table2_table(table2), ordering="\n".join(_ordering_lines(table2)),
        sweep_model=sweep["spec"]["model"], sweep_agents=sweep["spec"]["n_agents"],
        sweep_driver=_driver(sweep["spec"], swept=True), sweep_runs=sweep["runs"],
        sweep_paper=sweep["paper"], sweep_table=sweep_table(sweep), targets=_targets(results),
        calibration=calibration_text(calibrations or {}),
    )


def calibration_text(calibrations: dict[str, dict[str, Any]]) -> str:
    """One section per ``pcc calibrate`` result (``OUT/calibration/NAME/calibration.json``, with
    its ``reliability.png``): the command that reproduces it (and the commit it ran at, when
    recorded) and its rows."""
    if not calibrations:
        return (f"No calibration results in `{CALIBRATION}/` (write them with `pcc calibrate ... "
                f"--out {CALIBRATION}/NAME` in the report's directory).")
    parts = []
    for name, result in calibrations.items():
        commit = result.get("machine", {}).get("commit")
        at = f" (at commit `{commit}`)" if commit else ""
        parts.append(f"### {name}\n\n`{calibration.command_of(result)}`{at}\n\n"
                     f"{calibration.markdown_table(result)}\n\n"
                     f"![{name}]({CALIBRATION}/{name}/reliability.png)")
    return "\n\n".join(parts)


def _options(plan: dict[str, Any]) -> str:
    """The ``pcc report`` options that reproduce ``plan``."""
    options = " ".join(f"--{k.replace('_', '-')} {plan[k]}"
                       for k in ("runs", "scale_runs", "table2_runs", "sweep_runs", "seed"))
    if plan["swap"]["horizon"] is not None:
        options += f" --horizon {plan['swap']['horizon']}"
    if plan["swap"]["max_steps"] != SWAP.describe()["max_steps"]:
        options += f" --max-steps {plan['swap']['max_steps']}"
    return options


def _driver(spec: dict[str, Any], swept: bool = False) -> str:
    """How a spec drives its robots, in words (``swept``: method and eps vary, say neither)."""
    nominal = f"the goal-seeking nominal aiming {spec['keep_right']:g} m right of its goal"
    if spec["mode"] == "nominal":
        return nominal + " without any filter"
    margin = "the filter's own margin" if spec["margin"] is None else (
        f"margin {spec['margin']:g} m")
    horizon = "default horizon" if spec["horizon"] is None else f"horizon {spec['horizon']}"
    what = f"{margin}, {horizon}"
    reading = {"step": "per step and neighbour", "horizon": "per plan and neighbour",
               "episode": "per robot and episode"}.get(spec.get("risk_allocation"))
    if swept and reading:
        what = f"eps {reading}, {what}"
    if not swept:
        what = f"`{spec['method']}`, eps {spec['epsilon']:g}" + (
            f" {reading}" if reading else "") + f", {what}"
    if spec["mode"] == "mpc-only":
        return f"the paper's goal-tracking MPC ({what})"
    return f"{nominal} through the safety filter ({what})"


def _findings(results: dict[str, Any]) -> list[str]:
    """Bullet points: our measurements beside the paper's claims (phrased from the numbers)."""
    lines = []
    eps = results["plan"]["swap"]["epsilon"]
    edges = {(r["method"], r["epsilon"]): r for r in results["boundary"]}
    theirs, ours = edges.get(("thomas2021", eps)), edges.get(("pcc_bound", eps))
    if theirs and ours:
        inside = "inside" if theirs["boundary"] < theirs["combined_radius"] else "outside"
        lines.append(
            f"- **Bound.** At eps = {eps:g} the paper's constraint lets the mean come to "
            f"{cell(theirs['boundary'], 3)} m, {inside} the combined radius "
            f"{cell(theirs['combined_radius'], 1)} m, where the exact collision probability is "
            f"{cell(theirs['probability'], 3)} ({cell(theirs['ratio'], 1)} x eps); `pcc_bound` "
            f"stops at {cell(ours['boundary'], 3)} m, where it is {cell(ours['probability'], 3)}."
        )
    for s in results["swaps"]:
        published = s.get("paper")
        if s["group"] != "paper" or published is None:
            continue
        speed = s["mpc_ms_mean"] / published["mpc_ms_mean"]
        lines.append(
            f"- **{s['spec']['model']} x{s['spec']['n_agents']} swap.** "
            f"{percent(s['success_rate'])} success and {s['collisions']} collisions over "
            f"{s['runs']} runs (paper: {percent(published['success_rate'])} over "
            f"{published['runs'] or 'an unstated number of'} runs); MPC "
            f"{cell(s['mpc_ms_mean'])} ms mean, {cell(s['mpc_ms_p95'])} ms p95 per solve, "
            f"{cell(speed, 2)} x the paper's {cell(published['mpc_ms_mean'])} ms."
        )
    rows = results["epsilon_sweep"]["rows"]
    by = {(r["method"], r["epsilon"]): r for r in rows}
    theirs, ours = by.get(("thomas2021", eps)), by.get(("pcc_bound", eps))
    if theirs and ours:
        lines.append(
            f"- **Empirical risk (sweep, eps = {eps:g}).** Mean peak per-step collision "
            "probability under the beliefs over certified steps (the constraint in force): "
            f"`thomas2021` {cell(theirs['certified_peak_collision_probability_mean'], 3)}, "
            f"`pcc_bound` {cell(ours['certified_peak_collision_probability_mean'], 3)} (largest "
            f"certified step P {cell(theirs['certified_step_collision_probability_max'], 3)} "
            f"and {cell(ours['certified_step_collision_probability_max'], 3)}); over all steps "
            f"{cell(theirs['peak_collision_probability_mean'], 3)} and "
            f"{cell(ours['peak_collision_probability_mean'], 3)}; success "
            f"{percent(theirs['success_rate'])} and {percent(ours['success_rate'])}. The "
            "constraint bounds the planned step (checked in `tests/test_filter.py`); the "
            "executed belief, one measurement update later, can sit a little closer."
        )
    for method in ("thomas2021", "pcc_bound"):
        mine = [r for r in rows if r["method"] == method]
        if mine:
            certified = [r["certified_peak_collision_probability_mean"] for r in mine]
            ratios = [r["certified_step_collision_probability_max"] / r["epsilon"] for r in mine]
            lines.append(
                f"- **Sweep, `{method}`.** Over eps {mine[0]['epsilon']:g}-"
                f"{mine[-1]['epsilon']:g}: certified mean peak P {cell(min(certified), 3)}-"
                f"{cell(max(certified), 3)}; largest certified step P "
                f"{cell(min(ratios), 2)}-{cell(max(ratios), 2)} x eps, above eps at "
                f"{sum(x > 1.0 for x in ratios)} of {len(mine)} thresholds; success "
                + ", ".join(f"{percent(r['success_rate'])} at {r['epsilon']:g}" for r in mine)
                + "."
            )
    for o in results["table2"]["ordering"]:
        lines.append(
            f"- **Table 2, {o['noise_scale']:g} Sigma.** `pcc_bound` path length "
            f"{'below' if o['l_below_bounding_volume'] else 'not below'} and duration "
            f"{'below' if o['T_below_bounding_volume'] else 'not below'} the bounding "
            "volume's (the paper's ordering for its method)."
        )
    return lines


def _shortfalls(results: dict[str, Any]) -> list[str]:
    """Bullet points for every filtered swap, and every ``pcc_bound`` Table 2 cell and sweep
    point, that did not always succeed."""
    lines = []
    for s in results["swaps"]:
        if s["spec"]["mode"] != "nominal" and s["success_rate"] < 1.0:
            missed = [d for r in s["per_run"]
                      for d, reached, hit in zip(r["final_distance"], r["reached"],
                                                 r["collided"], strict=True)
                      if not reached and not hit]
            where = (f"; {len(missed)} robot(s) neither reached nor collided, ending "
                     f"{cell(min(missed))}-{cell(max(missed))} m from their goals"
                     if missed else "")
            lines.append(
                f"- {_name(s)}: "
                f"{percent(s['success_rate'])} success, {s['collisions']} collisions in "
                f"{s['runs']} runs{where}."
            )
        detours = [(p, d) for r in s["per_run"]
                   for p, d in zip(r["path_length"], r["straight_distance"], strict=True)
                   if p > _DETOUR * d]
        if s["spec"]["mode"] != "nominal" and detours:
            longest = max(detours)
            lines.append(
                f"- {_name(s)}: {len(detours)} robot-run(s) travelled more than {_DETOUR:g} x "
                f"the straight-line distance (longest {cell(longest[0], 1)} m for a "
                f"{cell(longest[1], 1)} m trip): erratic excursions that the success rate "
                "does not show."
            )
    for r in results["table2"]["rows"]:
        if r["method"] == "pcc_bound" and r["success_rate"] < 1.0:
            lines.append(
                f"- Table 2, `pcc_bound` at {r['noise_scale']:g} Sigma: "
                f"{percent(r['success_rate'])} of runs reached the goal, {r['collisions']} "
                "collisions."
            )
    ours = [r for r in results["epsilon_sweep"]["rows"] if r["method"] == "pcc_bound"]
    over = [(r["certified_step_collision_probability_max"] / r["epsilon"], r["epsilon"])
            for r in ours]
    if over and max(over)[0] > 1.0:
        ratio, epsilon = max(over)
        lines.append(
            f"- Epsilon sweep, `pcc_bound`: the largest per-step collision probability of the "
            f"executed beliefs on certified steps exceeded eps at {sum(x > 1 for x, _ in over)}"
            f" of {len(over)} thresholds, by up to {cell(ratio, 2)} x (at eps {epsilon:g}): "
            "the guarantee covers the plan, not the next measurement update."
        )
    for r in ours:
        if r["success_rate"] < 1.0:
            lines.append(
                f"- Epsilon sweep, `pcc_bound` at eps {r['epsilon']:g}: "
                f"{percent(r['success_rate'])} success, {r['collisions']} collisions, mean peak "
                f"P {cell(r['peak_collision_probability_mean'], 3)}."
            )
    return lines or ["- Nothing: every `pcc_bound` run succeeded."]


def _boundary_table(rows: list[dict[str, Any]]) -> str:
    return markdown_table(
        ["method", "eps", "least centre distance (m)", "exact P there", "P / eps"],
        [[r["method"], f"{r['epsilon']:g}", cell(r["boundary"], 3), cell(r["probability"], 4),
          cell(r["ratio"], 2)] for r in rows])


def _ordering_lines(table2: dict[str, Any]) -> list[str]:
    return [
        f"- {o['noise_scale']:g} Sigma: pcc_bound l < bounding_volume l: "
        f"{cell(o['l_below_bounding_volume'])}; T < bounding_volume T: "
        f"{cell(o['T_below_bounding_volume'])}"
        for o in table2["ordering"]
    ]


def _targets(results: dict[str, Any]) -> str:
    """The report's targets with the measured numbers and whether each was met."""
    epsilon = results["plan"]["swap"]["epsilon"]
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
        worst_certified = max(r["certified_step_collision_probability_max"] for r in ours)
        rows.append([f"Table 2: pcc_bound empirical collision rate <= eps = {epsilon:g}",
                     f"runs with a ground-truth collision: {percent(worst_rate)} (worst noise "
                     f"level); largest per-step P(collision) under the beliefs "
                     f"{cell(worst_p, 3)}, over certified steps {cell(worst_certified, 3)}",
                     cell(worst_rate <= epsilon)])
    return markdown_table(["target", "measured", "met"], rows)


def _name(summary: dict[str, Any]) -> str:
    spec = summary["spec"]
    if spec["mode"] == "nominal":
        how = "no filter"
    else:
        how = f"{spec['mode']}, " + ("filter's own margin" if spec["margin"] is None
                                     else f"margin {spec['margin']:g} m")
        if spec.get("risk_allocation") == "step":
            how += ", the paper's per-step eps"
    return f"{spec['model']} x{spec['n_agents']} swap ({how})"
