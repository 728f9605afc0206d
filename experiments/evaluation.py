"""``pcc evaluate``: what the safety filter buys, measured on seeded episodes.

Episode ``i`` of every configuration is reset with ``seed + i`` (the same starts, goals and
obstacles for all compared policies). Metrics (``goal_rate`` etc. are fractions in [0, 1]):

* ``goal_rate`` — agent episodes that reached the goal / agent episodes;
* ``collision_rate`` — episodes with at least one ground-truth collision (true robot spheres
  overlapping each other or an obstacle, the env's ``collided`` flag) / episodes;
  ``agent_collision_rate`` per agent episode, ``collisions`` the number of colliding agents;
* ``timeout_rate`` — agent episodes truncated at ``max_steps`` (neither goal nor collision);
* ``mean_episode_length`` — env steps until every agent is done (``dt`` each);
* ``intervention_rate`` — filtered agent-steps where the filter changed the action (see
  :mod:`agents.episode`) / filtered agent-steps; ``mean_correction_norm`` — mean
  ``|a_safe - a_nominal|`` over filtered agent-steps (normalised action units);
  ``fallback_rate`` — filtered agent-steps that used the filter's fallback action. All three
  are 0 for an unfiltered configuration (``filtered_agent_steps`` = 0);
* ``episodes_lost`` -- episodes a parallel executor could not finish (killed workers retried
  too often; :mod:`experiments.parallel`), not counted in any rate;
* ``wall_time_s`` of the whole evaluation and ``episode_cpu_time_s``, the process CPU time
  summed over its episodes (wherever they ran).

Every episode runs on a fresh env and policy built from the :class:`agents.run.RunSpec`,
:data:`agents.episode.LOCKSTEP_EPISODES` at a time in lockstep
(:func:`agents.episode.run_episodes_together`, each episode's record that of
:func:`agents.episode.run_episode`), so the numbers do not depend on ``--workers``.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.episode import LOCKSTEP_EPISODES, EpisodeJob, EpisodeRecord, run_episodes_together
from agents.run import BASELINES, RunSpec
from experiments.parallel import Executor
from pcc_envs.config import check_seed
from safety_filter.config import FilterConfig

__all__ = ["BASELINES", "COMPARISON", "evaluate", "plot_comparison", "run_episodes"]

COMPARISON = (("ppo", False), ("ppo", True), ("goal_seeking", True), ("mpc_only", False))
"""The ``--compare`` rows: (policy, filter). ``ppo`` stands for the ``--policy`` model."""


@dataclass
class _Tally:
    """Counts accumulated over the episodes of one configuration."""

    episodes: int = 0
    agent_episodes: int = 0
    goals: int = 0
    collisions: int = 0
    timeouts: int = 0
    episodes_with_collision: int = 0
    steps: int = 0
    agent_steps: int = 0
    filtered_agent_steps: int = 0
    interventions: int = 0
    fallbacks: int = 0
    correction_sum: float = 0.0

    def metrics(self, wall_time: float) -> dict[str, Any]:
        filtered = max(self.filtered_agent_steps, 1)
        agent_episodes = max(self.agent_episodes, 1)
        return {
            "episodes": self.episodes,
            "agent_episodes": self.agent_episodes,
            "goal_rate": self.goals / agent_episodes,
            "collision_rate": self.episodes_with_collision / max(self.episodes, 1),
            "agent_collision_rate": self.collisions / agent_episodes,
            "collisions": self.collisions,
            "timeout_rate": self.timeouts / agent_episodes,
            "mean_episode_length": self.steps / max(self.episodes, 1),
            "intervention_rate": self.interventions / filtered,
            "mean_correction_norm": self.correction_sum / filtered,
            "fallback_rate": self.fallbacks / filtered,
            "filtered_agent_steps": self.filtered_agent_steps,
            "agent_steps_per_s": self.agent_steps / max(wall_time, 1e-9),
        }


    def add(self, record: EpisodeRecord) -> None:
        """Count one episode."""
        self.episodes += 1
        self.steps += record.steps
        self.agent_steps += record.agent_steps
        self.filtered_agent_steps += record.filtered_agent_steps
        self.interventions += record.interventions
        self.fallbacks += record.filter_fallbacks
        for correction in record.corrections:  # step order, as one running sum
            self.correction_sum += correction
        kinds = list(record.outcome.values())
        self.agent_episodes += len(kinds)
        self.goals += kinds.count("goal")
        self.collisions += kinds.count("collided")
        self.timeouts += kinds.count("timeout")
        self.episodes_with_collision += "collided" in kinds


def run_episodes(spec: RunSpec, episodes: int, seed: int = 0, progress: bool = True,
                 label: str = "", executor: Executor | None = None) -> dict[str, Any]:
    """The metrics (module docstring) of ``spec`` over ``episodes`` seeded episodes
    (``seed + i``), on ``executor`` (default: in this process)."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes: must be an integer >= 1, got {episodes!r}")
    check_seed(seed)
    executor = executor or Executor(progress=progress)
    tally = _Tally()
    start = time.perf_counter()
    mapped = executor.map(functools.partial(_episodes, spec), range(seed, seed + episodes),
                          desc=label or "evaluate", chunk=LOCKSTEP_EPISODES)
    for record in mapped.results:
        tally.add(record)
    return {**tally.metrics(time.perf_counter() - start), "episodes_lost": len(mapped.lost),
            "wall_time_s": time.perf_counter() - start,
            "episode_cpu_time_s": sum(r.cpu_time_s for r in mapped.results)}


