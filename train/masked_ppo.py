"""PPO that trains only on real agent transitions, not on the padding of dead agent slots.

:class:`train.vec_env.ParallelVecEnv` pads the slot of an agent that has finished until its
whole env copy is done (see there). :class:`MaskedPPO` records, for every stored transition,
whether it came from a live agent (``ParallelVecEnv.acting_mask``) and samples minibatches from
those only, so padding never enters the policy, value or entropy losses nor the per-minibatch
advantage normalisation. Advantages of real transitions never bootstrap from padded steps:
the agent's last real step has ``done=True``.

The saved zip is a plain SB3 PPO file (the buffer class is not stored), loadable with
``stable_baselines3.PPO.load``; ``MaskedPPO.load`` restores the masking for further training.
With a VecEnv that has no ``acting_mask`` every transition counts, as in PPO.

Behaviour-cloning regularisation: after :meth:`MaskedPPO.set_demonstrations` every PPO update
is followed by ``batches`` Adam steps (the policy's optimiser and learning rate) on
``coef * mean((mu(o) - a_expert)^2)`` over random minibatches of the demonstrations, which keeps
a policy cloned from an expert (:mod:`train.imitation`) near it while PPO fine-tunes it. The
demonstrations are not saved with the model.
"""

from __future__ import annotations

from collections.abc import Callable, Generator

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import RolloutBufferSamples
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv

from agents.ppo import RunningObservationNorm
from train.copy_rollout import env_actions
from train.vec_env import ParallelVecEnv

_SAMPLED_ARRAYS = ("observations", "actions", "values", "log_probs", "advantages", "returns")


class MaskedRolloutBuffer(RolloutBuffer):
    """A ``RolloutBuffer`` with a validity flag per transition; ``get`` yields valid ones only.

    Attributes:
        valid: bool ``(buffer_size, n_envs)`` (flattened like the other arrays once sampled).
        mask_source: called at each ``add`` for the validity of that transition per env, or
            ``None`` (everything valid); set by :class:`MaskedPPO` during a rollout.
    """

    valid: np.ndarray
    mask_source: Callable[[], np.ndarray | None] | None = None

    def reset(self) -> None:
        super().reset()
        self.valid = np.ones((self.buffer_size, self.n_envs), dtype=bool)

    def add(self, *args, **kwargs) -> None:
        mask = self.mask_source() if self.mask_source is not None else None
        if mask is not None:
            self.valid[self.pos] = mask
        super().add(*args, **kwargs)

    @property
    def valid_fraction(self) -> float:
        """Fraction of the stored transitions that are real."""
        return float(self.valid.mean())

    def get(self, batch_size: int | None = None) -> Generator[RolloutBufferSamples, None, None]:
        assert self.full, "the rollout buffer must be full before sampling"
        if not self.generator_ready:
            for name in (*_SAMPLED_ARRAYS, "valid"):
                setattr(self, name, self.swap_and_flatten(getattr(self, name)))
            self.generator_ready = True
        # the global RNG on purpose: it is the one SB3's ``seed`` sets, as in RolloutBuffer.get
        indices = np.random.permutation(np.flatnonzero(self.valid))  # noqa: NPY002
        batch_size = batch_size or len(indices)
        for start in range(0, len(indices), batch_size):
            yield self._get_samples(indices[start:start + batch_size])


