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
  :mod:`train.metrics`) / filtered agent-steps; ``mean_correction_norm`` — mean
  ``|a_safe - a_nominal|`` over filtered agent-steps (normalised action units);
  ``fallback_rate`` — filtered agent-steps that used the filter's fallback action. All three
  are 0 for an unfiltered configuration (``filtered_agent_steps`` = 0).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from agents.policy import Policy
from train.env_spec import EnvSpec
from train.metrics import filter_readout

BASELINES = ("goal_seeking", "mpc_only")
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


def make_policy(name_or_path: str | Path, spec: EnvSpec) -> Policy:
    """``goal_seeking``, ``mpc_only`` or a PPO model (zip or ``pcc train`` run directory)."""
    if name_or_path == "goal_seeking":
        from agents.goal_seeking import GoalSeeking

        return GoalSeeking()
    if name_or_path == "mpc_only":
        from agents.mpc_only import MPCOnly

        options = {} if spec.margin is None else {"margin": spec.margin}
        return MPCOnly(epsilon=spec.epsilon, method=spec.method,
                       risk_allocation=spec.risk_allocation, **options)
    from agents.ppo import PPOPolicy

    return PPOPolicy(name_or_path)


def run_episodes(policy: Policy, spec: EnvSpec, episodes: int, seed: int = 0,
                 progress: bool = True, label: str = "") -> dict[str, Any]:
    """The metrics (module docstring) of ``policy`` over ``episodes`` seeded episodes."""
    env = spec.make()
    tally = _Tally()
    start = time.perf_counter()
    try:
        for episode in tqdm(range(episodes), desc=label or "evaluate", unit="episode",
                            disable=not progress, dynamic_ncols=True):
            observations, _ = env.reset(seed=seed + episode)
            policy.reset(seed=seed + episode)
            outcome: dict[str, str] = {}
            while env.agents:
                observations, _, terminations, truncations, infos = env.step(
                    policy.act(observations, env))
                tally.steps += 1
                for agent, info in infos.items():
                    tally.agent_steps += 1
                    readout = filter_readout(info)
                    if readout is not None:
                        tally.filtered_agent_steps += 1
                        tally.interventions += readout.intervened
                        tally.fallbacks += readout.fallback
                        tally.correction_sum += readout.correction_norm
                    if info.get("collided"):
                        outcome[agent] = "collided"
                    elif info.get("goal_reached"):
                        outcome[agent] = "goal"
                    elif terminations.get(agent) or truncations.get(agent):
                        outcome.setdefault(agent, "timeout")
            tally.episodes += 1
            tally.agent_episodes += len(outcome)
            kinds = list(outcome.values())
            tally.goals += kinds.count("goal")
            tally.collisions += kinds.count("collided")
            tally.timeouts += kinds.count("timeout")
            tally.episodes_with_collision += "collided" in kinds
    finally:
        env.close()
    return tally.metrics(time.perf_counter() - start)


def evaluate(policy: str | Path, spec: EnvSpec, episodes: int, seed: int = 0,
             compare: bool = False, progress: bool = True) -> dict[str, Any]:
    """Metrics of ``policy`` in ``spec`` (top level) and, with ``compare``, every
    :data:`COMPARISON` row under ``"comparison"`` (``ppo`` rows need a model ``policy``)."""
    result = {**_describe(policy, spec, episodes, seed),
              **run_episodes(make_policy(policy, spec), spec, episodes, seed, progress,
                             label=_label(policy, spec.filter))}
    if compare:
        if str(policy) in BASELINES:
            raise ValueError("compare: --policy must be a PPO model (the 'ppo' rows)")
        rows = []
        for name, filtered in COMPARISON:
            row_spec = spec.replace(filter=filtered)
            row_policy = policy if name == "ppo" else name
            if name == "ppo" and filtered == spec.filter:
                metrics = dict(result)
            else:
                metrics = {**_describe(row_policy, row_spec, episodes, seed),
                           **run_episodes(make_policy(row_policy, row_spec), row_spec, episodes,
                                          seed, progress, label=_label(name, filtered))}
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


def _describe(policy: str | Path, spec: EnvSpec, episodes: int, seed: int) -> dict[str, Any]:
    return {"policy": str(policy), "filter": spec.filter,
            "epsilon": spec.epsilon if spec.filter else None,
            "method": spec.method if spec.filter else None,
            "margin": spec.margin if spec.filter else None,
            "risk_allocation": spec.risk_allocation if spec.filter else None, "seed": seed,
            "env": {k: v for k, v in spec.to_dict().items()
                    if k not in ("filter", "epsilon", "method", "margin", "risk_allocation")}}
