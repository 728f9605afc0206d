"""``pcc bench filter [--json] [--plot FILE]``: the whole safety-filter call per robot-step.

Closed-loop swaps (``swap`` scenario, seeded) with a ``GoalSeeking(keep_right=0.5)`` nominal
through :class:`safety_filter.wrappers.SafetyFilterWrapper` at the filter defaults. For every
robot-step it reads the filter's own timings: the whole certification (belief checks,
covariance propagation, constraint coefficients, the MPC call, fallback, risk charge and
report; for robots certified together, :func:`safety_filter.filter.certify_together`, an
even share of the calls they share) and the MPC solves inside it (QP data and QP; the first
solve and every RTI refinement, ``SolveInfo.solves_time``). Per setup
(``unicycle-4-swap``, ``quadrotor-6-swap``, ``unicycle-16-swap``, ``quadrotor-10-swap``):

* ``whole_median_ms`` / ``whole_p95_ms`` -- the whole call; ``qp_median_ms`` -- its solves;
* ``outside_qp_share`` -- ``1 - sum(solves) / sum(whole)``: the share of the call spent outside
  the MPC solves;
* ``refined_share`` / ``fallback_share`` -- robot-steps that solved at least one RTI
  refinement / that fell back (the slow tail: each refinement is another solve with its
  covariances and coefficients); ``whole_p95_ms_plain`` -- the whole call's p95 over the other
  robot-steps;
* the baseline in the same process: ``env_step_ms_per_agent``, the bare env's step per agent
  (same setup, same nominal, no filter), and ``filter_over_env``, the ratio of the two medians.

Beside the rows, ``blasfeo`` says which BLASFEO HPIPM ran on (``"casadi"`` or the library of
``PCC_BLASFEO``, :mod:`safety_filter.blasfeo`).

``--plot FILE`` adds the scaling sweep (per-robot whole-call median against the number of
neighbours: 2-16 unicycles, 2-10 quadrotors) and draws it.

``--risk`` adds the episode-risk accounting of every robot-step of the 4-unicycle and
6-quadrotor swaps (:func:`safety_filter.risk.step_risk` at the EKF prediction of the executed
step, as the filter charges it), recorded in the swap and replayed, interleaved, beside the
baseline: the same value computed by evaluating the exact probability and ``pcc_bound`` for
every pair whose half-space bound is not negligible (the accounting before it skipped what a
bound decides): CPU microseconds per call, their ratio and the largest difference.

``--lockstep K`` adds, for the 4-unicycle and 6-quadrotor swaps, ``K`` swaps (seeds
``seed..seed+K-1``) run one after the other and the same ``K`` swaps stepped together
(:func:`safety_filter.lockstep.step_together`, all their robots certified in one call per
round; the same plans), twice each in the order together, alone, alone, together: the whole
call's median per robot-step alone and together,
their QP medians, the outside-the-QP shares and the ratio ``together / alone``.
``--propagation`` adds the covariance propagation of every filter solve of the 4-unicycle and
6-quadrotor swaps (:func:`pcc_envs.ekf.propagate_covariance`: the Riccati recursion over the
horizon with the expected measurements, one CasADi function), recorded in the swap and
replayed, interleaved, beside the baseline: the same recursion in numpy, one predict and one
Joseph update per horizon step (what the filter ran before): CPU microseconds per call, their
ratio and the largest difference relative to the largest covariance entry.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from pcc.options import output_file

SETUPS = (("unicycle", 4), ("quadrotor", 6), ("unicycle", 16), ("quadrotor", 10))
SCALING = {"unicycle": (2, 4, 8, 12, 16), "quadrotor": (2, 4, 6, 8, 10)}


def register(subparsers: argparse._SubParsersAction, bench_subparsers) -> None:
    """Add ``filter`` to ``pcc bench``."""
    parser = bench_subparsers.add_parser(
        "filter", help="the whole certify_action per robot-step in the swaps, QP beside it",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    parser.add_argument("--max-steps", type=int, default=150,
                        help="steps per swap (default 150 = 15 s)")
    parser.add_argument("--plot", type=output_file, metavar="FILE",
                        help="also run the scaling sweep, write a PNG")
    parser.add_argument("--risk", action="store_true",
                        help="also time the risk accounting against its baseline")
    parser.add_argument("--lockstep", type=int, default=0, metavar="K",
                        help="also time K swaps stepped together against the same K alone")
    parser.add_argument("--propagation", action="store_true",
                        help="also time the covariance propagation against its baseline")
    parser.set_defaults(func=run)


def _timings(info: dict[str, Any]) -> tuple[float, float]:
    """(whole call, its MPC solves) in seconds from one agent's step info."""
    timing = info["filter_timing"]
    return float(timing["total_time"]), float(timing["solves_time"])


