"""Calibration of the risk budget: does ``epsilon`` keep its promise in closed loop?

Library functions behind ``pcc calibrate`` (the CLI is wired elsewhere):

* :func:`make_episode_runner` -- a callable ``run(method, budget, seed) -> EpisodeRecord`` that
  plays one seeded episode of a ``pcc_envs`` env inside the safety filter and records what
  happened (any ground-truth collision, goals, time to goal, interventions, fallbacks, and
  every filtered robot-step's believed risk next to whether that step ended in a collision);
* :func:`calibrate` -- runs it for every method, budget and episode and returns one row per
  (method, budget) (:func:`summarise`): the collision-episode rate with its Clopper-Pearson
  95 % interval, goal rate, mean time to goal, intervention and fallback rates;
* :func:`step_calibration` -- the step-level diagnostic: robot-steps binned by their believed
  collision probability, each bin's mean belief against the empirical frequency of a
  ground-truth collision at that step (with intervals);
* :func:`plot_reliability` -- the reliability diagram (empirical rate against budget, the
  diagonal, interval error bars, one curve per method);
* :func:`strict_json` -- the rows as strict JSON values (non-finite numbers become ``null``);
* :func:`command_of` and :func:`markdown_table` -- the ``pcc calibrate`` command that wrote a
  result and its rows as a markdown table (``pcc report`` renders ``OUT/calibration/*``).

A *collision episode* is an episode in which any robot has a ground-truth collision (true
spheres overlap); ``agent_collision_rate`` counts colliding robots per robot-episode, which is
what the per-robot ``"episode"`` budget bounds.
"""

from __future__ import annotations

import functools
import json
import math
import shlex
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from agents.episode import LOCKSTEP_EPISODES, EpisodeJob, filter_readout, run_episodes_together
from agents.run import RunSpec
from safety_filter.config import FilterConfig

START_STEPS = 5
"""Control steps (0.5 s) counted as the episode's start for ``mean_start_excess``: robots start
at rest, as close as ``2 robot_radius + 0.2`` m with their initial beliefs, and risk beyond the
budget there comes from where the episode put them, not from what the filter did."""
ROW_KEYS = (
    "method",
    "budget",
    "episodes",
    "collision_episodes",
    "collision_episode_rate",
    "ci_low",
    "ci_high",
    "goal_rate",
    "mean_time_to_goal",
    "intervention_rate",
    "fallback_rate",
)
"""The keys of every :func:`summarise` row, in order (further keys follow them)."""

DEFAULT_BIN_EDGES = (0.0, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.1, 1.0)

BASE_CONFIG = FilterConfig(risk_allocation="episode")
"""The filter options ``pcc calibrate`` starts from (its options override them): epsilon is the
episode budget whatever the library default of ``risk_allocation``."""

NOMINAL = "unfiltered"
"""The ``method`` of the reference row: the same seeded episodes with the nominal policy alone
(no filter; ``budget`` is ``None``), so that rates and time to goal have a baseline."""


@dataclass
class EpisodeRecord:
    """What one episode did (per-robot counts summed over the episode's robots).

    Attributes:
        collided: some robot had a ground-truth collision.
        agents: robots in the episode; collided_agents / goals: how many collided / reached.
        times_to_goal: seconds from reset to the goal of every robot that reached it.
        filtered_steps: filtered robot-steps; interventions / fallbacks: how many of them
            changed the nominal action / used the filter's fallback.
        overspent_steps: filtered robot-steps whose believed risk exceeded their budget.
        step_risk: believed collision probability of every filtered robot-step ``(S,)``.
        step_collided: whether that robot-step ended in a ground-truth collision ``(S,)``.
        max_episode_risk: the largest per-robot risk account at the end of the episode.
        max_excess: the largest per-robot risk beyond budget (``SolveInfo.risk_excess``).
        max_start_excess: the same, spent in the first :data:`START_STEPS` steps (from the
            initial beliefs, before any plan could move a robot away).
    """

    collided: bool
    agents: int
    collided_agents: int
    goals: int
    times_to_goal: list[float] = field(default_factory=list)
    filtered_steps: int = 0
    interventions: int = 0
    fallbacks: int = 0
    overspent_steps: int = 0
    step_risk: np.ndarray = field(default_factory=lambda: np.zeros(0))
    step_collided: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    max_episode_risk: float = 0.0
    max_excess: float = 0.0
    max_start_excess: float = 0.0


