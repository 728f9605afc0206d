"""``pcc swap``, ``pcc table2``, ``pcc epsilon-sweep`` and ``pcc report``: the paper's
experiments with its numbers beside ours (:mod:`experiments`).

Every command takes ``--seed`` (run ``i`` uses ``seed + i``), ``--json`` (the result on stdout,
strict JSON), ``--plot FILE`` (the figure), every safety-filter option
(:func:`pcc.options.add_filter_options`; the swept ones excepted), ``--env KEY=VALUE``,
``--workers N`` / ``--ray-address ADDR`` (episodes as Ray tasks, :mod:`experiments.parallel`)
and shows tqdm progress on stderr (``--no-progress`` hides it). ``--horizon`` and
``--max-steps`` shorten runs (CI). Heavy imports happen inside the commands.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

from experiments import RISK_SAMPLES
from pcc import options

_MODES = ("filter", "mpc-only", "nominal")


def register(subparsers: argparse._SubParsersAction,
             bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``swap``, ``table2``, ``epsilon-sweep`` and ``report`` to ``pcc``."""
    swap = subparsers.add_parser(
        "swap", help="robots on a circle swap places through the safety filter (Fig. 2/3)",
        description="N robots evenly spaced on a circle drive to the antipodal points; every "
        "robot treats the others as moving obstacles through their communicated plans. Prints "
        "success, collisions, minimum true separation, path length, duration and MPC solve "
        "times beside the paper's numbers. Unset options take the experiment's defaults "
        "(experiments.swap.SWAP), printed with the result.")
    swap.add_argument("--runs", type=int, default=10, help="seeded runs (default 10, as the "
                      "paper)")
    _add_spec_arguments(swap, agents=True)
    _add_output_arguments(swap)
    swap.set_defaults(func=_swap)

    table2 = subparsers.add_parser(
        "table2", help="the paper's Table 2: crossing an uncertain obstacle at 1/4/16 Sigma",
        description="One robot from (0, 0) to (3, 0) past an obstacle at (1.5, 0): minimum "
        "distance d, path length l and duration T per method and measurement noise, beside "
        "the paper's numbers. Unset options take experiments.table2.CROSSING.")
    table2.add_argument("--runs", type=int, default=10, help="runs per cell (default 10)")
    table2.add_argument("--methods", nargs="+", default=None,
                        help="constraint methods (default bounding_volume thomas2021 pcc_bound)")
    table2.add_argument("--noise-scales", nargs="+", type=float, default=None,
                        help="measurement noise factors (default 1 4 16)")
    _add_spec_arguments(table2, exclude=("method",))
    _add_output_arguments(table2)
    table2.set_defaults(func=_table2)

    sweep = subparsers.add_parser(
        "epsilon-sweep", help="success and empirical per-step collision probability vs eps",
        description="Seeded swaps at eps from 0.01 to 0.3 for thomas2021 and pcc_bound: "
        "success rate and the per-step collision probability under the robots' beliefs "
        "(Monte Carlo) against eps. Unset options take experiments.epsilon_sweep.SWEEP "
        "(4 unicycles, the paper's per-step reading without a margin: PAPER_READING).")
    sweep.add_argument("--runs", type=int, default=5, help="runs per point (default 5)")
    sweep.add_argument("--epsilons", nargs="+", type=float, default=None,
                       help="thresholds (default 0.01 0.02 0.05 0.1 0.15 0.2 0.25 0.3)")
    sweep.add_argument("--methods", nargs="+", default=None,
                       help="constraint methods (default thomas2021 pcc_bound)")
    _add_spec_arguments(sweep, agents=True, exclude=("epsilon", "method"))
    _add_output_arguments(sweep)
    sweep.set_defaults(func=_sweep)

    report = subparsers.add_parser(
        "report", help="rerun every experiment with fixed seeds; write docs/results.md",
        description="Runs the swaps (unicycle 2/4, quadrotor 4/6), the scaling swaps "
        "(unicycle 8/16, quadrotor 10), Table 2 and the epsilon sweep with fixed seeds and "
        "writes OUT/results.md, OUT/results.json and OUT/figures/*.png. Takes a while: run it "
        "niced in the background.")
    report.add_argument("--out", type=options.output_directory, default="docs",
                        help="output directory (default docs)")
    report.add_argument("--runs", type=int, default=20, help="runs per swap (default 20)")
    report.add_argument("--scale-runs", type=int, default=5,
                        help="runs per scaling swap (default 5)")
    report.add_argument("--table2-runs", type=int, default=20,
                        help="runs per Table 2 cell (default 20)")
    report.add_argument("--sweep-runs", type=int, default=10,
                        help="runs per epsilon-sweep point (default 10)")
    report.add_argument("--horizon", type=int, default=None, help="MPC steps (default: the "
                        "model's, 10 unicycle / 20 quadrotor)")
    report.add_argument("--max-steps", type=int, default=None,
                        help="episode step limit (default 400 = 40 s)")
    report.add_argument("--render-only", action="store_true",
                        help="rewrite results.md and the JSON-derived figures from "
                        "OUT/results.json without running anything")
    report.add_argument("--seed", type=int, default=0)
    report.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    options.add_parallel_options(report)
    report.set_defaults(func=_report)


