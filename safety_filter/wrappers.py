"""Environment wrappers: make any policy probabilistically safe, and show the risk it runs.

* :class:`CollisionRiskWrapper` (PettingZoo) adds ``infos[agent]["collision_probability"]``:
  ``{neighbour name: P(overlap now)}`` from the current beliefs (robot EKF belief, neighbour
  belief or obstacle distribution), by ``method`` (default ``"exact"``), at ``reset`` and after
  every ``step``.
* :class:`SafetyFilterWrapper` (PettingZoo) filters every live agent's action through its own
  :class:`~safety_filter.filter.SafetyFilter` inside ``step``: all robots are certified on the
  same beliefs and neighbour predictions, then every robot's plan is published
  (``env.publish_plan``) so the others see it at the next step, then the env steps with the
  safe actions. ``infos[agent]["filter"]`` holds the fields of the agent's
  :class:`~safety_filter.filter.SolveInfo` as a dict; the risk readout above is added too.
* :class:`SafetyFilterGymWrapper` does the same for the single-agent Gymnasium envs
  (``pcc_envs/UnicycleNav-v0``, ``pcc_envs/QuadrotorNav-v0``): ``info["filter"]`` and
  ``info["collision_probability"]`` of the controlled robot.

The wrapped envs must provide the accessors of ``docs/architecture.md`` on ``env.unwrapped``.
Actions are the env's ``[-1, 1]^m`` box; the nominal action is clipped to the box before it is
filtered (the env would clip it anyway).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo.utils import BaseParallelWrapper

from safety_filter.config import FilterConfig
from safety_filter.filter import SafetyFilter, SolveInfo
from safety_filter.probability import collision_probability


def collision_risk(
    belief: Any, neighbours: Sequence[Any], robot_radius: float, method: str = "exact"
) -> dict[str, float]:
    """``{neighbour name: P(robot and neighbour spheres overlap)}`` at index 0 of the predictions.

    ``belief`` has ``mean``/``cov`` of the robot state; ``neighbours`` are ``pcc_envs``
    ``Neighbour`` predictions (their first entry is the current belief).
    """
    if not neighbours:
        return {}
    d = len(neighbours[0].means[0])
    probabilities = collision_probability(
        np.asarray(belief.mean)[None, :d],
        np.asarray(belief.cov)[None, :d, :d],
        np.array([n.means[0] for n in neighbours]),
        np.array([n.covs[0] for n in neighbours]),
        robot_radius,
        np.array([n.radius for n in neighbours]),
        method=method,
    )
    return {n.name: float(p) for n, p in zip(neighbours, np.atleast_1d(probabilities), strict=True)}


def _filter_action(
    safety_filter: SafetyFilter, base: Any, action: Any, belief: Any, neighbours: Any
) -> tuple[np.ndarray, SolveInfo]:
    """Filter one nominal action (action units) into a safe one."""
    nominal = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
    u_safe, info = safety_filter.certify_action(belief, base.action_to_input(nominal), neighbours)
    safe = np.clip(base.input_to_action(u_safe), -1.0, 1.0)
    return safe.astype(np.asarray(action).dtype, copy=False), info


class CollisionRiskWrapper(BaseParallelWrapper):
    """Adds ``infos[agent]["collision_probability"]`` (see the module docstring).

    Args:
        env: a ``pcc_envs`` ParallelEnv (or a wrapper of one).
        method: a :data:`safety_filter.probability.METHODS` name (default ``"exact"``).
    """

    def __init__(self, env: Any, method: str = "exact"):
        super().__init__(env)
        self.risk_method = method

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        observations, infos = self.env.reset(seed=seed, options=options)
        return observations, self._with_risk(infos)

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        return observations, rewards, terminations, truncations, self._with_risk(infos)

    def _with_risk(self, infos: dict[str, dict]) -> dict[str, dict]:
        base = self.env.unwrapped
        for agent, info in infos.items():
            info["collision_probability"] = collision_risk(
                base.belief(agent),
                base.neighbour_predictions(agent, 0),
                base.robot_radius,
                self.risk_method,
            )
        return infos


class SafetyFilterWrapper(CollisionRiskWrapper):
    """Filters every agent's action through a chance-constrained MPC (module docstring).

    Args:
        env: a ``pcc_envs`` ParallelEnv (or a wrapper of one).
        config: the filter options (:class:`~safety_filter.config.FilterConfig`); keyword
            ``filter_options`` (its field names: ``epsilon``, ``method``, ``margin``, ...)
            override single fields. The robot radius and the process noise come from the env.
        risk_method: probability method of the ``collision_probability`` readout.
    """

    def __init__(
        self,
        env: Any,
        config: FilterConfig | None = None,
        *,
        risk_method: str = "exact",
        **filter_options: Any,
    ):
        super().__init__(env, risk_method)
        self.filters = {
            agent: SafetyFilter.for_env(env, config, **filter_options)
            for agent in env.possible_agents
        }
        self.config = self.filters[env.possible_agents[0]].config if self.filters else config

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        for safety_filter in self.filters.values():
            safety_filter.reset()
        return super().reset(seed=seed, options=options)

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        base = self.env.unwrapped
        live = [agent for agent in base.agents if agent in actions]
        safe_actions, reports = dict(actions), {}
        for agent in live:
            safety_filter = self.filters[agent]
            safe_actions[agent], reports[agent] = _filter_action(
                safety_filter,
                base,
                actions[agent],
                base.belief(agent),
                base.neighbour_predictions(agent, safety_filter.horizon),
            )
        for agent, info in reports.items():  # publish after all robots are certified
            base.publish_plan(agent, info.plan_means, info.plan_covs)
        observations, rewards, terminations, truncations, infos = super().step(safe_actions)
        for agent, info in infos.items():
            if agent in reports:
                info["filter"] = reports[agent].as_dict()
        return observations, rewards, terminations, truncations, infos


class SafetyFilterGymWrapper(gym.Wrapper):
    """The safety filter for the single-agent envs (``pcc_envs/UnicycleNav-v0`` ...).

    Same arguments as :class:`SafetyFilterWrapper`; ``info["filter"]`` and
    ``info["collision_probability"]`` describe the controlled robot.
    """

    def __init__(
        self,
        env: gym.Env,
        config: FilterConfig | None = None,
        *,
        risk_method: str = "exact",
        **filter_options: Any,
    ):
        super().__init__(env)
        self.risk_method = risk_method
        self.filter = SafetyFilter.for_env(env, config, **filter_options)
        self.config = self.filter.config

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        self.filter.reset()
        observation, info = self.env.reset(**kwargs)
        return observation, self._with_risk(info)

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        base = self.env.unwrapped
        safe, report = _filter_action(
            self.filter,
            base,
            action,
            base.belief(),
            base.neighbour_predictions(self.filter.horizon),
        )
        base.publish_plan(report.plan_means, report.plan_covs)
        observation, reward, terminated, truncated, info = self.env.step(safe)
        info["filter"] = report.as_dict()
        return observation, reward, terminated, truncated, self._with_risk(info)

    def _with_risk(self, info: dict) -> dict:
        base = self.env.unwrapped
        info["collision_probability"] = collision_risk(
            base.belief(), base.neighbour_predictions(0), base.robot_radius, self.risk_method
        )
        return info
