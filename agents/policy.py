"""The one small protocol every nominal policy implements."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    """A nominal multi-agent policy for a ``pcc_envs`` ParallelEnv.

    ``act`` maps the env's per-agent observations to per-agent actions in the env's action space
    (Box ``[-1, 1]^m``). ``env`` is the environment being acted in; policies that need beliefs or
    goals (goal-seeking, MPC-only) read them through the accessors of ``env.unwrapped``
    (``belief``, ``goal``, ``neighbour_predictions``), learned policies use only the observations.
    """

    def reset(self, seed: int | None = None) -> None:
        """Forget any internal state (warm starts, RNG) before an episode."""

    def act(self, observations: dict[str, np.ndarray], env: Any) -> dict[str, np.ndarray]:
        """Actions for every agent present in ``observations``."""


def act_together(policies: Sequence[Any], observations: Sequence[dict[str, np.ndarray]],
                 envs: Sequence[Any]) -> list[dict[str, np.ndarray]]:
    """``[p.act(o, env) for p, o, env in zip(policies, observations, envs)]`` for the policies
    of separate envs; policies of one class that has an ``act_together`` of this signature
    (e.g. :meth:`agents.mpc_only.MPCOnly.act_together`, which plans the robots of all envs
    together) act through it, with the same actions."""
    kind = type(policies[0]) if policies else None
    if len(policies) > 1 and all(type(p) is kind for p in policies) and hasattr(
            kind, "act_together"):
        return kind.act_together(policies, observations, envs)
    return [p.act(o, env) for p, o, env in zip(policies, observations, envs, strict=True)]