class MaskedPPO(PPO):
    """:class:`stable_baselines3.PPO` whose updates ignore padded transitions (see module)."""

    demonstrations: tuple[torch.Tensor, torch.Tensor] | None = None
    bc_coef: float = 0.0
    bc_batches: int = 0
    bc_batch_size: int = 256

    def _setup_model(self) -> None:
        self.rollout_buffer_class = MaskedRolloutBuffer
        super()._setup_model()

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "rollout_buffer_class", "demonstrations",
                "_bc_rng"]

    def set_demonstrations(self, observations: np.ndarray, actions: np.ndarray, coef: float,
                           batches: int, batch_size: int, seed: int) -> None:
        """Follow every PPO update by ``batches`` cloning steps (module docstring)."""
        self.demonstrations = (torch.as_tensor(observations, dtype=torch.float32),
                               torch.as_tensor(actions, dtype=torch.float32))
        self.bc_coef, self.bc_batches, self.bc_batch_size = float(coef), int(batches), batch_size
        self._bc_rng = np.random.default_rng(seed)

    def _behaviour_cloning_steps(self) -> None:
        if self.demonstrations is None or self.bc_coef <= 0 or self.bc_batches <= 0:
            return
        observations, actions = self.demonstrations
        self.policy.set_training_mode(True)
        losses = []
        for _ in range(self.bc_batches):
            idx = torch.as_tensor(self._bc_rng.integers(0, len(observations),
                                                        self.bc_batch_size))
            mean = self.policy.get_distribution(observations[idx]).distribution.mean
            loss = torch.mean((mean - actions[idx]) ** 2)
            self.policy.optimizer.zero_grad()
            (self.bc_coef * loss).backward()
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            losses.append(loss.item())
        self.policy.set_training_mode(False)
        self.logger.record("train/bc_loss", float(np.mean(losses)))

    def collect_rollouts(self, env: VecEnv, callback: BaseCallback,
                         rollout_buffer: RolloutBuffer, n_rollout_steps: int) -> bool:
        """SB3's rollout, or on a :class:`~train.vec_env.ParallelVecEnv` (itself, not
        wrapped) :meth:`_collect_copy_rollouts`; records which transitions are real."""
        if not isinstance(rollout_buffer, MaskedRolloutBuffer):
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        if isinstance(env, ParallelVecEnv) and not self.use_sde:
            collected = self._collect_copy_rollouts(env, callback, rollout_buffer,
                                                    n_rollout_steps)
        else:
            rollout_buffer.mask_source = lambda: getattr(env, "acting_mask", None)
            try:
                collected = super().collect_rollouts(env, callback, rollout_buffer,
                                                     n_rollout_steps)
            finally:
                rollout_buffer.mask_source = None
        self.logger.record("rollout/valid_fraction", rollout_buffer.valid_fraction)
        return collected

    def _collect_copy_rollouts(self, env: ParallelVecEnv, callback: BaseCallback,
                               rollout_buffer: MaskedRolloutBuffer, n_rollout_steps: int) -> bool:
        """SB3's ``collect_rollouts`` with every env copy running its part of the rollout where
        it lives (:mod:`train.copy_rollout`), then the parts put into the buffer step by step.

        The callbacks see SB3's per-step locals (``infos``, ``dones``, ``new_obs``,
        ``rewards``, ``actions``, ``clipped_actions``, ``values``, ``log_probs``) replayed after
        the copies are done, so ``training_env`` is then already at the rollout's end; a
        callback that stops training stops it at its step, as in SB3 (the copies have run on).
        """
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        rollout_buffer.reset()
        callback.on_rollout_start()
        parts = env.copy_rollouts(self.policy, n_rollout_steps, self._last_obs, self.gamma)

        def joined(name: str) -> np.ndarray:  # (n_steps, num_envs, ...) in slot order
            return np.concatenate([getattr(part, name) for part in parts], axis=1)

        observations, actions, rewards, dones, acted, values, log_probs = (
            joined(name) for name in ("observations", "actions", "rewards", "dones", "acted",
                                      "values", "log_probs"))
        for t in range(n_rollout_steps):
            infos = [info for part in parts for info in part.infos[t]]
            new_obs = (observations[t + 1] if t + 1 < n_rollout_steps
                       else np.concatenate([part.last_observation for part in parts]))
            self.num_timesteps += env.num_envs
            clipped_actions = env_actions(self.policy, actions[t])
            callback.update_locals({
                "infos": infos, "dones": dones[t], "new_obs": new_obs, "rewards": rewards[t],
                "actions": actions[t], "clipped_actions": clipped_actions,
                "values": values[t], "log_probs": log_probs[t], "n_steps": t, "env": env})
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones[t])
            rollout_buffer.valid[rollout_buffer.pos] = acted[t]
            rollout_buffer.add(observations[t], actions[t], rewards[t],
                               self._last_episode_starts, torch.as_tensor(values[t]),
                               torch.as_tensor(log_probs[t]))
            self._last_obs, self._last_episode_starts = new_obs, dones[t]
        with torch.no_grad():
            last_values = self.policy.predict_values(obs_as_tensor(self._last_obs, self.device))
        rollout_buffer.compute_returns_and_advantage(last_values=last_values,
                                                     dones=self._last_episode_starts)
        callback.update_locals({"values": last_values, "dones": self._last_episode_starts})
        callback.on_rollout_end()
        return True

    def train(self) -> None:
        """The PPO update, then the observation statistics of a
        :class:`~agents.ppo.RunningObservationNorm` extractor from this rollout's real
        transitions (so they stay fixed during a rollout and its update)."""
        super().train()
        self._behaviour_cloning_steps()
        extractor = self.policy.features_extractor
        buffer = self.rollout_buffer
        if isinstance(extractor, RunningObservationNorm) and isinstance(buffer,
                                                                        MaskedRolloutBuffer):
            extractor.update(buffer.observations[buffer.valid.ravel()])
