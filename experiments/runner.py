"""The experiments' runs: seeded episodes of a :class:`agents.run.RunSpec` and their metrics.

Who drives the robots (``mode``, :attr:`agents.run.RunSpec.mode`):

* ``"filter"`` -- the library's use: a goal-seeking nominal controller
  (:class:`agents.goal_seeking.GoalSeeking`, aim point ``keep_right`` m to the right) whose every
  action passes through :class:`safety_filter.wrappers.SafetyFilterWrapper`;
* ``"mpc-only"`` -- the paper's set-up: every robot runs the chance-constrained MPC towards its
  goal itself (:class:`agents.mpc_only.MPCOnly`);
* ``"nominal"`` -- the goal-seeking controller unfiltered (the baseline the filter fixes).

:func:`with_mode` sets one on a spec. Episode ``i`` of :func:`run` is reset with ``seed + i`` and
runs through :func:`agents.episode.run_episodes_together` (the records of
:func:`agents.episode.run_episode`, episodes in lockstep; in parallel with an
:class:`experiments.parallel.Executor`). Metrics per episode (ground truth unless said
otherwise; metres, seconds):

* ``success`` -- every robot reached its goal and none collided (true spheres overlapping);
  ``collisions`` -- robots that collided;
* ``min_separation`` -- least true surface gap between two robots, or a robot and an obstacle
  (centre distance minus both radii; < 0 is a collision); ``min_distance`` -- least true
  centre distance (Table 2's ``d``);
* ``path_length`` / ``duration`` per robot -- length of its true trail and time until it was
  done (goal, collision or the step limit; Table 2's ``l`` and ``T``); ``straight_distance``
  and ``final_distance`` -- true distance from its goal at the start and at the end (below
  ``goal_tolerance`` = 0.1 m if it reached it);
* ``mpc_ms`` -- wall time of each MPC solve (``SolveInfo.solve_time``: QP data and QP) per
  robot-step, in milliseconds; ``mpc_cpu_ms`` -- its process CPU time (``solve_cpu_time``,
  insensitive to other processes on a shared machine); ``total_ms`` -- the whole filter call
  (covariance propagation and constraint coefficients too); ``fallbacks`` -- robot-steps that
  used the fallback action;
* with ``risk_samples > 0``, the *per-step collision probability under the beliefs*: for every
  recorded step and every pair (robot-robot, robot-obstacle), ``P(spheres overlap)`` for the
  robots' EKF position beliefs, estimated by Monte Carlo with ``risk_samples`` draws
  (:func:`agents.episode.belief_collision_probability`). That is the quantity the chance
  constraint promises to keep below ``epsilon`` (per neighbour and step), so its peak over an
  encounter is the empirical check of a constraint method.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from agents.episode import LOCKSTEP_EPISODES, EpisodeJob, EpisodeRecord, run_episodes_together
from agents.run import RunSpec
from experiments.parallel import Executor
from pcc_envs.config import check_seed
from pcc_envs.history import EpisodeHistory
from safety_filter.config import FilterConfig

MODES = ("filter", "mpc-only", "nominal")


def with_mode(spec: RunSpec, mode: str) -> RunSpec:
    """``spec`` driven as ``mode`` (:data:`MODES`); ``filter`` and ``mpc-only`` keep the
    spec's filter config (the defaults when it has none), ``nominal`` drops it."""
    if mode not in MODES:
        raise ValueError(f"mode: unknown value {mode!r}; valid: {', '.join(MODES)}")
    if mode == "nominal":
        return replace(spec, policy="goal_seeking", filter=None)
    return replace(spec, policy="goal_seeking" if mode == "filter" else "mpc_only",
                   filter=spec.filter or FilterConfig())


def episode_metrics(record: EpisodeRecord, epsilon: float | None) -> dict[str, Any]:
    """The per-episode metrics of the module docstring (JSON-serialisable)."""
    h = record.history
    distance, gap = _true_distances(h)
    trail = np.linalg.norm(np.diff(h.true_positions, axis=0), axis=2).sum(axis=0)
    collided, reached = h.collided.astype(bool), h.reached.astype(bool)
    solves = [t for robot in record.mpc_ms for t in robot]
    row: dict[str, Any] = {
        "seed": record.seed,
        "success": bool(reached.all() and not collided.any()),
        "collisions": int(collided.sum()),
        "reached": reached.tolist(),
        "collided": collided.tolist(),
        "steps": int(h.steps),
        "min_separation": float(gap.min()),
        "min_distance": float(distance.min()),
        "path_length": trail.tolist(),
        "straight_distance": np.linalg.norm(h.true_positions[0] - h.goals, axis=1).tolist(),
        "final_distance": np.linalg.norm(h.true_positions[-1] - h.goals, axis=1).tolist(),
        "duration": (record.done_step * h.dt).tolist(),
        "mpc_ms_per_robot": [_mean(t) for t in record.mpc_ms],
        "mpc_ms_mean": _mean(solves),
        "mpc_ms_p95": _p95(solves),
        "mpc_cpu_ms_mean": _mean([t for robot in record.mpc_cpu_ms for t in robot]),
        "total_ms_mean": _mean([t for robot in record.total_ms for t in robot]),
        "fallbacks": int(record.fallback.sum()),
    }
    if record.pair_risk is not None:
        row.update(_risk_metrics(record, epsilon))
    return row


