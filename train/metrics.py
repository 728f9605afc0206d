"""Reading the safety filter's per-agent info entry, shared by training statistics and evaluation.

``SafetyFilterWrapper`` adds ``infos[agent]["filter"]`` to every filtered agent-step. A step is
an *intervention* when the filter says so (``intervened``) or, if it does not, when the
correction ``|a_safe - a_nominal|`` exceeds :data:`INTERVENTION_TOLERANCE` (in normalised
action units, the ``[-1, 1]^m`` Box).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

INTERVENTION_TOLERANCE = 1e-3


@dataclass(frozen=True)
class FilterReadout:
    """One filtered agent-step: whether the filter changed the action, and by how much."""

    intervened: bool
    correction_norm: float
    fallback: bool


def filter_readout(info: Mapping[str, Any]) -> FilterReadout | None:
    """The filter entry of one agent's info, or ``None`` when the step was not filtered."""
    entry = info.get("filter")
    if entry is None:
        return None
    correction = float(entry.get("correction_norm", 0.0))
    intervened = entry.get("intervened")
    if intervened is None:
        intervened = correction > INTERVENTION_TOLERANCE
    return FilterReadout(bool(intervened), correction, bool(entry.get("fallback", False)))
