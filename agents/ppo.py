"""``PPOPolicy``: a saved stable-baselines3 PPO model as a nominal multi-agent :class:`Policy`.

Also home of :class:`RunningObservationNorm`, the observation standardisation of the networks
``pcc train`` builds: it is part of the saved policy, so a model zip needs nothing else to act.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from agents.routed_goals import routed_observations
from agents.routing import Router


class RunningObservationNorm(BaseFeaturesExtractor):
    """SB3 features extractor: ``clip((obs - mean) / sqrt(var + 1e-8), -clip, +clip)``.

    ``mean``/``var`` are torch buffers (saved in the model zip) holding the running moments of
    every observation passed to :meth:`update`; before the first update the map is the
    identity. ``train.masked_ppo.MaskedPPO`` updates them with each rollout's real (not padded)
    observations after the PPO update, so the statistics stay fixed during a rollout and its
    update.

    Args:
        observation_space: a Box; observations are flattened.
        clip: bound of the standardised features.
    """

    def __init__(self, observation_space: spaces.Box, clip: float = 10.0) -> None:
        dim = int(np.prod(observation_space.shape))
        super().__init__(observation_space, features_dim=dim)
        self.clip = float(clip)
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros(()))

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        x = observations.flatten(start_dim=1)
        return ((x - self.mean) / torch.sqrt(self.var + 1e-8)).clamp(-self.clip, self.clip)

    @torch.no_grad()
    def update(self, observations: np.ndarray) -> None:
        """Merge the moments of a batch ``(n, *obs_shape)`` (Chan et al.'s parallel update)."""
        batch = torch.as_tensor(observations.reshape(len(observations), -1), dtype=torch.float64)
        if len(batch) == 0:
            return
        n, count = float(len(batch)), float(self.count)
        batch_mean, batch_var = batch.mean(0), batch.var(0, unbiased=False)
        if count == 0:
            mean, var = batch_mean, batch_var
        else:
            delta = batch_mean - self.mean.double()
            total = count + n
            mean = self.mean.double() + delta * n / total
            var = (self.var.double() * count + batch_var * n + delta**2 * count * n / total) / total
        self.mean.copy_(mean)
        self.var.copy_(var)
        self.count.fill_(count + n)


def resolve_model_path(path: str | Path) -> Path:
    """The model zip: ``path`` itself, or ``path/model.zip`` for a ``pcc train`` run directory.

    Raises:
        FileNotFoundError: if neither exists.
    """
    path = Path(path)
    candidate = path / "model.zip" if path.is_dir() else path
    if not candidate.is_file():
        raise FileNotFoundError(f"no SB3 model at {path} (expected a .zip or a directory "
                                "holding model.zip)")
    return candidate


class PPOPolicy:
    """One shared SB3 PPO network acting for every agent from its own observation.

    Args:
        path: a model zip or a ``pcc train`` run directory (its ``model.zip``).
        deterministic: act with the Gaussian's mean (default) instead of sampling.
        device: torch device for inference.
        torch_threads: torch intra-op threads during :meth:`act` (the process's setting is
            restored afterwards); ``None`` keeps the process's setting. One thread (default)
            suits these small networks: a batch of a few observations is too small to share,
            and on a busy machine more threads wait for each other at every layer.

    All present agents are evaluated in one batch. The observation and action spaces must
    match the ones the model was trained on. A model trained with ``route_observations``
    (:mod:`agents.routed_goals`; the flag is saved with the model as ``route_observations``)
    acts on :func:`~agents.routed_goals.routed_observations` of what it is given, which needs
    ``env``; otherwise only the observations are used.
    """

    def __init__(self, path: str | Path, deterministic: bool = True, device: str = "cpu",
                 torch_threads: int | None = 1) -> None:
        from stable_baselines3 import PPO

        if torch_threads is not None and (isinstance(torch_threads, bool) or
                                          not isinstance(torch_threads, int) or
                                          torch_threads < 1):
            raise ValueError(f"torch_threads must be a positive integer or None, "
                             f"got {torch_threads!r}")
        self.path = resolve_model_path(path)
        self.deterministic = deterministic
        self.torch_threads = torch_threads
        self.model = PPO.load(self.path, device=device)
        self.route_observations = bool(getattr(self.model, "route_observations", False))
        self.router = Router()

    def reset(self, seed: int | None = None) -> None:
        """Forget the episode's routes; re-seed the action sampling (only matters with
        ``deterministic=False``)."""
        self.router.reset()
        if seed is not None and not self.deterministic:
            self.model.set_random_seed(seed)

    def act(self, observations: dict[str, np.ndarray], env: Any = None) -> dict[str, np.ndarray]:
        if not observations:
            return {}
        if self.route_observations:
            if env is None:
                raise ValueError(f"{self.path}: the model was trained on routed observations "
                                 "(route_observations); act needs the env")
            observations = routed_observations(observations, env, self.router)
        agents = list(observations)
        batch = np.stack([np.asarray(observations[agent]) for agent in agents])
        threads = torch.get_num_threads()
        if self.torch_threads is not None:
            torch.set_num_threads(self.torch_threads)
        try:
            actions, _ = self.model.predict(batch, deterministic=self.deterministic)  # clipped
        finally:
            torch.set_num_threads(threads)
        return dict(zip(agents, actions.astype(np.float32), strict=True))
