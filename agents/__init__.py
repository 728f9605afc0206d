"""Nominal policies (goal-seeking, PPO-backed, the MPC-only baseline), the run spec and the one
episode loop.

``RunSpec`` (:mod:`agents.run`) says which env, filter and policy a run uses; ``run_episode``
(:mod:`agents.episode`) runs one seeded episode of it. Everything is imported on first access,
so importing one name does not pull in the others' dependencies (CasADi solvers, torch).
"""

from __future__ import annotations

import importlib
from typing import Any

from agents.policy import Policy

_LAZY = {
    "EpisodeRecord": "agents.episode",
    "GoalSeeking": "agents.goal_seeking",
    "MPCOnly": "agents.mpc_only",
    "PPOPolicy": "agents.ppo",
    "RunSpec": "agents.run",
    "run_episode": "agents.episode",
}

__all__ = ["EpisodeRecord", "GoalSeeking", "MPCOnly", "PPOPolicy", "Policy", "RunSpec",
           "run_episode"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'agents' has no attribute {name!r}")