def _episode(model: str, n_agents: int, seed: int, max_steps: int,
             filtered: bool) -> tuple[list[tuple[float, float, bool, bool]], float, int]:
    """Per robot-step (whole, solves) times (s) with (refined, fell back), env wall time (s)
    and agent-steps of one swap."""
    import pcc_envs
    from agents.goal_seeking import GoalSeeking
    from safety_filter.wrappers import SafetyFilterWrapper

    env = pcc_envs.parallel_env(model=model, n_agents=n_agents, scenario="swap",
                                max_steps=max_steps)
    if filtered:
        env = SafetyFilterWrapper(env, timings=True)
    policy = GoalSeeking(keep_right=0.5)
    observations, _ = env.reset(seed=seed)
    steps, env_time, agent_steps = [], 0.0, 0
    while env.agents:
        actions = policy.act(observations, env)
        start = time.perf_counter()
        observations, _, _, _, infos = env.step(actions)
        env_time += time.perf_counter() - start
        agent_steps += len(actions)
        if filtered:
            steps += [(*_timings(info), info["filter"]["refinements"] > 0,
                       info["filter"]["fallback"]) for info in infos.values()]
    return steps, env_time, agent_steps


def _together(model: str, n_agents: int, seeds: list[int], max_steps: int
              ) -> list[tuple[float, float]]:
    """Per robot-step (whole, solves) times (s) of the swaps of ``seeds`` stepped together."""
    import pcc_envs
    from agents.goal_seeking import GoalSeeking
    from safety_filter.lockstep import step_together
    from safety_filter.wrappers import SafetyFilterWrapper

    envs = [SafetyFilterWrapper(pcc_envs.parallel_env(model=model, n_agents=n_agents,
                                                      scenario="swap", max_steps=max_steps),
                                timings=True) for _ in seeds]
    observations = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds, strict=True)]
    policy, steps = GoalSeeking(keep_right=0.5), []
    while running := [k for k, env in enumerate(envs) if env.agents]:
        results = step_together([envs[k] for k in running],
                                [policy.act(observations[k], envs[k]) for k in running])
        for k, result in zip(running, results, strict=True):
            observations[k] = result[0]
            steps += [_timings(info) for info in result[4].values()]
    return steps


