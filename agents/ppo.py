"""``PPOPolicy``: a saved stable-baselines3 PPO model as a nominal multi-agent :class:`Policy`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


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

    Only the observations are used (``env`` is ignored); all present agents are evaluated in
    one batch. The observation and action spaces must match the ones the model was trained on.
    """

    def __init__(self, path: str | Path, deterministic: bool = True, device: str = "cpu") -> None:
        from stable_baselines3 import PPO

        self.path = resolve_model_path(path)
        self.deterministic = deterministic
        self.model = PPO.load(self.path, device=device)

    def reset(self, seed: int | None = None) -> None:
        """Re-seed the action sampling (only matters with ``deterministic=False``)."""
        if seed is not None and not self.deterministic:
            self.model.set_random_seed(seed)

    def act(self, observations: dict[str, np.ndarray], env: Any = None) -> dict[str, np.ndarray]:
        if not observations:
            return {}
        agents = list(observations)
        batch = np.stack([np.asarray(observations[agent]) for agent in agents])
        actions, _ = self.model.predict(batch, deterministic=self.deterministic)  # clipped to Box
        return dict(zip(agents, actions.astype(np.float32), strict=True))
