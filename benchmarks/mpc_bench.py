"""``pcc bench mpc [--json]``: solve time of the chance-constrained MPC against plain IPOPT.

Closed-loop swaps with the safety filter (``SafetyFilterWrapper``, by default ``pcc_bound``,
eps = 0.1; every filter option can be set) on a ``GoalSeeking(keep_right=0.5)`` nominal policy:
4 unicycles (3 neighbours each, N = 10) and 6 quadrotors (5 neighbours each, N = 20),
``swap`` scenario, seeded. Every per-robot solve is timed (``SolveInfo.solve_time``: parameter
packing, QP data and QP, the MPC call) and the very same problem (parameters and warm start,
``SafetyFilter.last_problem``) is solved again right away by IPOPT on the nonlinear program
(exact Hessian, warm-started, default options), so machine load affects both alike. Per model:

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
* episode outcome (steps, goals reached, collisions);
* ``paper_mpc_ms_mean`` -- the paper's mean MPC time for the robot type (its ACADO-generated
  MPC on an Intel i7-6500U, ``experiments.paper.HARDWARE``; a mean, beside our median);
* ``blasfeo`` -- which BLASFEO HPIPM ran on (``"casadi"``, the generic build CasADi ships, or
  the library of ``PCC_BLASFEO``, :mod:`safety_filter.blasfeo`; ``null`` for other solvers).
  One process holds one BLASFEO, so comparing the two takes two runs, alternated.
"""

from __future__ import annotations

import argparse
from typing import Any

from pcc import options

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
    options.add_filter_options(parser)
    parser.add_argument(
        "--models", nargs="+", default=[m for m, _ in _CASES], help="unicycle and/or quadrotor"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = options.filter_config(args)
    report = {
        model: _bench(model, n_agents, config, args.seed, args.episodes, not args.no_progress)
        for model, n_agents in _CASES
        if model in args.models
    }
    if args.json:
        options.print_json(report)
        return 0
    print(
        f"{'model':<10} {'median':>7} {'p95':>7} {'cpu p95':>8} {'IPOPT':>8} {'speedup':>8} "
        f"{'success':>8} {'filter':>7} {'paper':>7} {'solves':>7}"
    )
    for model, row in report.items():
        print(
            f"{model:<10} {row['median_ms']:>7.2f} {row['p95_ms']:>7.2f} "
            f"{row['cpu_p95_ms']:>8.2f} {row['ipopt_median_ms']:>8.2f} "
            f"{row['speedup_vs_ipopt']:>7.1f}x {row['success_rate']:>8.3f} "
            f"{row['filter_median_ms']:>7.2f} {row['paper_mpc_ms_mean']:>7.2f} {row['solves']:>7}"
        )
    print("(ms per robot per step; filter = the whole certify_action, median; paper = its mean "
          "MPC time, ACADO on an i7-6500U)")
    return 0


def _bench(model: str, n_agents: int, config: Any, seed: int, episodes: int,
           progress: bool = True) -> dict[str, Any]:
    import numpy as np
    from tqdm import tqdm

    from agents.episode import run_episode
    from agents.run import RunSpec
    from experiments import paper
    from safety_filter import blasfeo

    spec = RunSpec(model=model, n_agents=n_agents, scenario="swap", filter=config,
                   keep_right=0.5)
    env, policy = spec.make_env(), spec.make_policy()
    bar = tqdm(desc=f"bench mpc {model}", unit="step", leave=False, disable=not progress)
    compare = _IpoptComparison(bar)
    records = []
    try:
        for episode in range(episodes):
            records.append(run_episode(spec, seed + episode, env=env, policy=policy,
                                       observer=compare))
    finally:
        bar.close()
        env.close()
    ms = np.array([t for r in records for robot in r.mpc_ms for t in robot])
    cpu_ms = np.array([t for r in records for robot in r.mpc_cpu_ms for t in robot])
    filter_ms = np.array([t for r in records for robot in r.total_ms for t in robot])
    ipopt_ms = 1e3 * np.array(compare.ipopt_times)
    outcomes = [kind for r in records for kind in r.outcome.values()]
    return {
        "solver": config.solver,
        "blasfeo": blasfeo.in_use() if config.solver == "hpipm" else None,
        "n_agents": n_agents,
        "neighbours": n_agents - 1,
        "horizon": env.filters[env.possible_agents[0]].horizon,
        "solves": len(ms),
        "median_ms": float(np.median(ms)),
        "p95_ms": float(np.percentile(ms, 95)),
        "cpu_median_ms": float(np.median(cpu_ms)),
        "cpu_p95_ms": float(np.percentile(cpu_ms, 95)),
        "ipopt_median_ms": float(np.median(ipopt_ms)),
        "ipopt_p95_ms": float(np.percentile(ipopt_ms, 95)),
        "speedup_vs_ipopt": float(np.median(ipopt_ms) / np.median(ms)),
        "success_rate": float(np.mean(compare.ok)),
        "ipopt_success_rate": float(np.mean(compare.ipopt_ok)),
        "turned_away_rate": float(np.mean(compare.turned)),
        "input_gap_median": float(np.median(compare.gaps)),
        "input_gap_p95": float(np.percentile(compare.gaps, 95)),
        "filter_median_ms": float(np.median(filter_ms)),
        "filter_p95_ms": float(np.percentile(filter_ms, 95)),
        "target_median_ms": _TARGETS[model],
        "paper_mpc_ms_mean": (paper.swap(model, n_agents) or {}).get("mpc_ms_mean"),
        "episodes": episodes,
        "steps": sum(r.steps for r in records),
        "goals_reached": outcomes.count("goal"),
        "collisions": outcomes.count("collided"),
    }


class _IpoptComparison:
    """Episode observer: after every step, solve each robot's problem of that step again with
    IPOPT (:meth:`ChanceConstrainedMPC.solve` on ``SafetyFilter.last_problem``)."""

    def __init__(self, bar: Any) -> None:
        self.bar = bar
        self.ipopt: Any = None
        self.ipopt_times: list[float] = []
        self.ok: list[bool] = []
        self.ipopt_ok: list[bool] = []
        self.turned: list[bool] = []
        self.gaps: list[float] = []

    def __call__(self, env: Any, _observations: Any, _actions: Any, _rewards: Any,
                 infos: dict[str, Any]) -> None:
        import numpy as np

        from safety_filter.mpc import ChanceConstrainedMPC

        self.bar.update()
        for agent, info in infos.items():
            report = info["filter"]
            safety_filter = env.filters[agent]
            if self.ipopt is None:
                rti = safety_filter.mpc
                self.ipopt = ChanceConstrainedMPC(rti.model, rti.horizon, rti.max_neighbours,
                                                  "ipopt")
            solution = self.ipopt.solve(safety_filter.last_problem)
            self.ipopt_times.append(solution.solve_time)
            self.ok.append(report["status"] == "ok")
            self.ipopt_ok.append(solution.success and solution.slacks.max()
                                 <= safety_filter.margin + safety_filter.slack_tolerance)
            self.turned.append(bool(report["turned_away"]))
            if self.ok[-1] and self.ipopt_ok[-1] and not self.turned[-1]:  # the QP's own input
                span = self.ipopt.model.u_high - self.ipopt.model.u_low
                gap = 2 * (report["plan_inputs"][0] - solution.inputs[0]) / span
                self.gaps.append(float(np.abs(gap).max()))
