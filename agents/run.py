"""``RunSpec``: which environment a run uses, whether the safety filter is in it, who drives.

One frozen spec serves training (stored in ``training.json``, so ``pcc evaluate`` defaults to the
training set-up), evaluation, the paper's experiments and the benchmarks. It is small, JSON
round-trippable (:meth:`RunSpec.to_dict` / :meth:`RunSpec.from_dict`) and picklable, so it is
what worker processes and Ray tasks receive; they build the env and the policy from it with
:meth:`RunSpec.make_env` and :meth:`RunSpec.make_policy`.

Environment options reach :class:`pcc_envs.config.EnvConfig` through one path,
:meth:`RunSpec.env_config`, which validates them when the spec is built.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from safety_filter.config import FilterConfig

BASELINES = ("goal_seeking", "mpc_only")
"""Named policies; any other ``policy`` is the path of a PPO model (zip or run directory)."""


@dataclass(frozen=True)
class RunSpec:
    """An environment, the chance-constrained MPC options and the policy of a run.

    Attributes:
        model: ``"unicycle"`` or ``"quadrotor"``.
        n_agents: robots (the ``crossing`` scenario has exactly 1).
        scenario: ``"swap"``, ``"crossing"`` or ``"random"`` (:mod:`pcc_envs.scenarios`).
        env_options: further :class:`pcc_envs.config.EnvConfig` fields (``max_steps``,
            ``measurement_noise_scale``, ``n_obstacles`` ...).
        filter: the chance-constrained MPC's options, or ``None`` for none. With
            ``policy="mpc_only"`` the MPC is the policy itself (every robot tracks its goal
            with it, the paper's set-up) and the env is left unwrapped; with any other policy
            the safety filter (:class:`safety_filter.wrappers.SafetyFilterWrapper`) sits inside
            the env and certifies every action.
        policy: ``"goal_seeking"`` (:class:`agents.goal_seeking.GoalSeeking`), ``"mpc_only"``
            (:class:`agents.mpc_only.MPCOnly`, ``FilterConfig()`` when ``filter`` is ``None``)
            or the path of a PPO model (:class:`agents.ppo.PPOPolicy`).
        keep_right: lateral aim offset of the goal-seeking policy (m).
        route_around_obstacles: the goal-seeking and MPC-only policies route ground robots
            around static obstacles (:mod:`agents.routing`); ``False``: straight at the goal.
        risk_samples: Monte Carlo draws per pair-step of the collision probability under the
            beliefs that :func:`agents.episode.run_episode` records (0: not measured).
    """

    model: str = "unicycle"
    n_agents: int = 4
    scenario: str = "random"
    env_options: Mapping[str, Any] = field(default_factory=dict)
    filter: FilterConfig | None = None
    policy: str = "goal_seeking"
    keep_right: float = 0.0
    route_around_obstacles: bool = True
    risk_samples: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.env_options, Mapping):
            raise ValueError(f"env_options: must be a mapping, got {self.env_options!r}")
        object.__setattr__(self, "env_options", dict(self.env_options))
        object.__setattr__(self, "policy", str(self.policy))
        if self.filter is not None and not isinstance(self.filter, FilterConfig):
            raise ValueError(f"filter: must be a FilterConfig or None, got {self.filter!r}")
        if not (isinstance(self.keep_right, int | float) and self.keep_right >= 0):
            raise ValueError(f"keep_right: must be >= 0 m, got {self.keep_right!r}")
        if not isinstance(self.route_around_obstacles, bool):
            raise ValueError(f"route_around_obstacles: must be true or false, "
                             f"got {self.route_around_obstacles!r}")
        if not isinstance(self.risk_samples, int) or self.risk_samples < 0:
            raise ValueError(f"risk_samples: must be an integer >= 0, got {self.risk_samples!r}")
        self.env_config()  # validates model, n_agents, scenario and env_options

    @property
    def filtered(self) -> bool:
        """Whether the safety filter wraps the env (a filter config and not MPC-only)."""
        return self.filter is not None and self.policy != "mpc_only"

    @property
    def mode(self) -> str:
        """``"mpc-only"``, ``"filter"`` or ``"nominal"`` (unfiltered) -- the experiments' names."""
        if self.policy == "mpc_only":
            return "mpc-only"
        return "filter" if self.filtered else "nominal"

    def env_config(self) -> Any:
        """The validated :class:`pcc_envs.config.EnvConfig` (``ValueError`` names the field)."""
        from pcc_envs.config import make_config

        return make_config(model=self.model, n_agents=self.n_agents, scenario=self.scenario,
                           **self.env_options)

    def make_env(self) -> Any:
        """A fresh PettingZoo env, inside the safety filter when :attr:`filtered`."""
        from pcc_envs.multi_robot import MultiRobotEnv

        env = MultiRobotEnv(self.env_config())
        if self.filtered:
            from safety_filter.wrappers import SafetyFilterWrapper

            env = SafetyFilterWrapper(env, self.filter, timings=True)
        return env

    def make_policy(self) -> Any:
        """A fresh :class:`agents.policy.Policy` for :attr:`policy`."""
        if self.policy == "goal_seeking":
            from agents.goal_seeking import GoalSeeking

            return GoalSeeking(keep_right=self.keep_right,
                               route_around_obstacles=self.route_around_obstacles)
        if self.policy == "mpc_only":
            from agents.mpc_only import MPCOnly

            return MPCOnly(self.filter or FilterConfig(),
                           route_around_obstacles=self.route_around_obstacles)
        from agents.ppo import PPOPolicy

        return PPOPolicy(self.policy)

    def replace(self, **changes: Any) -> RunSpec:
        """A copy with ``changes``: spec fields, :class:`FilterConfig` fields (applied to
        :attr:`filter`, which must not be ``None``) or ``EnvConfig`` fields (into
        :attr:`env_options`). Validated."""
        own = {f.name for f in fields(self)}
        filter_names = {f.name for f in fields(FilterConfig)}
        spec = {k: v for k, v in changes.items() if k in own}
        tuned = {k: v for k, v in changes.items() if k in filter_names and k not in own}
        env = {k: v for k, v in changes.items() if k not in own and k not in filter_names}
        if tuned:
            config = spec.get("filter", self.filter)
            if config is None:
                raise ValueError(f"{', '.join(tuned)}: the run has no filter to set them on")
            spec["filter"] = config.replace(**tuned)
        if env:
            spec["env_options"] = {**spec.get("env_options", self.env_options), **env}
        return replace(self, **spec)

    def describe(self) -> dict[str, Any]:
        """A flat, JSON-serialisable view: the spec fields, the filter fields (``None`` when no
        MPC runs), the mode and the effective ``max_steps`` and ``noise_scale``."""
        config = self.env_config()
        values: dict[str, Any] = {
            "model": self.model, "n_agents": self.n_agents, "scenario": self.scenario,
            "policy": self.policy, "mode": self.mode, "keep_right": self.keep_right,
            "route_around_obstacles": self.route_around_obstacles,
            "max_steps": config.max_steps, "noise_scale": config.measurement_noise_scale,
            "risk_samples": self.risk_samples, "env_options": json_safe(self.env_options),
        }
        mpc = self.filter or (FilterConfig() if self.policy == "mpc_only" else None)
        for f in fields(FilterConfig):
            values[f.name] = None if mpc is None else getattr(mpc, f.name)
        return values

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-serialisable dict (``filter`` nested, or ``None``)."""
        values = asdict(self)
        values["env_options"] = json_safe(dict(self.env_options))
        values["filter"] = None if self.filter is None else self.filter.to_dict()
        return values

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> RunSpec:
        """The inverse of :meth:`to_dict`; also reads the ``env`` entry of ``training.json``
        files written before the run spec (``options`` and a boolean ``filter`` with its
        fields beside it)."""
        values = dict(values)
        if isinstance(values.get("filter"), bool) or "options" in values:
            values = _from_legacy(values)
        config = values.get("filter")
        values["filter"] = None if config is None else FilterConfig.from_dict(config)
        return cls(**values)


def _from_legacy(values: dict[str, Any]) -> dict[str, Any]:
    """An old ``EnvSpec`` dict (model, n_agents, scenario, options, filter: bool, epsilon,
    method, margin, risk_allocation) as :meth:`RunSpec.to_dict` values."""
    tuned = {k: values.pop(k) for k in ("epsilon", "method", "margin", "risk_allocation")
             if k in values}
    tuned = {k: v for k, v in tuned.items() if v is not None}
    filtered = bool(values.pop("filter", False))
    values["env_options"] = values.pop("options", {})
    values["filter"] = tuned if filtered else None
    return values


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as ``None``, tuples and numpy values as lists and
    scalars, so that ``json.dumps(..., allow_nan=False)`` accepts it."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return json_safe(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def dumps(value: Any, **options: Any) -> str:
    """Strict JSON text of ``value`` (``NaN`` and ``Infinity`` become ``null``)."""
    return json.dumps(json_safe(value), allow_nan=False, **options)
