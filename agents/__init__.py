"""Nominal policies: goal-seeking, PPO-backed and the MPC-only baseline.

``GoalSeeking`` and ``MPCOnly`` are imported on first access, so ``import agents.ppo`` does not
build CasADi solvers.
"""

from __future__ import annotations

import importlib
from typing import Any

from agents.policy import Policy

_LAZY = {"GoalSeeking": "agents.goal_seeking", "MPCOnly": "agents.mpc_only"}

__all__ = ["GoalSeeking", "MPCOnly", "Policy"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'agents' has no attribute {name!r}")