def _episodes(spec: RunSpec, seeds: list[int]) -> list[EpisodeRecord]:
    """The episodes of ``seeds``, in lockstep (:func:`agents.episode.run_episodes_together`)."""
    return run_episodes_together([EpisodeJob(spec, seed) for seed in seeds])


def evaluate(spec: RunSpec, episodes: int, seed: int = 0, compare: bool = False,
             progress: bool = True, executor: Executor | None = None) -> dict[str, Any]:
    """Metrics of ``spec`` (its policy, filter and env; top level) and, with ``compare``, every
    :data:`COMPARISON` row under ``"comparison"`` (``ppo`` rows need a model ``spec.policy``;
    the rows' filter is ``spec.filter``, or the defaults)."""
    executor = executor or Executor(progress=progress)
    result = {**_describe(spec, seed),
              **run_episodes(spec, episodes, seed, progress, _label(spec.policy, spec.filtered),
                             executor)}
    if compare:
        if spec.policy in BASELINES:
            raise ValueError("compare: --policy must be a PPO model (the 'ppo' rows)")
        config = spec.filter or FilterConfig()
        rows = []
        for name, filtered in COMPARISON:
            row_spec = replace(spec, policy=spec.policy if name == "ppo" else name,
                               filter=config if filtered or name == "mpc_only" else None)
            if name == "ppo" and filtered == spec.filtered:
                metrics = dict(result)
            else:
                metrics = {**_describe(row_spec, seed),
                           **run_episodes(row_spec, episodes, seed, progress,
                                          _label(name, filtered), executor)}
            rows.append({"label": _label(name, filtered), **metrics})
        result["comparison"] = rows
    return result


def plot_comparison(rows: list[dict[str, Any]], path: Path) -> None:
    """Grouped bars of goal, collision and intervention rates per compared configuration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ("goal_rate", "collision_rate", "intervention_rate")  # collision: per episode
    x = np.arange(len(rows))
    width = 0.8 / len(keys)
    fig, ax = plt.subplots(figsize=(8, 3.6), constrained_layout=True)
    for j, key in enumerate(keys):
        values = [row[key] for row in rows]
        bars = ax.bar(x + (j - 1) * width, values, width, label=key.replace("_", " "))
        ax.bar_label(bars, fmt="%.2f", fontsize=7)
    ax.set_xticks(x, [row["label"] for row in rows])
    ax.set_ylim(0, 1.25)
    ax.set_ylabel("fraction")
    ax.legend(loc="upper center", ncol=len(keys), fontsize=8)
    episodes = rows[0]["episodes"] if rows else 0
    ax.set_title(f"{episodes} seeded episodes per configuration")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _label(policy: str | Path, filtered: bool) -> str:
    name = str(policy) if str(policy) in (*BASELINES, "ppo") else "ppo"
    return name + ("+filter" if filtered else "")


def _describe(spec: RunSpec, seed: int) -> dict[str, Any]:
    """Policy, filter (and its fields, ``None`` where no MPC runs), seed and env of a row."""
    view = spec.describe()
    return {"policy": spec.policy, "filter": spec.filtered,
            **{f: view[f] for f in FilterConfig.__dataclass_fields__}, "seed": seed,
            "env": {"model": spec.model, "n_agents": spec.n_agents, "scenario": spec.scenario,
                    "env_options": view["env_options"]}}