def clopper_pearson(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) two-sided interval of a binomial proportion.

    ``(0, 1)`` for zero trials; the lower end is 0 for zero successes and the upper 1 for
    ``successes == trials``.
    """
    if trials < 0 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials, got {successes}, {trials}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if trials == 0:
        return 0.0, 1.0
    alpha = 1.0 - confidence
    low = 0.0 if successes == 0 else stats.beta.ppf(alpha / 2, successes, trials - successes + 1)
    high = (
        1.0
        if successes == trials
        else stats.beta.ppf(1 - alpha / 2, successes + 1, trials - successes)
    )
    return float(low), float(high)


def summarise(method: str, budget: float | None,
              records: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """One calibration row (keys :data:`ROW_KEYS`, then ``agent_collision_rate``,
    ``agent_ci_low``/``agent_ci_high``, ``overspent_rate``, ``max_episode_risk``,
    ``excess_episode_rate``: episodes in which some robot spent beyond its budget,
    ``mean_excess``: the mean over episodes of the largest per-robot excess, so that
    ``budget + mean_excess`` bounds what the budget formally promises each robot,
    ``P(collision) <= epsilon + E[excess]``; ``docs/safety_filter.md``), and
    ``mean_start_excess``: the same for the excess spent in the first :data:`START_STEPS`.

    Rates are fractions in [0, 1]; ``mean_time_to_goal`` in seconds (``None`` when no robot
    reached its goal); intervention, fallback and overspent rates per filtered robot-step.
    """
    n = len(records)
    collisions = sum(r.collided for r in records)
    low, high = clopper_pearson(collisions, n)
    agents = sum(r.agents for r in records)
    collided_agents = sum(r.collided_agents for r in records)
    agent_low, agent_high = clopper_pearson(collided_agents, agents)
    times = [t for r in records for t in r.times_to_goal]
    filtered = sum(r.filtered_steps for r in records)
    return {
        "method": method,
        "budget": None if budget is None else float(budget),
        "episodes": n,
        "collision_episodes": int(collisions),
        "collision_episode_rate": collisions / n if n else None,
        "ci_low": low,
        "ci_high": high,
        "goal_rate": sum(r.goals for r in records) / agents if agents else None,
        "mean_time_to_goal": float(np.mean(times)) if times else None,
        "intervention_rate": sum(r.interventions for r in records) / filtered if filtered else 0.0,
        "fallback_rate": sum(r.fallbacks for r in records) / filtered if filtered else 0.0,
        "agent_collision_rate": collided_agents / agents if agents else None,
        "agent_ci_low": agent_low,
        "agent_ci_high": agent_high,
        "overspent_rate": (
            sum(r.overspent_steps for r in records) / filtered if filtered else 0.0
        ),
        "max_episode_risk": max((r.max_episode_risk for r in records), default=0.0),
        "excess_episode_rate": (
            sum(r.max_excess > 0 for r in records) / n if n else None
        ),
        "mean_excess": float(np.mean([r.max_excess for r in records])) if n else None,
        "mean_start_excess": (
            float(np.mean([r.max_start_excess for r in records])) if n else None),
    }


def calibrate(
    run: Callable[[str, float, int], EpisodeRecord],
    methods: Iterable[str],
    budgets: Iterable[float],
    episodes: int,
    seed: int = 0,
    executor: Any = None,
    nominal: bool = False,
) -> tuple[list[dict[str, Any]], dict[tuple[str, float | None], list[EpisodeRecord]]]:
    """Run ``episodes`` seeded episodes (seeds ``seed .. seed + episodes - 1``, the same for
    every method and budget) per (method, budget); with ``nominal``, also once without the
    filter (the :data:`NOMINAL` row, ``budget=None``, first).

    ``executor`` (an :class:`experiments.parallel.Executor`; default: in this process, no
    progress bar) runs every episode of every row as one item, so that ``--workers`` spreads
    the whole calibration; results do not depend on it. Returns the :func:`summarise` rows
    (with ``lost_episodes``, episodes a failed worker never returned) and the records by
    ``(method, budget)``.
    """
    from experiments.parallel import Executor

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    cells: list[tuple[str, float | None]] = [(NOMINAL, None)] if nominal else []
    cells += [(method, float(budget)) for method in methods for budget in budgets]
    items = [(method, budget, seed + i) for method, budget in cells for i in range(episodes)]
    executor = executor if executor is not None else Executor(1, progress=False)
    if isinstance(run, EpisodeRunner):  # episodes in lockstep, LOCKSTEP_EPISODES at a time
        mapped = executor.map(run.together, items, "calibration", chunk=LOCKSTEP_EPISODES)
    else:
        mapped = executor.map(functools.partial(_run_item, run), items, "calibration")
    done: dict[tuple[str, float | None], list[EpisodeRecord]] = {cell: [] for cell in cells}
    for (method, budget, _), record in zip(mapped.items, mapped.results, strict=True):
        done[(method, budget)].append(record)
    lost = {cell: 0 for cell in cells}
    for method, budget, _ in mapped.lost:
        lost[(method, budget)] += 1
    rows = [summarise(method, budget, done[(method, budget)])
            | {"lost_episodes": lost[(method, budget)]} for method, budget in cells]
    return rows, done


def _run_item(run: Callable[[str, float | None, int], EpisodeRecord],
              item: tuple[str, float | None, int]) -> EpisodeRecord:
    return run(*item)


def step_calibration(
    risk: np.ndarray, collided: np.ndarray, edges: Sequence[float] = DEFAULT_BIN_EDGES
) -> list[dict[str, Any]]:
    """Robot-steps binned by believed risk ``risk (S,)`` against ground truth ``collided (S,)``.

    One dict per non-empty bin ``[low, high)`` (the last bin includes its upper edge):
    ``low``, ``high``, ``steps``, ``mean_believed`` (mean believed probability),
    ``collisions``, ``frequency`` (empirical collision frequency) and its Clopper-Pearson
    ``ci_low``/``ci_high``. Believed risk is consistent when ``mean_believed`` lies inside
    the interval (or above it: the bound is allowed to be conservative).
    """
    risk = np.asarray(risk, dtype=float)
    collided = np.asarray(collided, dtype=bool)
    if risk.shape != collided.shape:
        raise ValueError(f"risk and collided must match, got {risk.shape}, {collided.shape}")
    edges = np.asarray(edges, dtype=float)
    index = np.clip(np.searchsorted(edges, risk, side="right") - 1, 0, len(edges) - 2)
    bins = []
    for i in range(len(edges) - 1):
        mask = index == i
        steps = int(mask.sum())
        if not steps:
            continue
        hits = int(collided[mask].sum())
        low, high = clopper_pearson(hits, steps)
        bins.append({
            "low": float(edges[i]),
            "high": float(edges[i + 1]),
            "steps": steps,
            "mean_believed": float(risk[mask].mean()),
            "collisions": hits,
            "frequency": hits / steps,
            "ci_low": low,
            "ci_high": high,
        })
    return bins


def strict_json(value: Any) -> Any:
    """``value`` with numpy scalars/arrays as Python values and non-finite floats as ``None``
    (so ``json.dumps(..., allow_nan=False)`` accepts it)."""
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return strict_json(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def plot_reliability(rows: Sequence[dict[str, Any]], path: str | Path, title: str = "") -> None:
    """Reliability diagram (PNG): collision-episode rate against the budget, one curve per
    method, Clopper-Pearson intervals as error bars, the diagonal ``rate = budget`` dashed,
    the :data:`NOMINAL` row (if any) as a dotted horizontal line. Log-log axes; a zero rate is
    drawn at the bottom of the axis (its interval still shows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 4.4), constrained_layout=True)
    reference = [row for row in rows if row["budget"] is None]
    rows = [row for row in rows if row["budget"] is not None]
    budgets = sorted({row["budget"] for row in rows})
    if not budgets:
        budgets = [0.01, 0.1]
    floor = min(budgets) / 10
    for method in dict.fromkeys(row["method"] for row in rows):
        mine = sorted((r for r in rows if r["method"] == method), key=lambda r: r["budget"])
        x = np.array([r["budget"] for r in mine])
        y = np.array([max(r["collision_episode_rate"] or 0.0, floor) for r in mine])
        low = np.array([max(r["ci_low"], floor) for r in mine])
        high = np.array([max(r["ci_high"], floor) for r in mine])
        ax.errorbar(x, y, yerr=[y - low, high - y], marker="o", capsize=3, label=method)
    for row in reference:
        ax.axhline(max(row["collision_episode_rate"] or 0.0, floor), color="grey", ls=":",
                   label=f"{row['method']} nominal")
    span = [floor, max(1.0, max(budgets))]
    ax.plot(span, span, "k--", lw=1, label="rate = budget")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(min(budgets) / 2, max(budgets) * 2)
    ax.set_ylim(floor / 1.5, 1.0)
    ax.set_xlabel("budget epsilon")
    ax.set_ylabel("collision-episode rate (95 % CI)")
    ax.set_title(title or "closed-loop calibration")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