def _risk_metrics(record: EpisodeRecord, epsilon: float | None) -> dict[str, Any]:
    peak = record.pair_risk.max(axis=0)
    certified = np.where(record.certified(), record.pair_risk, 0.0).max(axis=0)
    row = {
        "pair_peak_collision_probability": dict(
            zip(record.pair_names, peak.tolist(), strict=True)),
        "pair_peak_certified_collision_probability": dict(
            zip(record.pair_names, certified.tolist(), strict=True)),
        "step_collision_probability_max": float(peak.max(initial=0.0)),
        "certified_step_collision_probability_max": float(certified.max(initial=0.0)),
    }
    if epsilon is not None:
        row["pairs_above_epsilon"] = int((peak > epsilon).sum())
    return row


@dataclass
class ExperimentResult:
    """Aggregated metrics (``summary``, JSON) and the raw episode records (seed order)."""

    summary: dict[str, Any]
    episodes: list[EpisodeRecord]


def run(
    spec: RunSpec,
    runs: int,
    seed: int = 0,
    progress: bool = True,
    label: str | None = None,
    executor: Executor | None = None,
) -> ExperimentResult:
    """Run ``runs`` seeded episodes (``seed + i``) of ``spec`` and aggregate their metrics.

    The summary holds the spec, the per-run metrics (``per_run``) and their aggregates:
    ``success_rate``, ``collisions`` (robots that collided, summed over runs),
    ``collision_rate`` (runs with a collision / runs), ``goal_rate`` (robots that reached /
    robot-runs), ``min_separation`` (least over runs) and ``min_separation_mean``,
    ``min_distance_mean``, ``path_length_mean``, ``duration_mean`` (over robots and runs),
    ``mpc_ms_mean`` and ``mpc_ms_p95`` (over every solve; ``mpc_cpu_ms_mean`` and
    ``mpc_cpu_ms_p95`` the same in CPU time), ``mpc_ms_per_robot`` and
    ``mpc_ms_p95_per_robot`` (per robot over all runs), ``fallback_rate`` (per filtered
    robot-step) and, with ``risk_samples``,
    ``step_collision_probability_max`` (largest over runs, pairs and steps),
    ``peak_collision_probability_mean`` (mean over runs and pairs of each pair's peak) and
    ``pairs_above_epsilon_fraction``; ``runs_lost`` counts episodes a parallel executor lost.
    """
    return run_specs([spec], runs, seed, progress, executor, [label or _label(spec)])[0]


def run_specs(specs: list[RunSpec], runs: int, seed: int = 0, progress: bool = True,
              executor: Executor | None = None,
              labels: list[str] | None = None) -> list[ExperimentResult]:
    """:func:`run` of every spec with the same seeds, all episodes in one parallel map."""
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ValueError(f"runs: must be an integer >= 1, got {runs!r}")
    check_seed(seed)
    executor = executor or Executor(progress=progress)
    items = [(k, seed + i) for k in range(len(specs)) for i in range(runs)]
    start = time.perf_counter()
    desc = labels[0] if labels and len(specs) == 1 else f"{len(specs)} cells"
    mapped = executor.map(functools.partial(_spec_episodes, specs), items, desc,
                          chunk=LOCKSTEP_EPISODES)
    wall = time.perf_counter() - start
    results = []
    for k, spec in enumerate(specs):
        episodes = [r for (j, _), r in zip(mapped.items, mapped.results, strict=True) if j == k]
        if not episodes:
            raise ValueError(f"every episode of {_label(spec)} was lost")
        summary = aggregate(spec, [episode_metrics(e, _epsilon(spec)) for e in episodes],
                            episodes)
        summary["runs_lost"] = sum(j == k for j, _ in mapped.lost)
        summary["wall_time_s"] = wall
        results.append(ExperimentResult(summary, episodes))
    return results


def _spec_episodes(specs: list[RunSpec], items: list[tuple[int, int]]) -> list[EpisodeRecord]:
    """The episodes ``(spec index, seed)`` of ``items``, in lockstep
    (:func:`agents.episode.run_episodes_together`)."""
    return run_episodes_together([EpisodeJob(specs[index], seed) for index, seed in items])


