"""Hyper-parameters of ``pcc train``: one validated dataclass, defaults in a JSON file.

The defaults live in ``train/configs/ppo_default.json`` (the single source of truth); a user file
passed with ``--config`` overrides any subset of its keys. A bad key or value raises
``ValueError`` whose message starts with the field name.

Sizes: a rollout holds ``n_steps * n_copies * n_agents`` transitions (one VecEnv slot per agent
of every env copy), of which the padding of finished agents is dropped before the update
(:mod:`train.masked_ppo`); ``batch_size`` is the minibatch size, ``checkpoint_freq`` is in SB3
timesteps (slot-steps, padding included).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

ACTIVATIONS = ("tanh", "relu")
RUN_FIELDS = ("model", "n_agents", "scenario", "k_nearest")
"""EnvConfig fields with one value per training run: the spaces, and the CLI's own options."""
_DEFAULTS = "configs/ppo_default.json"


@dataclass(frozen=True)
class TrainConfig:
    """PPO, network and VecEnv settings of a training run (all SI-free counts and rates).

    Attributes:
        n_copies: ParallelEnv copies stepped together (VecEnv slots = ``n_copies * n_agents``).
        subprocess: step every copy in its own worker process (pays off with the filter on).
        n_steps: steps per slot per rollout.
        batch_size: PPO minibatch size (transitions).
        n_epochs: passes over each rollout.
        learning_rate: Adam step size (constant).
        gamma: discount factor per step (``dt`` = 0.1 s, so 0.99 is a ~10 s horizon).
        gae_lambda: GAE(lambda) trade-off.
        clip_range: PPO ratio clip.
        ent_coef: entropy bonus weight.
        vf_coef: value-loss weight.
        max_grad_norm: gradient-norm clip.
        target_kl: early-stop an update's epochs above this KL; ``None`` = never.
        net_arch: hidden layer widths of the policy and (separately) the value network.
        activation: ``"tanh"`` or ``"relu"``.
        normalize_observations: standardise observations by their running moments inside the
            policy (:class:`agents.ppo.RunningObservationNorm`, saved with the model).
        log_std_init: initial log standard deviation of the Gaussian actions (in ``[-1, 1]``
            action units).
        torch_threads: torch intra-op threads (1 is fastest for these small networks).
        checkpoint_freq: SB3 timesteps between checkpoints.
        proximity_weight: training-only shaping penalty per step at contact with another robot
            or obstacle (:mod:`train.shaping`); 0 turns it off.
        proximity_distance: clearance (m) below which the shaping penalty starts.
        imitation_rounds: DAgger rounds of the MPC-only expert before PPO
            (:mod:`train.imitation`); 0 = start PPO from scratch.
        imitation_episodes: expert-labelled episodes per round.
        imitation_beta: round ``r`` executes the clone's action with probability
            ``1 - imitation_beta ** r`` per robot-step (round 0: the expert's).
        bc_epochs: behaviour-cloning passes over all data after each round.
        bc_batch_size, bc_learning_rate: minibatch and Adam step size of the cloning.
        bc_coef: weight of the behaviour-cloning steps on the demonstrations that follow each
            PPO update (:class:`train.masked_ppo.MaskedPPO`); 0 = none.
        bc_aux_batches: minibatches of those steps per PPO update.
        route_observations: the policy sees the goal blocks of its observation pointing along
            the routes around static obstacles (:mod:`agents.routed_goals`), in training, in
            the demonstrations and, through the flag saved with the model, when deployed.
        env: extra :class:`pcc_envs.config.EnvConfig` fields for the training env (e.g.
            ``{"max_steps": 300}``); ``model``, ``n_agents``, ``scenario`` come from the CLI.
        env_variants: domain randomisation over env copies: a list of further
            :class:`~pcc_envs.config.EnvConfig` fields, applied on top of ``env`` (e.g.
            ``[{"n_obstacles": 3}, {"n_obstacles": 6}]``). Env copy ``k`` uses variant
            ``k % len(env_variants)`` and demonstration episode ``i`` variant
            ``i % len(env_variants)``, so a policy sees every variant in every rollout. They
            must not set ``model``, ``n_agents``, ``scenario`` or ``k_nearest`` (the spaces
            and the CLI's options have one value per run); empty: every copy is the same env.
    """

    n_copies: int
    subprocess: bool
    n_steps: int
    batch_size: int
    n_epochs: int
    learning_rate: float
    gamma: float
    gae_lambda: float
    clip_range: float
    ent_coef: float
    vf_coef: float
    max_grad_norm: float
    target_kl: float | None
    net_arch: tuple[int, ...]
    activation: str
    normalize_observations: bool
    log_std_init: float
    torch_threads: int
    checkpoint_freq: int
    proximity_weight: float
    proximity_distance: float
    imitation_rounds: int = 0
    imitation_episodes: int = 60
    imitation_beta: float = 0.5
    bc_epochs: int = 30
    bc_batch_size: int = 256
    bc_learning_rate: float = 1e-3
    bc_coef: float = 0.0
    bc_aux_batches: int = 0
    route_observations: bool = False
    env: dict[str, Any] = field(default_factory=dict)
    env_variants: tuple[dict[str, Any], ...] = ()

    def __post_init__(self) -> None:
        for name in ("n_copies", "n_steps", "batch_size", "n_epochs", "torch_threads",
                     "checkpoint_freq", "imitation_episodes", "bc_epochs", "bc_batch_size"):
            _positive_int(name, getattr(self, name))
        for name in ("imitation_rounds", "bc_aux_batches"):
            _non_negative_int(name, getattr(self, name))
        for name in ("subprocess", "normalize_observations", "route_observations"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: must be true or false, got {getattr(self, name)!r}")
        for name in ("learning_rate", "clip_range", "max_grad_norm"):
            _real(name, getattr(self, name), low=0.0, low_open=True)
        _real("proximity_distance", self.proximity_distance, low=0.0, low_open=True)
        for name in ("ent_coef", "vf_coef", "proximity_weight"):
            _real(name, getattr(self, name), low=0.0)
        _real("bc_learning_rate", self.bc_learning_rate, low=0.0, low_open=True)
        _real("bc_coef", self.bc_coef, low=0.0)
        for name in ("gamma", "gae_lambda", "imitation_beta"):
            _real(name, getattr(self, name), low=0.0, high=1.0)
        if self.target_kl is not None:
            _real("target_kl", self.target_kl, low=0.0, low_open=True)
        _real("log_std_init", self.log_std_init)
        if not isinstance(self.net_arch, (list, tuple)) or not self.net_arch:
            raise ValueError(f"net_arch: must be a non-empty list of widths, got {self.net_arch!r}")
        for width in self.net_arch:
            _positive_int("net_arch", width)
        object.__setattr__(self, "net_arch", tuple(self.net_arch))
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation: unknown {self.activation!r}; valid: {ACTIVATIONS}")
        if not isinstance(self.env, dict):
            raise ValueError(f"env: must be a mapping of EnvConfig fields, got {self.env!r}")
        if not isinstance(self.env_variants, (list, tuple)) or not all(
                isinstance(variant, dict) for variant in self.env_variants):
            raise ValueError("env_variants: must be a list of mappings of EnvConfig fields, "
                             f"got {self.env_variants!r}")
        for variant in self.env_variants:
            fixed = sorted(set(variant) & set(RUN_FIELDS))
            if fixed:
                raise ValueError(f"env_variants: {fixed} have one value per training run; set them "
                                 f"with the CLI or in env, not per variant")
        object.__setattr__(self, "env_variants", tuple(dict(v) for v in self.env_variants))

    def ppo_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``stable_baselines3.PPO`` (without env, seed and logging)."""
        import torch

        activation = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[self.activation]
        arch = list(self.net_arch)
        policy_kwargs: dict[str, Any] = {"net_arch": {"pi": arch, "vf": arch},
                                         "activation_fn": activation,
                                         "log_std_init": self.log_std_init}
        if self.normalize_observations:
            from agents.ppo import RunningObservationNorm

            policy_kwargs["features_extractor_class"] = RunningObservationNorm
        return {
            "n_steps": self.n_steps,
            "batch_size": self.batch_size,
            "n_epochs": self.n_epochs,
            "learning_rate": self.learning_rate,
            "gamma": self.gamma,
            "gae_lambda": self.gae_lambda,
            "clip_range": self.clip_range,
            "ent_coef": self.ent_coef,
            "vf_coef": self.vf_coef,
            "max_grad_norm": self.max_grad_norm,
            "target_kl": self.target_kl,
            "policy_kwargs": policy_kwargs,
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready values (``load_config`` of a file holding them gives this config)."""
        values = asdict(self)
        values["net_arch"] = list(self.net_arch)
        values["env_variants"] = [dict(v) for v in self.env_variants]
        return values


def default_values() -> dict[str, Any]:
    """The documented defaults, read from the packaged ``ppo_default.json``."""
    return json.loads(resources.files("train").joinpath(_DEFAULTS).read_text())


def load_config(path: str | Path | None = None, **overrides: Any) -> TrainConfig:
    """The defaults, updated by the JSON file ``path`` (any subset of keys; a name of
    :func:`packaged_configs` also works), then ``overrides``.

    Raises:
        ValueError: naming the key, for an unknown key or an invalid value.
    """
    values = default_values()
    updates = dict(json.loads(_config_text(path))) if path is not None else {}
    updates.update(overrides)
    known = {f.name for f in fields(TrainConfig)}
    for key in updates:
        if key not in known:
            raise ValueError(f"{key}: unknown training configuration key; valid: {sorted(known)}")
    values.update(updates)
    return TrainConfig(**values)


def _positive_int(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}: must be an integer >= 1, got {value!r}")


def packaged_configs() -> list[str]:
    """Names of the configuration files shipped in ``train/configs`` (without ``.json``)."""
    return sorted(p.name[:-5] for p in resources.files("train").joinpath("configs").iterdir()
                  if p.name.endswith(".json"))


def _config_text(path: str | Path) -> str:
    """The file ``path``, or else the packaged ``train/configs/<path>.json`` (e.g.
    ``ppo_imitation``)."""
    if Path(path).is_file():
        return Path(path).read_text()
    name = str(path)
    if name in packaged_configs():
        return resources.files("train").joinpath(f"configs/{name}.json").read_text()
    raise FileNotFoundError(f"no configuration file {path} (packaged: {packaged_configs()})")


def _non_negative_int(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name}: must be an integer >= 0, got {value!r}")


def _real(name: str, value: object, low: float = -math.inf, high: float = math.inf,
          low_open: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if low_open else value >= low) and value <= high
    if not ok:
        bound = f"in {'(' if low_open else '['}{low}, {high}]"
        raise ValueError(f"{name}: must be a finite number {bound}, got {value!r}")
