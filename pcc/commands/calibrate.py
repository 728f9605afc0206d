"""``pcc calibrate``: does ``epsilon`` keep its promise in closed loop?

Library: :mod:`experiments.calibration`. Per constraint method and budget, seeded episodes with
the safety filter inside the env (``risk_allocation="episode"`` unless told otherwise): the
fraction of episodes with any ground-truth collision and its Clopper-Pearson 95 % interval,
goal rate, mean time to goal, intervention and fallback rates (JSON rows on stdout), a
reliability diagram (``--out DIR``: ``DIR/reliability.png`` and ``DIR/calibration.json``) and
the step-level calibration of the believed risk. Progress on stderr.
"""

from __future__ import annotations

import argparse
import sys

from pcc import options


def register(subparsers: argparse._SubParsersAction,
             bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``calibrate`` to ``pcc``."""
    parser = subparsers.add_parser(
        "calibrate", help="empirical collision-episode rate against the risk budget",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", choices=options.MODELS, default="unicycle")
    parser.add_argument("--agents", type=int, default=4, help="robots (default 4)")
    parser.add_argument("--scenario", choices=options.SCENARIOS, default="random")
    parser.add_argument("--policy", default="goal_seeking",
                        help="nominal policy: goal_seeking or a PPO model (zip or run directory)")
    parser.add_argument("--budgets", nargs="+", type=float, default=[0.01, 0.02, 0.05, 0.1, 0.2],
                        help="episode risk budgets (the filter's epsilon)")
    parser.add_argument("--methods", nargs="+", default=["pcc_bound", "thomas2021"],
                        help="constraint methods, one curve each")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per budget")
    parser.add_argument("--seed", type=int, default=5000,
                        help="episode i uses seed + i, the same for every budget (default 5000)")
    parser.add_argument("--out", type=options.output_directory,
                        help="write calibration.json and reliability.png here")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--nominal", action=argparse.BooleanOptionalAction, default=True,
                        help="also run the same episodes without the filter (the 'unfiltered' "
                             "row: the baseline rates and time to goal; default on)")
    options.add_env_option(parser)
    options.add_parallel_options(parser)
    options.add_filter_options(parser, exclude=("epsilon", "method"))
    parser.set_defaults(func=_calibrate)


def _calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from agents.run import RunSpec
    from experiments.calibration import (
        BASE_CONFIG,
        calibrate,
        make_episode_runner,
        plot_reliability,
        step_calibration,
    )
    from experiments.provenance import machine

    if args.episodes < 1:
        raise ValueError(f"--episodes must be a positive integer, got {args.episodes}")
    config = options.filter_config(args, BASE_CONFIG)
    for budget in args.budgets:
        config.replace(epsilon=budget)  # validates every budget before anything runs
    for method in args.methods:
        config.replace(method=method)
    spec = RunSpec(model=args.model, n_agents=args.agents, scenario=args.scenario,
                   env_options=options.env_options(args), filter=config, policy=args.policy)
    with options.executor(args) as executor:
        rows, records = calibrate(make_episode_runner(spec), args.methods, args.budgets,
                                  args.episodes, seed=args.seed, executor=executor,
                                  nominal=args.nominal)
    steps = {}
    for (method, budget), done in records.items():
        if budget is None:
            continue
        risk = np.concatenate([r.step_risk for r in done]) if done else np.zeros(0)
        hits = np.concatenate([r.step_collided for r in done]) if done else np.zeros(0, bool)
        steps[f"{method}@{budget:g}"] = step_calibration(risk, hits)
    result = {"spec": spec.to_dict(), "seed": args.seed, "machine": machine(), "rows": rows,
              "step_calibration": steps}
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "calibration.json").write_text(options.dumps(result, indent=2))
        plot_reliability(rows, args.out / "reliability.png",
                         title=f"{args.agents} {args.model}s, {args.scenario}")
        print(f"wrote {args.out / 'calibration.json'} and {args.out / 'reliability.png'}",
              file=sys.stderr)
    if args.json:
        options.print_json(result)
        return 0
    print(f"{'method':<12} {'budget':>7} {'episodes':>8} {'collided':>8} {'rate':>7} "
          f"{'95% CI':>15} {'goal':>6} {'t goal':>7} {'interv.':>7} {'fallb.':>7}")
    for row in rows:
        time_to_goal = row["mean_time_to_goal"]
        budget = "-" if row["budget"] is None else f"{row['budget']:g}"
        print(f"{row['method']:<12} {budget:>7} {row['episodes']:>8} "
              f"{row['collision_episodes']:>8} {row['collision_episode_rate']:>7.3f} "
              f"[{row['ci_low']:.3f}, {row['ci_high']:.3f}] {row['goal_rate']:>6.3f} "
              f"{time_to_goal if time_to_goal is not None else float('nan'):>7.1f} "
              f"{row['intervention_rate']:>7.3f} {row['fallback_rate']:>7.3f}")
    return 0
