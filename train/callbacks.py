"""SB3 callbacks of ``pcc train``: a tqdm progress bar and per-rollout task statistics.

Episode statistics are per *agent episode* (one robot from reset to its goal, collision or
time-out), read from the info of the agent's last step in :class:`train.vec_env.ParallelVecEnv`:
``goal_reached`` and ``collided`` (ground truth) from ``pcc_envs``, the return and length from
``info["episode"]``. With the safety filter in the loop, ``info["filter"]`` of every real
transition gives the intervention statistics (:func:`agents.episode.filter_readout`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from tqdm.auto import tqdm

from agents.episode import filter_readout
from agents.run import dumps


class ProgressBar(BaseCallback):
    """A tqdm bar over SB3 timesteps up to ``total`` (``disable`` hides it)."""

    def __init__(self, total: int, disable: bool = False) -> None:
        super().__init__()
        self.total = total
        self.disable = disable
        self.bar: tqdm | None = None

    def _on_training_start(self) -> None:
        self.bar = tqdm(total=self.total, initial=self.num_timesteps, unit="step",
                        desc="pcc train", disable=self.disable, dynamic_ncols=True)

    def _on_step(self) -> bool:
        assert self.bar is not None
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        assert self.bar is not None
        self.bar.close()


class RolloutStats(BaseCallback):
    """Goal/collision/intervention rates and throughput per rollout, logged and saved.

    After every rollout one row is appended to ``history`` and written to ``path`` (JSON list),
    and the same figures go to the SB3 logger (TensorBoard) under ``pcc/``. Rows: ``timesteps``
    (SB3), ``wall_time_s`` (cumulative over resumed sessions), ``agent_steps``, ``env_steps``,
    ``agent_episodes`` finished in the rollout, ``goal_rate``, ``collision_rate`` (fractions of
    those episodes; ``None`` when none finished), ``mean_return``, ``mean_length``,
    ``intervention_rate`` and ``mean_correction_norm`` (per real agent-step; ``None`` without
    the filter) and ``rollout_agent_steps_per_s`` (env collection only, policy inference
    included, PPO update excluded).

    Args:
        path: where the history is written.
        history: rows of earlier sessions to continue (resume).
    """

    def __init__(self, path: Path, history: list[dict[str, Any]] | None = None) -> None:
        super().__init__()
        self.path = path
        self.history = list(history or [])
        self._wall_offset = self.history[-1]["wall_time_s"] if self.history else 0.0
        self._session_start = time.perf_counter()
        self._reset_window(agent_steps=0)

    def _reset_window(self, agent_steps: int) -> None:
        self._goals: list[bool] = []
        self._collisions: list[bool] = []
        self._returns: list[float] = []
        self._lengths: list[int] = []
        self._interventions: list[bool] = []
        self._corrections: list[float] = []
        self._rollout_start = time.perf_counter()
        self._rollout_agent_steps = agent_steps

    def _agent_steps(self) -> int:
        return int(getattr(self.training_env, "agent_steps", 0))

    def _on_training_start(self) -> None:
        self._session_start = time.perf_counter()

    def _on_rollout_start(self) -> None:
        self._reset_window(self._agent_steps())

    def _on_step(self) -> bool:
        for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
            if info.get("padded"):
                continue
            readout = filter_readout(info)
            if readout is not None:
                self._interventions.append(readout.intervened)
                self._corrections.append(readout.correction_norm)
            if done and "episode" in info:
                self._goals.append(bool(info.get("goal_reached", False)))
                self._collisions.append(bool(info.get("collided", False)))
                self._returns.append(info["episode"]["r"])
                self._lengths.append(info["episode"]["l"])
        return True

    def _on_rollout_end(self) -> None:
        elapsed = time.perf_counter() - self._rollout_start
        env = self.training_env
        row = {
            "timesteps": self.num_timesteps,
            "wall_time_s": self._wall_offset + time.perf_counter() - self._session_start,
            "agent_steps": int(getattr(env, "agent_steps", 0)),
            "env_steps": int(getattr(env, "env_steps", 0)),
            "agent_episodes": len(self._goals),
            "goal_rate": _mean(self._goals),
            "collision_rate": _mean(self._collisions),
            "mean_return": _mean(self._returns),
            "mean_length": _mean(self._lengths),
            "intervention_rate": _mean(self._interventions),
            "mean_correction_norm": _mean(self._corrections),
            "rollout_agent_steps_per_s": (self._agent_steps() - self._rollout_agent_steps)
            / max(elapsed, 1e-9),
        }
        self.history.append(row)
        for key in ("goal_rate", "collision_rate", "mean_return", "intervention_rate",
                    "mean_correction_norm", "rollout_agent_steps_per_s"):
            if row[key] is not None:
                self.logger.record(f"pcc/{key}", row[key])
        self.path.write_text(dumps(self.history, indent=1))

    def _on_training_end(self) -> None:
        self.path.write_text(dumps(self.history, indent=1))


def _mean(values: list) -> float | None:
    return float(np.mean(values)) if values else None
