"""Route-following goal observations for learned policies (ground robots).

A policy that sees the straight goal vector (the observation blocks ``goal`` and
``goal_direction``, :mod:`pcc_envs.observations`) and its ``k_nearest`` neighbours cannot
tell the way around a cluster of obstacles: with many obstacles it drives into a pocket and
wanders there until the episode ends. The goal-seeking nominal and the MPC-only expert aim
along the routes of :class:`agents.routing.Router` instead. :func:`routed_observations` gives
a policy the same information: for every live ground robot whose straight way is blocked it
replaces those two blocks by the vector (body frame, m) and unit direction to the robot's
aim point on its route; everywhere else the observation is unchanged (the aim is the goal).

:class:`RoutedGoals` applies it inside an env (``pcc train`` with ``route_observations``, for
PPO and for the demonstrations), and :class:`agents.ppo.PPOPolicy` applies it to the
observations it is given when its model was trained so, with a router of its own, so a
deployed policy sees what it saw in training. Routes are kept per episode: reset the wrapper
(or the policy) between episodes. Models without ``drives_around_obstacles`` (quadrotors) are
left alone.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pettingzoo.utils import BaseParallelWrapper

from agents.routing import Router
from pcc_envs.observations import observation_layout, unit_rows


def routed_observations(observations: dict[str, np.ndarray], env: Any,
                        router: Router) -> dict[str, np.ndarray]:
    """``observations`` with the goal blocks of every live, blocked ground robot pointing at
    its aim point on ``router``'s route (module docstring); a new dict, inputs unchanged."""
    base = env.unwrapped
    kinematics = base.model.kinematics
    agents = [agent for agent in observations if agent in base.agents]  # live, env order
    if not agents or not kinematics.drives_around_obstacles:
        return observations
    means = np.array([base.belief(agent).mean for agent in agents])
    goals = np.array([base.goal(agent) for agent in agents]).reshape(len(agents), -1)
    aims = router.aims(base, means, goals)
    rerouted = np.flatnonzero(np.any(aims != goals, axis=1))
    if not len(rerouted):
        return observations
    d = kinematics.position_dim
    body = kinematics.world_to_body(means[rerouted],
                                    (aims[rerouted] - means[rerouted, :d])[:, None, :])[:, 0]
    direction = unit_rows(body)
    layout = observation_layout(base.config.model, base.config.k_nearest)
    routed = dict(observations)
    for row, k in enumerate(rerouted):
        agent = agents[k]
        obs = np.array(observations[agent], dtype=np.float32)
        obs[layout["goal"]] = body[row]
        obs[layout["goal_direction"]] = direction[row]
        routed[agent] = obs
    return routed


class RoutedGoals(BaseParallelWrapper):
    """A ParallelEnv whose observations are :func:`routed_observations` (rewards, goals and
    everything else unchanged); the router is reset with the env."""

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self.router = Router()

    def reset(self, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        observations, infos = self.env.reset(seed=seed, options=options)
        self.router.reset()
        return routed_observations(observations, self.env, self.router), infos

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        return (routed_observations(observations, self.env, self.router), rewards,
                terminations, truncations, infos)
