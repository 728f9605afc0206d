"""The one small protocol every nominal policy implements."""

from __future__ import annotations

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