@dataclass(frozen=True)
class EpisodeRunner:
    """``run(method, budget, seed) -> EpisodeRecord`` over :func:`agents.run_episode` (the one
    episode loop): the episode of ``spec`` with the filter's ``method`` and ``epsilon = budget``
    (method :data:`NOMINAL`: without the filter). Frozen and picklable, so that Ray tasks can
    run it (``docs/scaling.md``)."""

    spec: RunSpec

    def __call__(self, method: str, budget: float | None, seed: int) -> EpisodeRecord:
        return self.together([(method, budget, seed)])[0]

    def together(self, items: Sequence[tuple[str, float | None, int]]) -> list[EpisodeRecord]:
        """``[self(*item) for item in items]``, the episodes in lockstep
        (:func:`agents.episode.run_episodes_together`: the same records)."""
        if self.spec.filter is None:
            raise ValueError("calibration needs a spec with a filter configuration")
        jobs, recorders = [], []
        for method, budget, seed in items:
            if method == NOMINAL:
                spec = self.spec.replace(filter=None)
            else:
                spec = self.spec.replace(
                    filter=self.spec.filter.replace(method=method, epsilon=budget))
            recorders.append(_Recorder())
            jobs.append(EpisodeJob(spec, seed, recorders[-1]))
        run_episodes_together(jobs)
        return [recorder.record for recorder in recorders]