def _add_spec_arguments(parser: argparse.ArgumentParser, agents: bool = False,
                        exclude: tuple[str, ...] = ()) -> None:
    """The run-spec options; unset = the base spec's. ``exclude``: filter fields the command
    sweeps itself."""
    parser.add_argument("--model", choices=options.MODELS, help="robot model (default unicycle)")
    if agents:
        parser.add_argument("--agents", type=int, help="robots (default 4)")
    parser.add_argument("--mode", choices=_MODES,
                        help="filter: goal-seeking nominal through the safety filter "
                        "(default); mpc-only: the paper's goal-tracking MPC; nominal: no filter")
    parser.add_argument("--max-steps", type=int, help="episode step limit (default 400 = 40 s)")
    parser.add_argument("--keep-right", type=float,
                        help="lateral aim offset of the goal-seeking nominal (m)")
    parser.add_argument("--risk-samples", type=int,
                        help="Monte Carlo draws per pair-step of the collision probability "
                        f"under the beliefs (0 = off; default {RISK_SAMPLES})")
    options.add_env_option(parser)
    options.add_filter_options(parser, exclude)
    options.add_parallel_options(parser)


def _add_output_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="run i uses seed + i (default 0)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--plot", type=options.output_file, metavar="FILE",
                        help="write the figure (PNG)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def _spec(args: argparse.Namespace, base: Any) -> Any:
    """``base`` (a :class:`agents.run.RunSpec`) with every spec option given on the command
    line: model, robots, env options, mode, then the filter options."""
    from experiments.runner import with_mode

    env = options.env_options(args)
    if args.max_steps is not None:
        env["max_steps"] = args.max_steps
    given = {k: v for k, v in (("model", args.model), ("n_agents", getattr(args, "agents", None)),
                               ("keep_right", args.keep_right),
                               ("risk_samples", args.risk_samples)) if v is not None}
    spec = replace(base, **given, env_options={**base.env_options, **env})
    if args.mode is not None:
        spec = with_mode(spec, args.mode)
    if spec.filter is None:
        if options.filter_options_given(args):
            raise ValueError("filter options have no effect with --mode nominal (no filter)")
        return spec
    return replace(spec, filter=options.filter_config(args, spec.filter))


def _settings(spec: dict[str, Any], swept: tuple[str, ...] = ()) -> str:
    """One line with the settings of a spec (its ``describe()``) that the command did not
    vary (``swept``), for the text output."""
    keys = ("model", "n_agents", "mode", "method", "epsilon", "horizon", "max_steps",
            "keep_right", "margin", "risk_samples")
    return "settings: " + ", ".join(f"{k} {spec[k]}" for k in keys if k not in swept)


def _emit(args: argparse.Namespace, result: dict[str, Any], text: str, plot: Any) -> int:
    """Print JSON or ``text``; write the plot with ``plot(path)`` if ``--plot`` was given."""
    if args.plot is not None:
        plot(args.plot)
    if args.json:
        options.print_json(result)
    else:
        print(text)
        if args.plot is not None:
            print(f"wrote {args.plot}")
    return 0


def _swap(args: argparse.Namespace) -> int:
    from experiments.swap import SWAP, plot_swap, robot_table, run_swap, swap_table

    spec = _spec(args, SWAP)
    with options.executor(args) as executor:
        result = run_swap(spec, args.runs, args.seed, not args.no_progress, executor)
    summary = result.summary
    text = (f"{swap_table([summary])}\n\nper robot over {summary['runs']} run(s):\n"
            f"{robot_table(summary)}\n\n{_settings(summary['spec'])}")
    return _emit(args, summary, text, lambda path: plot_swap(result, path))


def _table2(args: argparse.Namespace) -> int:
    from experiments import paper
    from experiments.table2 import CROSSING, METHODS, plot_table2, run_table2, table2_table

    spec = _spec(args, CROSSING)
    with options.executor(args) as executor:
        result = run_table2(spec, args.runs, args.seed, tuple(args.methods or METHODS),
                            tuple(args.noise_scales or paper.TABLE2_NOISE_SCALES),
                            not args.no_progress, executor)
    text = f"{table2_table(result)}\n\n{_settings(result['spec'], ('method', 'n_agents'))}"
    return _emit(args, result, text, lambda path: plot_table2(result, path))


def _sweep(args: argparse.Namespace) -> int:
    from experiments.epsilon_sweep import (
        EPSILONS,
        METHODS,
        SWEEP,
        plot_sweep,
        run_epsilon_sweep,
        sweep_table,
    )

    spec = _spec(args, SWEEP)
    with options.executor(args) as executor:
        result = run_epsilon_sweep(spec, args.runs, args.seed, tuple(args.epsilons or EPSILONS),
                                   tuple(args.methods or METHODS), not args.no_progress,
                                   executor)
    text = (f"{sweep_table(result)}\n\npaper: {result['paper']}\n"
            f"{_settings(result['spec'], ('method', 'epsilon'))}")
    return _emit(args, result, text, lambda path: plot_sweep(result, path))


def _report(args: argparse.Namespace) -> int:
    from experiments.report import ReportPlan, build_report, render_report

    if args.render_only:
        path = render_report(args.out)
    else:
        plan = ReportPlan(runs=args.runs, scale_runs=args.scale_runs,
                          table2_runs=args.table2_runs, sweep_runs=args.sweep_runs,
                          seed=args.seed).shortened(args.horizon, args.max_steps)
        with options.executor(args) as executor:
            path = build_report(args.out, plan, progress=not args.no_progress,
                                executor=executor)
    print(f"wrote {path}")
    return 0
