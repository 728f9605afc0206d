"""Collision-probability methods, MPC constraint forms, the CasADi MPC and the safety filter.

The public API, imported lazily (CasADi problems are built only when a filter is used)::

    from safety_filter import (FilterConfig, SafetyFilter, SafetyFilterWrapper,
                               SafetyFilterGymWrapper, CollisionRiskWrapper,
                               collision_probability)
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "FilterConfig": "safety_filter.config",
    "SafetyFilter": "safety_filter.filter",
    "SolveInfo": "safety_filter.filter",
    "SafetyFilterWrapper": "safety_filter.wrappers",
    "SafetyFilterGymWrapper": "safety_filter.wrappers",
    "CollisionRiskWrapper": "safety_filter.wrappers",
    "collision_probability": "safety_filter.probability",
    "METHODS": "safety_filter.probability",
    "CONSTRAINT_METHODS": "safety_filter.constraints",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'safety_filter' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return __all__
