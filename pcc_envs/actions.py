"""Validation of the actions given to ``step``: one set of rules and messages for every env.

The multi-robot env, the single-agent env and the safety-filter wrappers all check actions
here, so a policy gets the same ``ValueError`` (naming the agent) whether it drives the bare env
or a wrapped one. An action is valid when it is a real (integer or float) array of shape
``(m,)`` with finite entries; values outside the ``[-1, 1]`` box are valid (the env clips and
counts them, the filter wrappers report them).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def check_action(agent: str, action: Any, dim: int) -> np.ndarray:
    """``action`` of ``agent`` as a float array ``(dim,)``; ``ValueError`` naming ``agent`` if
    it is not a finite real array of that shape (scalars and other shapes are never
    broadcast)."""
    try:
        array = np.asarray(action)
    except (TypeError, ValueError) as error:  # ragged nested sequences
        raise ValueError(
            f"action of {agent} must be a numeric array of shape ({dim},): {error}"
        ) from None
    if array.dtype.kind not in "iuf":
        raise ValueError(
            f"action of {agent} must be a numeric (integer or float) array of shape ({dim},); "
            f"got dtype {array.dtype}"
        )
    if array.shape != (dim,):
        raise ValueError(f"action of {agent} must have shape ({dim},); got {array.shape}")
    array = array.astype(float)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"action of {agent} is not finite (NaN/inf): {action}")
    return array


def stack_actions(
    actions: Any, live_agents: Sequence[str], known_agents: Any, dim: int
) -> np.ndarray:
    """The actions of ``live_agents`` stacked ``(len(live_agents), dim)`` (float).

    ``actions`` must be a mapping holding an action for every live agent and no agent outside
    ``known_agents`` (actions of known agents that are not live are ignored); every action is
    checked by :func:`check_action`. Raises ``ValueError`` on the first problem.
    """
    if not isinstance(actions, Mapping):
        raise ValueError(f"actions must be a dict {{agent: action}}, got {type(actions).__name__}")
    unknown = [a for a in actions if a not in known_agents]
    if unknown:
        raise ValueError(f"actions for unknown agents {sorted(map(str, unknown))}")
    missing = [a for a in live_agents if a not in actions]
    if missing:
        raise ValueError(f"missing actions for live agents {missing}")
    try:  # common case: every action valid, checked all at once
        arrays = [np.asarray(actions[a]) for a in live_agents]
    except (TypeError, ValueError):
        arrays = None
    if arrays is not None and all(a.shape == (dim,) and a.dtype.kind in "iuf" for a in arrays):
        stacked = np.array(arrays, dtype=float).reshape(len(live_agents), dim)
        if np.all(np.isfinite(stacked)):
            return stacked
    for agent in live_agents:  # raises with the first offending agent's name
        check_action(agent, actions[agent], dim)
    raise AssertionError("unreachable: check_action accepted every action")
