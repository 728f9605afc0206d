"""``pcc bench mpc [--json]``: solve time of the chance-constrained MPC against plain IPOPT.

Closed-loop swaps with the safety filter (``SafetyFilterWrapper``, ``pcc_bound``, eps = 0.1)
on a ``GoalSeeking(keep_right=0.5)`` nominal policy: 4 unicycles (3 neighbours each, N = 10)
and 6 quadrotors (5 neighbours each, N = 20), ``swap`` scenario, seeded. Every per-robot solve
is timed (``SolveInfo.solve_time``: parameter packing, QP data and QP, the MPC call) and the very
same problem (parameters and warm start, ``SafetyFilter.last_problem``) is solved again right
away by IPOPT on the nonlinear program (exact Hessian, warm-started, default options), so
machine load affects both alike. Per model:

* ``median_ms`` / ``p95_ms`` -- wall time of the filter's MPC solve (default solver: RTI with
  HPIPM); ``cpu_median_ms`` / ``cpu_p95_ms`` -- its process CPU time, which excludes time the
  OS gave to other processes (on a shared machine the wall-time tail is mostly preemption);
* ``ipopt_median_ms`` / ``ipopt_p95_ms`` and ``speedup_vs_ipopt`` (ratio of wall medians);
* ``success_rate`` -- solves with solver success and zero slack (no fallback);
* ``turned_away_rate`` -- solves whose plan the unicycle turn-away recovery replaced;
* ``input_gap_median`` / ``input_gap_p95`` -- ``|u_0(RTI) - u_0(IPOPT)|_inf`` in action units
  (the env's ``[-1, 1]`` box) over solves where both succeed and the QP's plan was applied
  (not turned away): what one RTI step gives away;
* ``filter_median_ms`` / ``filter_p95_ms`` -- the whole ``certify_action`` (covariance
  propagation and constraint coefficients included);
* episode outcome (steps, goals reached, collisions).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

_CASES = (("unicycle", 4), ("quadrotor", 6))
_TARGETS = {"unicycle": 1.5, "quadrotor": 3.0}  # ms, median


def register(subparsers: argparse._SubParsersAction, bench_subparsers) -> None:
    parser = bench_subparsers.add_parser(
        "mpc",
        help="MPC solve time per robot per step (4-unicycle, 6-quadrotor swaps) vs IPOPT",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    parser.add_argument("--episodes", type=int, default=1, help="swaps per model (default 1)")
    parser.add_argument(
        "--solver", default="hpipm", help="filter solver (safety_filter.mpc.SOLVERS)"
    )
    parser.add_argument(
        "--models", nargs="+", default=[m for m, _ in _CASES], help="unicycle and/or quadrotor"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    report = {
        model: _bench(model, n_agents, args.solver, args.seed, args.episodes)
        for model, n_agents in _CASES
        if model in args.models
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(
        f"{'model':<10} {'median':>7} {'p95':>7} {'cpu p95':>8} {'IPOPT':>8} {'speedup':>8} "
        f"{'success':>8} {'filter':>7} {'solves':>7}"
    )
    for model, row in report.items():
        print(
            f"{model:<10} {row['median_ms']:>7.2f} {row['p95_ms']:>7.2f} "
            f"{row['cpu_p95_ms']:>8.2f} {row['ipopt_median_ms']:>8.2f} "
            f"{row['speedup_vs_ipopt']:>7.1f}x {row['success_rate']:>8.3f} "
            f"{row['filter_median_ms']:>7.2f} {row['solves']:>7}"
        )
    print("(ms per robot per step; filter = the whole certify_action, median)")
    return 0


def _bench(model: str, n_agents: int, solver: str, seed: int, episodes: int) -> dict[str, Any]:
    import numpy as np
    from tqdm import tqdm

    import pcc_envs
    from agents.goal_seeking import GoalSeeking
    from safety_filter.mpc import ChanceConstrainedMPC
    from safety_filter.wrappers import SafetyFilterWrapper

    env = SafetyFilterWrapper(
        pcc_envs.parallel_env(model=model, n_agents=n_agents, scenario="swap"), solver=solver
    )
    policy = GoalSeeking(keep_right=0.5)
    ipopt: ChanceConstrainedMPC | None = None
    times, cpu, totals, ipopt_times, ok, ipopt_ok, gaps, turned = ([] for _ in range(8))
    steps = reached = collided = 0
    progress = tqdm(desc=f"bench mpc {model}", unit="step", leave=False)
    for episode in range(episodes):
        observations, _ = env.reset(seed=seed + episode)
        while env.agents:
            observations, _, _, _, infos = env.step(policy.act(observations, env))
            steps += 1
            progress.update()
            for agent, info in infos.items():
                report = info["filter"]
                times.append(report["solve_time"])
                cpu.append(report["solve_cpu_time"])
                totals.append(report["total_time"])
                ok.append(report["status"] == "ok")
                safety_filter = env.filters[agent]
                if ipopt is None:
                    rti = safety_filter.mpc
                    ipopt = ChanceConstrainedMPC(
                        rti.model, rti.horizon, rti.max_neighbours, "ipopt"
                    )
                solution = ipopt.solve(safety_filter.last_problem)
                ipopt_times.append(solution.solve_time)
                ipopt_ok.append(
                    solution.success
                    and solution.slacks.max()
                    <= safety_filter.margin + safety_filter.slack_tolerance
                )
                turned.append(bool(report["turned_away"]))
                if ok[-1] and ipopt_ok[-1] and not turned[-1]:  # the QP's own first input
                    span = ipopt.model.u_high - ipopt.model.u_low
                    gap = 2 * (report["plan_inputs"][0] - solution.inputs[0]) / span
                    gaps.append(float(np.abs(gap).max()))
                reached += bool(info["goal_reached"])
                collided += bool(info["collided"])
    progress.close()
    ms = 1e3 * np.array(times)
    cpu_ms = 1e3 * np.array(cpu)
    ipopt_ms = 1e3 * np.array(ipopt_times)
    filter_ms = 1e3 * np.array(totals)
    return {
        "solver": solver,
        "n_agents": n_agents,
        "neighbours": n_agents - 1,
        "horizon": env.filters[env.possible_agents[0]].horizon,
        "solves": len(times),
        "median_ms": float(np.median(ms)),
        "p95_ms": float(np.percentile(ms, 95)),
        "cpu_median_ms": float(np.median(cpu_ms)),
        "cpu_p95_ms": float(np.percentile(cpu_ms, 95)),
        "ipopt_median_ms": float(np.median(ipopt_ms)),
        "ipopt_p95_ms": float(np.percentile(ipopt_ms, 95)),
        "speedup_vs_ipopt": float(np.median(ipopt_ms) / np.median(ms)),
        "success_rate": float(np.mean(ok)),
        "ipopt_success_rate": float(np.mean(ipopt_ok)),
        "turned_away_rate": float(np.mean(turned)),
        "input_gap_median": float(np.median(gaps)),
        "input_gap_p95": float(np.percentile(gaps, 95)),
        "filter_median_ms": float(np.median(filter_ms)),
        "filter_p95_ms": float(np.percentile(filter_ms, 95)),
        "target_median_ms": _TARGETS[model],
        "episodes": episodes,
        "steps": steps,
        "goals_reached": reached,
        "collisions": collided,
    }
