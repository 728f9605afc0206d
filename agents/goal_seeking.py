"""``GoalSeeking``: the nominal controller that drives every robot straight to its goal.

It knows nothing about other robots (that is the safety filter's job): it applies
:func:`pcc_envs.scripted.goal_seeking_inputs` (unicycle: turn towards the goal and drive;
quadrotor: PD position loop to thrust and body rates) to each robot's belief mean.

Ground robots (``Kinematics.drives_around_obstacles``) with ``route_around_obstacles`` (default)
aim along the shortest route around the static obstacles and the robots that are done (they
stay where they stopped) wherever the straight way to the goal passes one's keep-out disc, and
straight at the goal elsewhere (:class:`agents.routing.Router`, planned on the believed centres
once per goal and layout; a robot that finishes changes the layout). The policy keeps its
routes, so use one instance per episode (``reset`` between episodes). Why routes: a filter can
only stop a robot that heads into an obstacle; without a route, a robot whose goal lies behind
one turns back into it after every avoidance.

``keep_right`` (m) optionally aims at a point to the right of the goal, offset perpendicular to
the horizontal direction of travel by ``keep_right * min(1, distance / 2 m)``, so paths bow to
the right and vanish into the goal. In symmetric encounters (swaps) every robot then passes the
others on the same side, like traffic in a roundabout; with ``keep_right = 0`` (default) robots
head straight at their goals and a safety filter can only stop them when they meet head-on.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.routing import Router
from pcc_envs.scripted import goal_seeking_inputs


class GoalSeeking:
    """Goal-seeking nominal policy (the :class:`agents.policy.Policy` protocol).

    Args:
        keep_right: lateral offset of the aim point (m, >= 0), see the module docstring.
        route_around_obstacles: ground robots aim along routes around static obstacles
            (module docstring); ``False``: straight at the goal, whatever is in the way.
    """

    def __init__(self, keep_right: float = 0.0, route_around_obstacles: bool = True):
        if not keep_right >= 0:
            raise ValueError(f"keep_right must be >= 0 m, got {keep_right}")
        if not isinstance(route_around_obstacles, bool):
            raise ValueError(f"route_around_obstacles must be true or false, "
                             f"got {route_around_obstacles!r}")
        self.keep_right = float(keep_right)
        self.route_around_obstacles = route_around_obstacles
        self.router = Router()

    def reset(self, seed: int | None = None) -> None:
        """Forget the routes of the last episode (its goals and obstacles)."""
        self.router.reset()

    def act(self, observations: dict[str, np.ndarray], env: Any) -> dict[str, np.ndarray]:
        """Actions (env action units) for every agent in ``observations``."""
        agents = list(observations)
        if not agents:
            return {}
        base = env.unwrapped
        means = np.array([base.belief(a).mean for a in agents])
        goals = np.array([base.goal(a) for a in agents])
        if self.route_around_obstacles and base.model.kinematics.drives_around_obstacles:
            goals = self.router.aims(base, means, goals)
        inputs = self.inputs(base.model, means, goals)
        return dict(zip(agents, base.input_to_action(inputs), strict=True))

    def inputs(self, model: Any, means: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Physical inputs ``(n, nu)`` for belief means ``(n, nx)`` and goals ``(n, d)``."""
        return goal_seeking_inputs(model, means, self.aim_points(model, means, goals))

    def aim_points(self, model: Any, means: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Goals shifted ``keep_right`` to the right of the horizontal travel direction."""
        if self.keep_right == 0:
            return goals
        delta = goals[:, :2] - means[:, :2]
        distance = np.linalg.norm(delta, axis=1, keepdims=True)
        right = np.column_stack([delta[:, 1], -delta[:, 0]]) / np.maximum(distance, 1e-9)
        aim = goals.astype(float).copy()
        aim[:, :2] += self.keep_right * np.minimum(1.0, distance / 2.0) * right
        return aim
