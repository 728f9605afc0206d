"""``pcc train``, ``pcc evaluate`` and ``pcc bench ppo`` (PPO with the safety filter in the loop).

Heavy imports (torch, stable-baselines3, CasADi) happen inside the command functions.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

from pcc import options


def register(subparsers: argparse._SubParsersAction,
             bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``train`` and ``evaluate`` to ``pcc`` and ``ppo`` to ``pcc bench``."""
    train = subparsers.add_parser(
        "train", help="train PPO (parameter sharing) with or without the safety filter in the loop",
        description="Train a shared PPO policy for every robot. Writes OUT/model.zip, "
        "checkpoints, TensorBoard logs, history.json, learning_curve.png and training.json.")
    _add_env_arguments(train, defaults=True)
    train.add_argument("--timesteps", type=int, default=2_000_000,
                       help="total SB3 timesteps (agent slot-steps; default 2000000)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--out", type=options.output_directory, default="runs/ppo",
                       help="run directory (default runs/ppo)")
    train.add_argument("--config", type=Path, help="JSON file overriding train/configs/"
                       "ppo_default.json keys, or the name of a packaged one (ppo_imitation: "
                       "DAgger of MPC-only, then PPO)")
    train.add_argument("--resume", type=Path, help="checkpoint zip or run directory to continue")
    train.add_argument("--copies", type=int, help="env copies (overrides the config n_copies)")
    train.add_argument("--subprocess", action=argparse.BooleanOptionalAction, default=None,
                       help="step env copies in worker processes (overrides the config)")
    train.add_argument("--force", action="store_true",
                       help="overwrite an existing OUT/model.zip")
    options.add_parallel_options(train, what="env copies (Ray actors) and DAgger episodes")
    _add_output_arguments(train)
    train.set_defaults(func=_train)

    evaluate = subparsers.add_parser(
        "evaluate", help="goal, collision and intervention rates of a policy (seeded episodes)",
        description="Evaluate a PPO model (zip or run directory) or a baseline. The env and "
        "the filter (on a run trained with --filter) default to the ones in the run's "
        "training.json; --no-filter evaluates without it.")
    evaluate.add_argument("--policy", required=True,
                          help="PPO model zip, pcc train run directory, goal_seeking or mpc_only")
    _add_env_arguments(evaluate, defaults=False)
    evaluate.add_argument("--episodes", type=int, default=200)
    evaluate.add_argument("--seed", type=int, default=1000,
                          help="episode i uses seed + i (default 1000, unlike training's 0)")
    evaluate.add_argument("--compare", action="store_true",
                          help="also run PPO +/- filter, goal-seeking + filter and MPC-only")
    evaluate.add_argument("--out", type=options.output_file,
                          help="write the JSON here (and, with --compare, a PNG beside it)")
    evaluate.add_argument("--keep-right", type=float, default=None,
                          help="lateral aim offset of goal_seeking (m, default 0)")
    options.add_parallel_options(evaluate)
    _add_output_arguments(evaluate)
    evaluate.set_defaults(func=_evaluate)

    bench = bench_subparsers.add_parser(
        "ppo", help="PPO training throughput with and without the safety filter")
    _add_env_arguments(bench, defaults=True, with_filter=False)
    bench.add_argument("--timesteps", type=int, default=8192,
                       help="SB3 timesteps per measured run (default 8192)")
    bench.add_argument("--config", type=Path)
    bench.add_argument("--repeats", type=int, default=1,
                       help="rounds of the runs, alternating their order; medians, and the "
                            "shares as the median of each round's own (default 1)")
    options.add_parallel_options(bench, what="env copies (Ray actors) of an extra filtered row")
    _add_output_arguments(bench)
    bench.set_defaults(func=_bench)


def _add_env_arguments(parser: argparse.ArgumentParser, defaults: bool,
                       with_filter: bool = True) -> None:
    parser.add_argument("--model", choices=options.MODELS, default="unicycle" if defaults else None)
    parser.add_argument("--agents", type=int, default=4 if defaults else None)
    parser.add_argument("--scenario", choices=options.SCENARIOS,
                        default="random" if defaults else None)
    options.add_env_option(parser)
    if with_filter:
        parser.add_argument("--filter", action=argparse.BooleanOptionalAction,
                            default=False if defaults else None,
                            help="run the safety filter inside the env")
    options.add_filter_options(parser)