def make_episode_runner(spec: RunSpec) -> EpisodeRunner:
    """The :class:`EpisodeRunner` of ``spec`` (whose filter sets everything but ``method`` and
    ``epsilon``)."""
    return EpisodeRunner(spec)


class _Recorder:
    """:func:`agents.run_episode` observer that fills an :class:`EpisodeRecord`."""

    def __init__(self) -> None:
        self.record = EpisodeRecord(collided=False, agents=0, collided_agents=0, goals=0)
        self._outcome: dict[str, str] = {}
        self._episode_risk: dict[str, float] = {}
        self._risks: list[float] = []
        self._hits: list[bool] = []
        self._step = 0

    def __call__(self, env: Any, _observations: Any, _actions: Any, _rewards: Any,
                 infos: dict[str, Any]) -> None:
        record = self.record
        record.agents = len(env.possible_agents)
        self._step += 1
        for agent, info in infos.items():
            readout = filter_readout(info)
            if readout is not None:
                report = info["filter"]
                record.filtered_steps += 1
                record.interventions += readout.intervened
                record.fallbacks += readout.fallback
                record.overspent_steps += bool(report.get("overspent", False))
                excess = float(report.get("risk_excess", 0.0))
                record.max_excess = max(record.max_excess, excess)
                if self._step <= START_STEPS:
                    record.max_start_excess = max(record.max_start_excess, excess)
                self._risks.append(float(report.get("step_risk", 0.0)))
                self._hits.append(bool(info.get("collided")))
                self._episode_risk[agent] = float(report.get("episode_risk", 0.0))
            if info.get("collided"):
                self._outcome[agent] = "collided"
            elif info.get("goal_reached") and agent not in self._outcome:
                self._outcome[agent] = "goal"
                record.times_to_goal.append(self._step * env.unwrapped.dt)
        kinds = list(self._outcome.values())
        record.collided_agents = kinds.count("collided")
        record.collided = record.collided_agents > 0
        record.goals = kinds.count("goal")
        record.step_risk = np.array(self._risks)
        record.step_collided = np.array(self._hits, dtype=bool)
        record.max_episode_risk = max(self._episode_risk.values(), default=0.0)