def lockstep_setup(model: str, n_agents: int, swaps: int, seed: int = 0,
                   max_steps: int = 60) -> dict[str, Any]:
    """One row of ``--lockstep``: ``swaps`` swaps alone and stepped together, twice each (in
    the order together, alone, alone, together)."""
    import numpy as np

    seeds = list(range(seed, seed + swaps))
    together: list[tuple[float, float]] = []
    alone: list[tuple[float, float]] = []
    for first in ("together", "alone"):  # twice each, in both orders (the machine drifts)
        for kind in (first, "alone" if first == "together" else "together"):
            if kind == "together":
                together += _together(model, n_agents, seeds, max_steps)
            else:
                alone += [step[:2] for k in seeds
                          for step in _episode(model, n_agents, k, max_steps, filtered=True)[0]]
    row: dict[str, Any] = {"setup": f"{model}-{n_agents}-swap", "model": model,
                           "robots": n_agents, "swaps": swaps,
                           "robot_steps": len(together) // 2}
    for name, steps in (("alone", alone), ("together", together)):
        whole, solves = (1e3 * np.array([step[k] for step in steps]) for k in (0, 1))
        row[f"{name}_whole_median_ms"] = float(np.median(whole))
        row[f"{name}_qp_median_ms"] = float(np.median(solves))
        row[f"{name}_outside_qp_share"] = float(1.0 - solves.sum() / whole.sum())
    row["together_over_alone"] = row["together_whole_median_ms"] / row["alone_whole_median_ms"]
    return row


def bench_setup(model: str, n_agents: int, seed: int = 0, max_steps: int = 150) -> dict[str, Any]:
    """One row of ``pcc bench filter --json``."""
    import numpy as np

    steps, _, _ = _episode(model, n_agents, seed, max_steps, filtered=True)
    _, env_time, agent_steps = _episode(model, n_agents, seed, max_steps, filtered=False)
    whole_ms, solve_ms = (1e3 * np.array([step[k] for step in steps]) for k in (0, 1))
    refined, fell_back = (np.array([step[k] for step in steps], dtype=bool) for k in (2, 3))
    plain = whole_ms[~(refined | fell_back)]
    env_ms = 1e3 * env_time / max(agent_steps, 1)
    return {
        "setup": f"{model}-{n_agents}-swap", "model": model, "robots": n_agents,
        "neighbours": n_agents - 1, "robot_steps": len(steps),
        "whole_median_ms": float(np.median(whole_ms)),
        "whole_p95_ms": float(np.percentile(whole_ms, 95)),
        "qp_median_ms": float(np.median(solve_ms)),
        "qp_p95_ms": float(np.percentile(solve_ms, 95)),
        "outside_qp_share": float(1.0 - solve_ms.sum() / whole_ms.sum()),
        "refined_share": float(refined.mean()),
        "fallback_share": float(fell_back.mean()),
        "whole_p95_ms_plain": float(np.percentile(plain, 95)) if len(plain) else None,
        "env_step_ms_per_agent": float(env_ms),
        "filter_over_env": float(np.median(whole_ms) / env_ms),
    }


def _risk_inputs(model: str, n_agents: int, seed: int, max_steps: int) -> list[tuple]:
    """``step_risk`` arguments of every robot-step of one filtered swap (the filter's own
    charge: the belief predicted under the safe input, the neighbours at index 1)."""
    import numpy as np

    import pcc_envs
    from agents.goal_seeking import GoalSeeking
    from safety_filter.wrappers import SafetyFilterWrapper

    env = SafetyFilterWrapper(pcc_envs.parallel_env(model=model, n_agents=n_agents,
                                                    scenario="swap", max_steps=max_steps))
    base, policy = env.unwrapped, GoalSeeking(keep_right=0.5)
    observations, _ = env.reset(seed=seed)
    d, inputs = base.model.position_dim, []
    while env.agents:
        before = {agent: (base.belief(agent), base.neighbour_predictions(
            agent, env.filters[agent].horizon)) for agent in env.agents}
        observations, _, _, _, infos = env.step(policy.act(observations, env))
        for agent, (belief, neighbours) in before.items():
            if agent not in infos or not neighbours:
                continue
            u_safe = infos[agent]["filter"]["plan_inputs"][0]
            mean, jac = base.model.step_with_jacobian_batch(belief.mean[None], u_safe[None])
            cov = jac[0] @ belief.cov @ jac[0].T + env.filters[agent].process_cov
            cov = 0.5 * (cov + cov.T)
            inputs.append((mean[0, :d], cov[:d, :d], np.array([b.means[1] for b in neighbours]),
                           np.array([b.covs[1] for b in neighbours]), base.robot_radius,
                           np.array([b.radius for b in neighbours])))
    return inputs


def _baseline_step_risk(robot_mean, robot_cov, means, covs, robot_radius, radii):
    """The accounting the baseline did: exact and ``pcc_bound`` of every pair whose
    half-space bound exceeds 1e-9 (one validated call each), least of the three bounds."""
    import numpy as np

    from safety_filter.probability import collision_probability
    from safety_filter.risk import EXACT_TOLERANCE, halfspace_tail

    bound = halfspace_tail(robot_mean - means, robot_cov + covs, robot_radius + radii)
    close = bound > 1e-9
    if close.any():
        pairs = (np.broadcast_to(robot_mean, means.shape)[close],
                 np.broadcast_to(robot_cov, covs.shape)[close], means[close], covs[close],
                 robot_radius, radii[close])
        exact = np.atleast_1d(collision_probability(*pairs, method="exact"))
        pcc = np.atleast_1d(collision_probability(*pairs, method="pcc_bound"))
        bound[close] = np.minimum(np.minimum(bound[close], pcc), exact + EXACT_TOLERANCE)
    return bound


def _interleaved_cpu_us(functions: tuple, inputs: list[tuple], repeats: int) -> list[float]:
    """CPU microseconds per call of each function over the recorded ``inputs``, the functions
    taking turns ``repeats`` times (so that machine load affects them alike)."""
    times = [0.0] * len(functions)
    for _ in range(repeats):
        for i, function in enumerate(functions):
            start = time.process_time()
            for arguments in inputs:
                function(*arguments)
            times[i] += time.process_time() - start
    return [1e6 * t / (repeats * len(inputs)) for t in times]


def risk_accounting(model: str, n_agents: int, seed: int = 0, max_steps: int = 60,
                    repeats: int = 3) -> dict[str, Any]:
    """Risk accounting per robot-step, ours beside the baseline (CPU time, interleaved)."""
    import numpy as np

    from safety_filter.risk import step_risk

    inputs = _risk_inputs(model, n_agents, seed, max_steps)
    ours, baseline = _interleaved_cpu_us((step_risk, _baseline_step_risk), inputs, repeats)
    diff = max(float(np.abs(step_risk(*a) - _baseline_step_risk(*a)).max()) for a in inputs)
    return {"setup": f"{model}-{n_agents}-swap", "calls": len(inputs), "ours_cpu_us": ours,
            "baseline_cpu_us": baseline, "speedup": baseline / ours, "max_abs_diff": diff}


def _propagation_inputs(model: str, n_agents: int, seed: int, max_steps: int) -> list[tuple]:
    """``propagate_covariance`` arguments of every filter solve of one swap, one per robot
    (recorded by wrapping the filter's reference to ``propagate_covariances``, which it calls
    for several robots at once, for the episode)."""
    import pcc_envs
    import safety_filter.filter as module
    from agents.goal_seeking import GoalSeeking
    from safety_filter.wrappers import SafetyFilterWrapper

    recorded, original = [], module.propagate_covariances

    def record(covs, jacobians, process_covs, measurement=None, template=None):
        for r in range(len(covs)):
            recorded.append((covs[r].copy(), jacobians[r].copy(), process_covs[r].copy(),
                             None if measurement is None else (measurement[0],
                                                               measurement[1][r].copy()),
                             template))
        return original(covs, jacobians, process_covs, measurement, template)

    env = SafetyFilterWrapper(pcc_envs.parallel_env(model=model, n_agents=n_agents,
                                                    scenario="swap", max_steps=max_steps))
    policy = GoalSeeking(keep_right=0.5)
    observations, _ = env.reset(seed=seed)
    module.propagate_covariances = record
    try:
        while env.agents:
            observations, *_ = env.step(policy.act(observations, env))
    finally:
        module.propagate_covariances = original
    return recorded


def _baseline_propagation(cov, jacobians, process_cov, measurement, template=None):
    """The recursion in numpy, one predict and (from step 1 on) one Joseph update per step."""
    import numpy as np

    from pcc_envs.ekf import joseph_update

    covs = np.empty((len(jacobians) + 1,) + cov.shape)
    covs[0] = prior = cov
    measured = None if measurement is None else np.asarray(measurement[0])
    for k, a in enumerate(jacobians):
        if measured is not None and k > 0:
            prior = joseph_update(prior, measured, measurement[1])[1]
        following = a @ prior @ a.T + process_cov
        prior = covs[k + 1] = 0.5 * (following + following.T)
    return covs


def propagation(model: str, n_agents: int, seed: int = 0, max_steps: int = 60,
                repeats: int = 3) -> dict[str, Any]:
    """Covariance propagation per filter solve, ours beside the baseline (CPU, interleaved)."""
    import numpy as np

    from pcc_envs.ekf import propagate_covariance

    inputs = _propagation_inputs(model, n_agents, seed, max_steps)
    ours, baseline = _interleaved_cpu_us((propagate_covariance, _baseline_propagation), inputs,
                                         repeats)
    diff = max(float(np.abs(propagate_covariance(*a) - _baseline_propagation(*a)).max()
                     / np.abs(_baseline_propagation(*a)).max()) for a in inputs)
    return {"setup": f"{model}-{n_agents}-swap", "calls": len(inputs), "ours_cpu_us": ours,
            "baseline_cpu_us": baseline, "speedup": baseline / ours, "max_rel_diff": diff}


def scaling(seed: int = 0, max_steps: int = 60) -> list[dict[str, Any]]:
    """Per-robot whole-call median against the neighbour count, both models."""
    import numpy as np

    rows = []
    for model, counts in SCALING.items():
        for n in counts:
            steps, _, _ = _episode(model, n, seed, max_steps, filtered=True)
            rows.append({"model": model, "robots": n, "neighbours": n - 1,
                         "whole_median_ms": float(1e3 * np.median([s[0] for s in steps])),
                         "qp_median_ms": float(1e3 * np.median([s[1] for s in steps]))})
    return rows


def plot_scaling(rows: list[dict[str, Any]], path: str) -> None:
    """Per-robot filter time against neighbours, one line per model (PNG)."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(5.5, 3.5), layout="constrained")
    axes = figure.subplots()
    for model in SCALING:
        mine = [r for r in rows if r["model"] == model]
        axes.plot([r["neighbours"] for r in mine], [r["whole_median_ms"] for r in mine], "o-",
                  label=f"{model}: whole call")
        axes.plot([r["neighbours"] for r in mine], [r["qp_median_ms"] for r in mine], "x--",
                  label=f"{model}: MPC solve")
    axes.set_xlabel("neighbours per robot")
    axes.set_ylabel("median per robot-step (ms)")
    axes.legend(fontsize=8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)


def run(args: argparse.Namespace) -> int:
    import sys

    from safety_filter import blasfeo

    if args.max_steps < 1:
        raise ValueError(f"--max-steps must be a positive integer, got {args.max_steps}")
    if args.lockstep < 0 or args.lockstep == 1:
        raise ValueError(f"--lockstep must be 0 (off) or at least 2 swaps, got {args.lockstep}")
    rows = []
    for model, n in SETUPS:
        print(f"bench filter: {model}-{n}-swap", file=sys.stderr)
        rows.append(bench_setup(model, n, args.seed, args.max_steps))
    result: dict[str, Any] = {"rows": rows, "blasfeo": blasfeo.in_use()}
    if args.plot:
        result["scaling"] = scaling(args.seed)
        plot_scaling(result["scaling"], args.plot)
    if args.risk:
        result["risk"] = [risk_accounting(model, n, args.seed, min(args.max_steps, 60))
                          for model, n in SETUPS[:2]]
    if args.propagation:
        result["propagation"] = [propagation(model, n, args.seed, min(args.max_steps, 60))
                                 for model, n in SETUPS[:2]]
    if args.lockstep:
        result["lockstep"] = [lockstep_setup(model, n, args.lockstep, args.seed,
                                             min(args.max_steps, 60)) for model, n in SETUPS[:2]]
    if args.json:
        print(json.dumps(result, indent=2, allow_nan=False))
        return 0
    print(f"{'setup':<18} {'whole':>7} {'p95':>7} {'QP':>7} {'outside':>8} {'env/agent':>10} "
          f"{'filter/env':>10}")
    for row in rows:
        print(f"{row['setup']:<18} {row['whole_median_ms']:>7.2f} {row['whole_p95_ms']:>7.2f} "
              f"{row['qp_median_ms']:>7.2f} {row['outside_qp_share']:>8.0%} "
              f"{row['env_step_ms_per_agent']:>10.3f} {row['filter_over_env']:>9.1f}x")
    print("(ms per robot-step, medians; outside = share of the call outside the MPC solve)")
    for row in result.get("risk", []):
        print(f"risk accounting {row['setup']}: {row['ours_cpu_us']:.0f} us per robot-step "
              f"against the baseline's {row['baseline_cpu_us']:.0f} us "
              f"({row['speedup']:.1f}x, CPU; largest difference {row['max_abs_diff']:.1g})")
    for row in result.get("lockstep", []):
        print(f"{row['swaps']} x {row['setup']} stepped together: "
              f"{row['together_whole_median_ms']:.2f} ms per robot-step against "
              f"{row['alone_whole_median_ms']:.2f} ms alone ({row['together_over_alone']:.2f}x; "
              f"outside the QP {row['together_outside_qp_share']:.0%} against "
              f"{row['alone_outside_qp_share']:.0%})")
    for row in result.get("propagation", []):
        print(f"covariance propagation {row['setup']}: {row['ours_cpu_us']:.0f} us per solve "
              f"against the numpy baseline's {row['baseline_cpu_us']:.0f} us "
              f"({row['speedup']:.1f}x, CPU; largest relative difference "
              f"{row['max_rel_diff']:.1g})")
    return 0
