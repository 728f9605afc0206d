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
* :func:`strict_json` -- the rows as strict JSON values (non-finite numbers become ``null``).

A *collision episode* is an episode in which any robot has a ground-truth collision (true
spheres overlap); ``agent_collision_rate`` counts colliding robots per robot-episode, which is
what the per-robot ``"episode"`` budget bounds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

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
INTERVENTION_TOLERANCE = 1e-3  # action units: a correction above this is an intervention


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


def summarise(method: str, budget: float, records: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """One calibration row (keys :data:`ROW_KEYS`, then ``agent_collision_rate``,
    ``agent_ci_low``/``agent_ci_high``, ``overspent_rate``, ``max_episode_risk``,
    ``excess_episode_rate``: episodes in which some robot spent beyond its budget).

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
        "budget": float(budget),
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
    }


def calibrate(
    run: Callable[[str, float, int], EpisodeRecord],
    methods: Iterable[str],
    budgets: Iterable[float],
    episodes: int,
    seed: int = 0,
    progress: Callable[[], None] | None = None,
) -> tuple[list[dict[str, Any]], dict[tuple[str, float], list[EpisodeRecord]]]:
    """Run ``episodes`` seeded episodes (seeds ``seed .. seed + episodes - 1``, the same for
    every method and budget) per (method, budget).

    Returns the :func:`summarise` rows and the records by ``(method, budget)``. ``progress``
    is called after every episode (e.g. a progress bar's ``update``).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    rows, records = [], {}
    for method in methods:
        for budget in budgets:
            done = []
            for episode in range(episodes):
                done.append(run(method, float(budget), seed + episode))
                if progress is not None:
                    progress()
            records[(method, float(budget))] = done
            rows.append(summarise(method, budget, done))
    return rows, records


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
    method, Clopper-Pearson intervals as error bars, the diagonal ``rate = budget`` dashed.
    Log-log axes; a zero rate is drawn at the bottom of the axis (its interval still shows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 4.4), constrained_layout=True)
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


def make_episode_runner(
    model: str = "unicycle",
    n_agents: int = 4,
    scenario: str = "random",
    policy: Any = "goal_seeking",
    env_options: dict[str, Any] | None = None,
    risk_allocation: str = "episode",
    **filter_options: Any,
) -> Callable[[str, float, int], EpisodeRecord]:
    """A ``run(method, budget, seed)`` for :func:`calibrate` over ``pcc_envs`` episodes.

    Args:
        model, n_agents, scenario, env_options: the env (``pcc_envs.parallel_env``).
        policy: ``"goal_seeking"`` or any object with ``reset(seed)`` and ``act(obs, env)``
            (the :class:`agents.policy.Policy` protocol).
        risk_allocation, filter_options: :class:`safety_filter.filter.SafetyFilter` keywords
            (``margin``, ...); ``method`` and ``epsilon = budget`` come from the call.

    One env and filter set is built per (method, budget) and reused across seeds.
    """
    import pcc_envs
    from safety_filter.wrappers import SafetyFilterWrapper

    if policy == "goal_seeking":
        from agents.goal_seeking import GoalSeeking

        policy = GoalSeeking()
    env_options = dict(env_options or {})
    cache: dict[tuple[str, float], Any] = {}

    def run(method: str, budget: float, seed: int) -> EpisodeRecord:
        key = (method, budget)
        if key not in cache:
            cache.clear()  # one env at a time
            cache[key] = SafetyFilterWrapper(
                pcc_envs.parallel_env(model=model, n_agents=n_agents, scenario=scenario,
                                      **env_options),
                epsilon=budget, method=method, risk_allocation=risk_allocation,
                **filter_options,
            )
        return play_episode(cache[key], policy, seed)

    return run


def play_episode(env: Any, policy: Any, seed: int) -> EpisodeRecord:
    """One seeded episode of a :class:`~safety_filter.wrappers.SafetyFilterWrapper` env."""
    observations, _ = env.reset(seed=seed)
    policy.reset(seed=seed)
    dt = env.unwrapped.dt
    outcome: dict[str, str] = {}
    times: list[float] = []
    risks: list[float] = []
    hits: list[bool] = []
    record = EpisodeRecord(collided=False, agents=len(env.possible_agents),
                           collided_agents=0, goals=0)
    episode_risk: dict[str, float] = {}
    step = 0
    while env.agents:
        observations, _, terminations, truncations, infos = env.step(
            policy.act(observations, env)
        )
        step += 1
        for agent, info in infos.items():
            report = info.get("filter")
            if report is not None:
                record.filtered_steps += 1
                record.interventions += report["correction_norm"] > INTERVENTION_TOLERANCE
                record.fallbacks += bool(report["fallback"])
                record.overspent_steps += bool(report.get("overspent", False))
                record.max_excess = max(record.max_excess, float(report.get("risk_excess", 0.0)))
                risks.append(float(report.get("step_risk", 0.0)))
                hits.append(bool(info.get("collided")))
                episode_risk[agent] = float(report.get("episode_risk", 0.0))
            if info.get("collided"):
                outcome[agent] = "collided"
            elif info.get("goal_reached"):
                outcome[agent] = "goal"
                times.append(step * dt)
            elif terminations.get(agent) or truncations.get(agent):
                outcome.setdefault(agent, "timeout")
    kinds = list(outcome.values())
    record.collided_agents = kinds.count("collided")
    record.collided = record.collided_agents > 0
    record.goals = kinds.count("goal")
    record.times_to_goal = times
    record.step_risk = np.array(risks)
    record.step_collided = np.array(hits, dtype=bool)
    record.max_episode_risk = max(episode_risk.values(), default=0.0)
    return record
