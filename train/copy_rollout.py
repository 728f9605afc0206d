"""One env copy's share of a PPO rollout, collected where the copy lives with a copy of the policy.

:class:`train.masked_ppo.MaskedPPO` on a :class:`train.vec_env.ParallelVecEnv` does not step the
copies one step at a time from the learner: the copies run all ``n_steps`` of the rollout
where they live (:func:`collect_together`), choosing their robots' actions with the policy
they were sent, and the learner assembles the rollout buffer from the copies' parts. With
copies in worker processes or Ray actors the learner then exchanges one message per copy per
rollout instead of one per step, and the policy's forward passes run in the workers, beside the
env steps, instead of between them. The copies of one process step in lockstep, so that the
safety filter certifies all their robots in one call per step
(:mod:`safety_filter.lockstep`).

Sampling is per copy: copy ``k`` draws its actions from a torch random stream of its own
(``AgentSlots.sampling_state``, seeded by ``ParallelVecEnv.seed``), so a copy's rollout
depends only on its env, its stream and the policy, and the same seeds give the same rollouts
whether the copies run in this process, in subprocesses or on Ray actors, and in whatever order
they finish. The forward pass is the policy's own (``policy(obs)``, SB3's ``collect_rollouts``)
on the copy's ``n_agents`` rows, with the process-wide torch generator swapped for the copy's
stream around it; the truncation bootstrap (``r += gamma * V(terminal_obs)``) and the action
clipping are SB3's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.utils import obs_as_tensor

from safety_filter.lockstep import drive_together

if TYPE_CHECKING:
    from train.agent_slots import AgentSlots


@dataclass
class CopyRollout:
    """``n_steps`` transitions of one copy's ``n_agents`` slots (time-major arrays).

    Attributes:
        observations: the observation each action was chosen on, ``(n_steps, n_agents, *obs)``.
        actions: the sampled actions, before clipping to the action space (as SB3 stores them),
            ``(n_steps, n_agents, action_dim)``.
        rewards: float32 ``(n_steps, n_agents)``, truncated episodes bootstrapped with
            ``gamma * V(terminal_observation)``.
        dones, acted: bool ``(n_steps, n_agents)``: the VecEnv's ``dones`` and which
            transitions came from a live agent (``ParallelVecEnv.acting_mask``).
        values, log_probs: float32 ``(n_steps, n_agents)`` of the policy at each observation.
        infos: per step, the slots' infos.
        last_observation: the observation after the last step ``(n_agents, *obs)``.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    acted: np.ndarray
    values: np.ndarray
    log_probs: np.ndarray
    infos: list[list[dict[str, Any]]]
    last_observation: np.ndarray


def sampling_state(seed: int | None) -> torch.Tensor:
    """The initial state of a copy's sampling stream: from ``seed``, or fresh entropy."""
    generator = torch.Generator()
    if seed is None:
        generator.seed()
    else:
        generator.manual_seed(int(np.random.SeedSequence(seed).generate_state(1, np.uint64)[0]))
    return generator.get_state()


def env_actions(policy: BasePolicy, actions: np.ndarray) -> np.ndarray:
    """What SB3 sends the env for sampled ``actions``: unscaled from [-1, 1] for a squashing
    policy, else clipped to a ``Box`` action space (unchanged for other spaces)."""
    space = policy.action_space
    if not isinstance(space, spaces.Box):
        return actions
    if policy.squash_output:
        return policy.unscale_action(actions)
    return np.clip(actions, space.low, space.high)


def collect_together(copies: Sequence[AgentSlots], policy: BasePolicy, n_steps: int,
                     observations: Sequence[np.ndarray], gamma: float,
                     seeds: Sequence[int | None]) -> list[CopyRollout]:
    """Step every copy of ``copies`` (one process's) ``n_steps`` times from its observation
    with actions sampled from ``policy`` (module docstring), the copies in lockstep: at every
    step each copy samples its actions in turn, then all copies step together
    (:func:`safety_filter.lockstep.drive_together`: their robots' certifications are joined
    into one call, each copy's numbers its own), so every copy's rollout is the one it would
    collect alone. ``seeds[k]`` restarts copy ``k``'s sampling stream (else it goes on from
    the copy's last rollout; a copy never seeded starts from fresh entropy). An error of one
    copy's step is raised once every copy has taken that step."""
    for slots, seed in zip(copies, seeds, strict=True):
        if seed is not None or slots.sampling_state is None:
            slots.sampling_state = sampling_state(seed)
    policy.set_training_mode(False)
    parts = [_empty_rollout(policy, n_steps, observation) for observation in observations]
    current = list(observations)
    for t in range(n_steps):
        actions = [_sample(slots, policy, part, t, observation)
                   for slots, part, observation in zip(copies, parts, current, strict=True)]
        steps = drive_together([slots.stepping(env_actions(policy, a))
                                for slots, a in zip(copies, actions, strict=True)])
        for part, a, step in zip(parts, actions, steps, strict=True):
            _record(policy, part, t, a, step, gamma)
        current = [step[0] for step in steps]
    for part, observation in zip(parts, current, strict=True):
        part.last_observation = observation
    return parts


def _empty_rollout(policy: BasePolicy, n_steps: int, observation: np.ndarray) -> CopyRollout:
    shape = (n_steps, len(observation))
    return CopyRollout(
        observations=np.zeros((*shape, *observation.shape[1:]), dtype=observation.dtype),
        actions=np.zeros((*shape, get_action_dim(policy.action_space)), dtype=np.float32),
        rewards=np.zeros(shape, dtype=np.float32),
        dones=np.zeros(shape, dtype=bool),
        acted=np.zeros(shape, dtype=bool),
        values=np.zeros(shape, dtype=np.float32),
        log_probs=np.zeros(shape, dtype=np.float32),
        infos=[],
        last_observation=observation,
    )


def _sample(slots: AgentSlots, policy: BasePolicy, part: CopyRollout, t: int,
            observation: np.ndarray) -> np.ndarray:
    """The copy's actions at step ``t`` from its own sampling stream (values and log
    probabilities recorded in ``part``)."""
    part.observations[t] = observation
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.set_rng_state(slots.sampling_state)
        actions, values, log_probs = policy(obs_as_tensor(observation, policy.device))
        slots.sampling_state = torch.get_rng_state()
    n = len(observation)
    part.values[t] = values.cpu().numpy().reshape(n)
    part.log_probs[t] = log_probs.cpu().numpy().reshape(n)
    return actions.cpu().numpy()


def _record(policy: BasePolicy, part: CopyRollout, t: int, actions: np.ndarray,
            step: tuple, gamma: float) -> None:
    """Step ``t``'s transition of one copy, truncated episodes bootstrapped."""
    _, rewards, dones, infos, acted = step
    for i in np.flatnonzero(dones):
        info = infos[i]
        if (info.get("terminal_observation") is not None
                and info.get("TimeLimit.truncated", False)):
            terminal = policy.obs_to_tensor(info["terminal_observation"])[0]
            with torch.no_grad():
                rewards[i] += gamma * policy.predict_values(terminal)[0]
    part.actions[t] = actions.reshape(len(actions), -1)
    part.rewards[t], part.dones[t], part.acted[t] = rewards, dones, acted
    part.infos.append(infos)