def run_grid(
    base: RunSpec,
    cells: list[dict[str, Any]],
    runs: int,
    seed: int = 0,
    progress: bool = True,
    executor: Executor | None = None,
) -> list[dict[str, Any]]:
    """:func:`run` summaries of ``base`` with each cell's changes (:meth:`RunSpec.replace`:
    spec, filter or env fields), in order. Every cell runs the same seeds
    (``seed .. seed + runs - 1``); one progress bar over all episodes."""
    specs = [base.replace(**changes) for changes in cells]
    return [r.summary for r in run_specs(specs, runs, seed, progress, executor)]


def aggregate(
    spec: RunSpec, rows: list[dict[str, Any]], episodes: list[EpisodeRecord]
) -> dict[str, Any]:
    """The aggregates documented in :func:`run`, plus ``spec`` and ``per_run``."""
    n = spec.n_agents
    solves = [t for e in episodes for robot in e.mpc_ms for t in robot]
    cpu = [t for e in episodes for robot in e.mpc_cpu_ms for t in robot]
    per_robot = [[t for e in episodes for t in e.mpc_ms[i]] for i in range(n)]
    filtered_steps = len(solves)
    summary: dict[str, Any] = {
        "spec": spec.describe(),
        "runs": len(rows),
        "success_rate": _mean([r["success"] for r in rows]),
        "collisions": int(sum(r["collisions"] for r in rows)),
        "collision_rate": _mean([r["collisions"] > 0 for r in rows]),
        "goal_rate": _mean([g for r in rows for g in r["reached"]]),
        "min_separation": float(min(r["min_separation"] for r in rows)),
        "min_separation_mean": _mean([r["min_separation"] for r in rows]),
        "min_distance_mean": _mean([r["min_distance"] for r in rows]),
        "path_length_mean": _mean([x for r in rows for x in r["path_length"]]),
        "duration_mean": _mean([x for r in rows for x in r["duration"]]),
        "mpc_ms_mean": _mean(solves),
        "mpc_ms_p95": _p95(solves),
        "mpc_cpu_ms_mean": _mean(cpu),
        "mpc_cpu_ms_p95": _p95(cpu),
        "mpc_ms_per_robot": [_mean(t) for t in per_robot],
        "mpc_ms_p95_per_robot": [_p95(t) for t in per_robot],
        "total_ms_mean": _mean([t for e in episodes for robot in e.total_ms for t in robot]),
        "fallback_rate": (sum(r["fallbacks"] for r in rows) / filtered_steps
                          if filtered_steps else None),
    }
    if spec.risk_samples:
        peaks = [p for r in rows for p in r["pair_peak_collision_probability"].values()]
        certified = [p for r in rows
                     for p in r["pair_peak_certified_collision_probability"].values()]
        summary["step_collision_probability_max"] = float(max(peaks, default=0.0))
        summary["peak_collision_probability_mean"] = _mean(peaks)
        summary["certified_step_collision_probability_max"] = float(max(certified, default=0.0))
        summary["certified_peak_collision_probability_mean"] = _mean(certified)
        epsilon = _epsilon(spec)
        if epsilon is not None:
            summary["pairs_above_epsilon_fraction"] = _mean([p > epsilon for p in peaks])
    summary["per_run"] = rows
    return summary


def _true_distances(history: EpisodeHistory) -> tuple[np.ndarray, np.ndarray]:
    """True centre distances and surface gaps ``(steps + 1, pairs)`` of all robot-robot and
    robot-obstacle pairs (``inf`` columns if there are none)."""
    true = history.true_positions
    n = true.shape[1]
    first, second = np.triu_indices(n, k=1)
    centre = [np.linalg.norm(true[:, first] - true[:, second], axis=-1)]
    radii = [np.full(len(first), 2 * history.robot_radius)]
    if len(history.obstacle_radii):
        centre.append(np.linalg.norm(
            true[:, :, None] - history.obstacle_true[None, None], axis=-1).reshape(len(true), -1))
        radii.append(np.tile(history.robot_radius + history.obstacle_radii, n))
    distance = np.concatenate(centre, axis=1)
    if distance.shape[1] == 0:
        distance = np.full((len(true), 1), np.inf)
        return distance, distance
    return distance, distance - np.concatenate(radii)


def _epsilon(spec: RunSpec) -> float | None:
    return spec.describe()["epsilon"]


def _label(spec: RunSpec) -> str:
    view = spec.describe()
    what = "nominal" if view["epsilon"] is None else f"{view['method']} eps={view['epsilon']:g}"
    return f"{spec.scenario} {spec.model} x{spec.n_agents} {what}"


def _mean(values: list[Any]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _p95(values: list[float]) -> float | None:
    return float(np.percentile(values, 95)) if len(values) else None
