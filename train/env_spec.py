"""Which environment a run trains or evaluates in: model, agents, scenario, env options, filter.

An :class:`EnvSpec` is small, JSON-round-trippable (it is stored in ``training.json`` so that
``pcc evaluate`` defaults to the training set-up) and picklable, so ``spec.make`` serves as the
env factory of worker processes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from pettingzoo import ParallelEnv


@dataclass(frozen=True)
class EnvSpec:
    """A ``pcc_envs`` ParallelEnv, optionally inside the safety filter.

    Attributes:
        model: ``"unicycle"`` or ``"quadrotor"``.
        n_agents: robots per env.
        scenario: ``"random"``, ``"swap"`` or ``"crossing"``.
        options: further :class:`pcc_envs.config.EnvConfig` fields (e.g. ``max_steps``).
        filter: wrap the env in :class:`safety_filter.wrappers.SafetyFilterWrapper`, which
            replaces every agent's action by the certified one inside ``step``.
        epsilon: the filter's collision-probability bound per neighbour.
        method: the filter's constraint method (``safety_filter.constraints``).
        margin: the filter's soft robustness margin (m); ``None`` = the filter's default
            (``safety_filter.filter.SafetyFilter``, 0.2 m).
        risk_allocation: what ``epsilon`` bounds, ``"step"`` or ``"horizon"``
            (``safety_filter.filter.RISK_ALLOCATIONS``).
    """

    model: str = "unicycle"
    n_agents: int = 4
    scenario: str = "random"
    options: dict[str, Any] = field(default_factory=dict)
    filter: bool = False
    epsilon: float = 0.1
    method: str = "pcc_bound"
    margin: float | None = None
    risk_allocation: str = "step"

    def make(self) -> ParallelEnv:
        """A fresh env (raises ``ValueError`` naming the field on a bad configuration)."""
        import pcc_envs

        env = pcc_envs.parallel_env(model=self.model, n_agents=self.n_agents,
                                    scenario=self.scenario, **self.options)
        if self.filter:
            from safety_filter.wrappers import SafetyFilterWrapper

            options = {} if self.margin is None else {"margin": self.margin}
            env = SafetyFilterWrapper(env, epsilon=self.epsilon, method=self.method,
                                      risk_allocation=self.risk_allocation, **options)
        return env

    def replace(self, **changes: Any) -> EnvSpec:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> EnvSpec:
        return cls(**values)
