"""Nominal policies: goal-seeking, PPO-backed and the MPC-only baseline.

``GoalSeeking``, ``MPCOnly`` and ``PPOPolicy`` are imported on first access, so importing one
does not pull in the others' dependencies (CasADi solvers, torch).
"""

from __future__ import annotations

import importlib
from typing import Any

from agents.policy import Policy

_LAZY = {
    "GoalSeeking": "agents.goal_seeking",
    "MPCOnly": "agents.mpc_only",
    "PPOPolicy": "agents.ppo",
}

__all__ = ["GoalSeeking", "MPCOnly", "PPOPolicy", "Policy"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'agents' has no attribute {name!r}")
