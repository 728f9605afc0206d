"""Training-only reward shaping: a penalty for coming close to other robots and obstacles.

The env's own reward penalises a collision only when it happens; a shared PPO policy trained on
it alone learns to drive to the goal but hardly to give way. :class:`ProximityPenalty`
subtracts, every step and per agent,

    weight * max(0, 1 - clearance / distance)

where ``clearance`` is the agent's true surface-to-surface gap to the nearest other robot or
obstacle (``infos[agent]["min_clearance"]`` of ``pcc_envs``, m), so the penalty grows linearly
from 0 at ``distance`` to ``weight`` at contact. Evaluation uses the env's reward untouched.
"""

from __future__ import annotations

import numpy as np

from safety_filter.lockstep import LockstepWrapper, Stepping, stepping


class ProximityPenalty(LockstepWrapper):
    """Subtract the proximity penalty above from every agent's reward.

    Args:
        env: a ``pcc_envs`` ParallelEnv or a wrapper of one (e.g. the safety filter).
        weight: penalty at contact, per step (reward units, > 0).
        distance: clearance at which the penalty starts (m, > 0).
    """

    def __init__(self, env, weight: float, distance: float) -> None:
        if not (weight > 0 and distance > 0):
            raise ValueError(f"weight and distance must be > 0, got {weight}, {distance}")
        super().__init__(env)
        self.weight = float(weight)
        self.distance = float(distance)

    def stepping(self, actions: dict[str, np.ndarray]) -> Stepping:
        observations, rewards, terminations, truncations, infos = yield from stepping(
            self.env, actions)
        shaped = {
            agent: reward - self.weight * max(
                0.0, 1.0 - infos[agent]["min_clearance"] / self.distance)
            for agent, reward in rewards.items()
        }
        return observations, shaped, terminations, truncations, infos