def command_of(result: dict[str, Any]) -> str:
    """The ``pcc calibrate`` command line that reproduces ``result`` (its ``calibration.json``:
    spec, seed and rows), without ``--out``/``--json``/``--workers`` (which do not change it);
    arguments a shell would split are quoted."""
    spec = result["spec"]
    config = spec["filter"]
    rows = [row for row in result["rows"] if row["budget"] is not None]
    methods = list(dict.fromkeys(row["method"] for row in rows))
    budgets = list(dict.fromkeys(row["budget"] for row in rows))
    parts = ["pcc calibrate", f"--model {spec['model']}", f"--agents {spec['n_agents']}",
             f"--scenario {spec['scenario']}"]
    if spec.get("policy", "goal_seeking") != "goal_seeking":
        parts.append(f"--policy {shlex.quote(spec['policy'])}")
    parts += [f"--methods {' '.join(methods)}",
              f"--budgets {' '.join(f'{b:g}' for b in budgets)}",
              f"--episodes {rows[0]['episodes'] + rows[0].get('lost_episodes', 0)}",
              f"--seed {result['seed']}"]
    parts += [f"--env {shlex.quote(f'{key}={json.dumps(value)}')}"
              for key, value in spec["env_options"].items()]
    defaults = BASE_CONFIG
    for name, value in config.items():
        if name not in ("epsilon", "method") and value != getattr(defaults, name):
            parts.append(f"--{name.replace('_', '-')} {value}")
    if not any(row["budget"] is None for row in result["rows"]):
        parts.append("--no-nominal")
    return " ".join(parts)


def markdown_table(result: dict[str, Any]) -> str:
    """``result``'s rows as a markdown table: budget, episodes, collision episodes with their
    95 % interval, whether the rate is within the budget, robot collision rate, goal rate,
    mean time to goal (s), fallback rate, the largest per-robot risk account, the mean
    excess and the part of it spent at the start (rows written before these existed show
    ``-``)."""
    lines = ["| method | budget | episodes | collision episodes (95 % CI) | rate <= budget | "
             "robot collision rate | goal rate | mean time to goal (s) | fallback rate | "
             "max episode risk | mean excess | of which at the start |", "|" + " --- |" * 12]
    for row in result["rows"]:
        budget = row["budget"]
        rate = row["collision_episode_rate"]
        within = "-" if budget is None or rate is None else ("yes" if rate <= budget else "**no**")
        time_to_goal = row["mean_time_to_goal"]
        excess, start = row.get("mean_excess"), row.get("mean_start_excess")
        lines.append(
            f"| {row['method']} | {'-' if budget is None else f'{budget:g}'} | "
            f"{row['episodes']} | {row['collision_episodes']} / {row['episodes']} "
            f"({row['ci_low']:.3f}-{row['ci_high']:.3f}) | {within} | "
            f"{row['agent_collision_rate']:.4f} | {row['goal_rate']:.3f} | "
            f"{'-' if time_to_goal is None else f'{time_to_goal:.1f}'} | "
            f"{row['fallback_rate']:.3f} | {row['max_episode_risk']:.3g} | "
            f"{'-' if excess is None else f'{excess:.3g}'} | "
            f"{'-' if start is None else f'{start:.3g}'} |")
    return "\n".join(lines)
