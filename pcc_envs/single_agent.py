"""Gymnasium single-agent navigation: one controlled robot among scripted uncertain robots.

Registered on ``import pcc_envs`` as ``pcc_envs/UnicycleNav-v0`` and ``pcc_envs/QuadrotorNav-v0``.
The controlled robot is ``robot_0`` of a :class:`~pcc_envs.multi_robot.MultiRobotEnv` (default:
``random`` scenario, 3 robots, 2 obstacles; any :class:`~pcc_envs.config.EnvConfig` field can be
passed to ``gymnasium.make``); the other robots follow
:func:`pcc_envs.scripted.goal_seeking_inputs` on their own beliefs and stop (frozen) when they
reach their goal or collide. Observation, action, reward and ``info`` are those of ``robot_0``;
the episode ends when ``robot_0`` terminates or at ``max_steps``.

The safety-filter accessors are those of the multi-robot env for ``robot_0`` (no agent
argument): ``belief()``, ``goal()``, ``neighbour_predictions(horizon)``,
``publish_plan(means, covs)``, plus ``model``, ``robot_radius``, ``dt``, ``action_to_input``,
``input_to_action``; ``parallel_env`` and ``agent`` give the full multi-robot contract.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from pcc_envs.multi_robot import MultiRobotEnv
from pcc_envs.multi_robot_v0 import parallel_env
from pcc_envs.predictions import Belief, Neighbour
from pcc_envs.scripted import goal_seeking_inputs

_DEFAULTS = {"scenario": "random", "n_agents": 3, "n_obstacles": 2}


class SingleRobotNavEnv(gym.Env):
    """One controlled robot (``robot_0``) among scripted robots and static obstacles."""

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(self, model: str = "unicycle", render_mode: str | None = None, **config):
        self.parallel_env: MultiRobotEnv = parallel_env(
            model=model, render_mode=render_mode, **{**_DEFAULTS, **config}
        )
        self.agent = self.parallel_env.possible_agents[0]
        self.render_mode = render_mode
        self.observation_space = self.parallel_env.observation_space(self.agent)
        self.action_space = self.parallel_env.action_space(self.agent)
        self.model = self.parallel_env.model
        self.robot_radius = self.parallel_env.robot_radius
        self.dt = self.parallel_env.dt

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        """Reset; the multi-robot env is seeded from ``self.np_random`` (so from ``seed``)."""
        super().reset(seed=seed)
        inner_seed = int(self.np_random.integers(2**63 - 1))
        observations, infos = self.parallel_env.reset(seed=inner_seed, options=options)
        return observations[self.agent], infos[self.agent]

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        env = self.parallel_env
        if self.agent not in env.agents:
            raise RuntimeError("the episode is over (robot_0 is done); call reset()")
        actions = {self.agent: action}
        scripted = [a for a in env.agents if a != self.agent]
        if scripted:
            means = np.array([env.belief(a).mean for a in scripted])
            goals = np.array([env.goal(a) for a in scripted])
            inputs = goal_seeking_inputs(self.model, means, goals)
            actions.update(zip(scripted, env.input_to_action(inputs), strict=True))
        observations, rewards, terminations, truncations, infos = env.step(actions)
        a = self.agent
        return observations[a], rewards[a], terminations[a], truncations[a], infos[a]

    def render(self) -> np.ndarray | None:
        return self.parallel_env.render()

    def close(self) -> None:
        self.parallel_env.close()

    # ------------------------------------------------------------- accessors of robot_0
    def action_to_input(self, action: np.ndarray) -> np.ndarray:
        return self.parallel_env.action_to_input(action)

    def input_to_action(self, u: np.ndarray) -> np.ndarray:
        return self.parallel_env.input_to_action(u)

    def belief(self) -> Belief:
        return self.parallel_env.belief(self.agent)

    def goal(self) -> np.ndarray:
        return self.parallel_env.goal(self.agent)

    def neighbour_predictions(self, horizon: int) -> list[Neighbour]:
        return self.parallel_env.neighbour_predictions(self.agent, horizon)

    def publish_plan(self, means: np.ndarray, covs: np.ndarray) -> None:
        self.parallel_env.publish_plan(self.agent, means, covs)


def register_envs() -> None:
    """Register ``pcc_envs/UnicycleNav-v0`` and ``pcc_envs/QuadrotorNav-v0`` (idempotent)."""
    for env_id, model in (("UnicycleNav-v0", "unicycle"), ("QuadrotorNav-v0", "quadrotor")):
        full_id = f"pcc_envs/{env_id}"
        if full_id not in gym.registry:
            gym.register(
                id=full_id,
                entry_point="pcc_envs.single_agent:SingleRobotNavEnv",
                kwargs={"model": model},
            )