def _add_output_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _run_spec(args: argparse.Namespace, base: Any) -> Any:
    """``base`` (a :class:`agents.run.RunSpec`) with every env and filter option given on the
    command line. ``--filter`` adds the filter (``--no-filter`` removes it); filter options
    apply to the base's filter, or to the defaults."""
    given = {k: v for k, v in (("model", args.model), ("n_agents", args.agents),
                               ("scenario", args.scenario)) if v is not None}
    spec = replace(base, **given, env_options={**base.env_options, **options.env_options(args)})
    filtered = getattr(args, "filter", None)
    config = spec.filter
    if filtered is False:
        config = None
    elif filtered or options.filter_options_given(args) or spec.policy == "mpc_only":
        config = options.filter_config(args, config)
    return replace(spec, filter=config)


def _train(args: argparse.Namespace) -> int:
    from agents.run import RunSpec
    from train.config import load_config
    from train.training import TrainOptions, train

    overrides = {k: v for k, v in (("n_copies", args.copies), ("subprocess", args.subprocess))
                 if v is not None}
    run = TrainOptions(env=_run_spec(args, RunSpec()), timesteps=args.timesteps,
                       seed=args.seed, out=args.out, config=load_config(args.config, **overrides),
                       resume=args.resume, progress=not args.no_progress, force=args.force,
                       workers=args.workers, ray_address=args.ray_address)
    from train.ray_vec_env import ActorLost

    try:
        summary = train(run)
    except ActorLost as error:  # not bad input: a worker died mid-run
        print(f"pcc: {error}", file=sys.stderr)
        return 1
    if args.json:
        options.print_json(summary)
    else:
        final = summary["final_rollout"]
        if summary["imitation"]:
            record = summary["imitation"]
            lost = sum(r.get("lost_episodes", 0) for r in record["rounds"])
            print(f"imitation: {len(record['rounds'])} DAgger rounds, {record['samples']} "
                  f"expert-labelled robot-steps in {record['wall_time_s']:.0f} s"
                  + (f" ({lost} episodes lost with their workers)" if lost else ""))
        print(f"{summary['timesteps']} timesteps in {summary['wall_time_s']:.0f} s "
              f"(filter {'on' if run.env.filtered else 'off'}): "
              f"{summary['env_steps_per_s']:.0f} env-steps/s, "
              f"{summary['agent_steps_per_s']:.0f} agent-steps/s")
        if final:
            print(f"last rollout: goal rate {final['goal_rate']:.2f}, collision rate "
                  f"{final['collision_rate']:.2f} over {final['agent_episodes']} agent episodes")
        print(f"total wall time {summary['total_wall_time_s']:.0f} s; "
              f"wrote {Path(args.out) / 'model.zip'}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from experiments.evaluation import evaluate, plot_comparison

    base, source = _evaluation_base(args.policy)
    if args.keep_right is not None:
        base = replace(base, keep_right=args.keep_right)
    spec = _run_spec(args, base)
    trained_filter = source is not None and spec.filter is not None and spec.filter == base.filter
    if trained_filter:
        print(f"evaluating with the filter of {source} (--no-filter: without)", file=sys.stderr)
    with options.executor(args) as executor:
        result = evaluate(spec, args.episodes, seed=args.seed, compare=args.compare,
                          progress=not args.no_progress, executor=executor)
    result["filter_from"] = str(source) if trained_filter else None
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(options.dumps(result, indent=2))
        if args.compare:
            plot_comparison(result["comparison"], args.out.with_suffix(".png"))
    if args.json:
        options.print_json(result)
    else:
        _print_table(result.get("comparison", [{"label": args.policy, **result}]))
        if result["filter_from"]:
            print(f"filter: {spec.filter.to_dict()} (from {source})")
    return 0


def _evaluation_base(policy: str) -> tuple[Any, Path | None]:
    """The run spec ``policy`` is evaluated in by default: the env and filter of its
    ``training.json`` for a PPO run (and the path), else the defaults (and ``None``)."""
    from agents.run import BASELINES, RunSpec

    if policy in BASELINES:
        return RunSpec(policy=policy), None
    from agents.ppo import resolve_model_path

    record = resolve_model_path(policy).parent / "training.json"
    if not record.exists():
        return RunSpec(policy=policy), None
    trained = RunSpec.from_dict(json.loads(record.read_text())["env"])
    return replace(trained, policy=policy, keep_right=0.0, risk_samples=0), record


def _bench(args: argparse.Namespace) -> int:
    from agents.run import RunSpec
    from train.config import load_config
    from train.training import TrainOptions, train

    options.positive("--repeats", args.repeats)
    config = load_config(args.config)
    runs = [("no_filter", False, 1, None), ("filter", True, 1, None)]
    if args.workers > 1 or args.ray_address is not None:
        runs.append(("filter_ray", True, args.workers, args.ray_address))
    rounds: list[dict[str, dict[str, Any]]] = []
    keys = ("timesteps", "wall_time_s", "env_steps_per_s", "agent_steps_per_s")
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):  # odd rounds in reverse order: the machine drifts
            measured = {}
            for name, filtered, workers, address in runs if r % 2 == 0 else runs[::-1]:
                spec = _run_spec(args, RunSpec())
                spec = replace(spec, filter=options.filter_config(args) if filtered else None)
                summary = train(TrainOptions(env=spec, timesteps=args.timesteps, seed=0,
                                             out=Path(tmp) / f"{name}_{r}", config=config,
                                             progress=not args.no_progress, workers=workers,
                                             ray_address=address))
                measured[name] = {k: summary[k] for k in keys}
            rounds.append(measured)
    rows: dict[str, Any] = {name: {k: rounds[0][name][k] if k == "timesteps" else
                                   statistics.median(m[name][k] for m in rounds)
                                   for k in keys} for name, *_ in runs}
    shares = {"filtered_share": [m["filter"]["agent_steps_per_s"]
                                 / m["no_filter"]["agent_steps_per_s"] for m in rounds]}
    if "filter_ray" in rows:
        rows["filter_ray"]["workers"] = args.workers
        shares["ray_speedup"] = [m["filter_ray"]["env_steps_per_s"]
                                 / m["filter"]["env_steps_per_s"] for m in rounds]
        shares["filtered_ray_share"] = [m["filter_ray"]["agent_steps_per_s"]
                                        / m["no_filter"]["agent_steps_per_s"] for m in rounds]
    for name, values in shares.items():
        rows[name] = statistics.median(values)
        if args.repeats > 1:
            rows[f"{name}_rounds"] = values
    rows["slowdown"] = 1.0 / rows["filtered_share"]
    rows["repeats"] = args.repeats
    if args.json:
        options.print_json(rows)
    else:
        for name, *_ in runs:
            row = rows[name]
            print(f"{name:>10}: {row['env_steps_per_s']:8.0f} env-steps/s "
                  f"{row['agent_steps_per_s']:8.0f} agent-steps/s ({row['wall_time_s']:.1f} s)")
        print(f"the filter slows training {rows['slowdown']:.1f}x "
              f"({100 * rows['filtered_share']:.0f} % of the unfiltered agent-steps/s)")
        if "filter_ray" in rows:
            print(f"{args.workers} Ray workers: {rows['ray_speedup']:.2f}x the filtered "
                  f"env-steps/s, {100 * rows['filtered_ray_share']:.0f} % of the unfiltered "
                  "agent-steps/s")
    return 0


def _print_table(rows: list[dict[str, Any]]) -> None:
    columns = ("goal_rate", "collision_rate", "mean_episode_length", "intervention_rate",
               "mean_correction_norm")
    print(f"{'configuration':<22}" + "".join(f"{c:>22}" for c in columns))
    for row in rows:
        print(f"{row['label']:<22}" + "".join(f"{row[c]:>22.3f}" for c in columns))
