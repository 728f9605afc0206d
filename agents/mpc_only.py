"""``MPCOnly``: the chance-constrained MPC tracking the goal itself (the paper's set-up).

Every robot plans with :meth:`safety_filter.filter.SafetyFilter.plan_to_goal` (goal tracking
under the same chance constraints, fallback and report as the safety filter) against the
others' communicated plans (``coordination="simultaneous"``, as in the paper: the previous
step's; ``"sequential"``: this step's of the robots that planned before it,
:mod:`safety_filter.coordination`); after all robots have planned, each plan is published to
the env (``env.unwrapped.publish_plan``). Robots that plan simultaneously plan in one
:func:`safety_filter.filter.plan_together` call (the same numbers as one ``plan_to_goal`` call
each, with the work outside the solves shared). The per-agent reports of the last call are in
``last_infos``.

Ground robots (``Kinematics.drives_around_obstacles``) with ``route_around_obstacles``
(default) track the goal-seeking nominal's aim point instead of the goal wherever the straight
way to the goal is blocked (:class:`agents.routing.Router`): the MPC's horizon is too short to
find the way around an obstacle on its own, and a goal straight behind one holds the robot in
front of it. Use one instance per episode (``reset`` between episodes), as the routes are kept.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.routing import Router
from safety_filter.config import FilterConfig, make_config
from safety_filter.coordination import StepPlans
from safety_filter.filter import SafetyFilter, SolveInfo, plan_together


class MPCOnly:
    """Goal-tracking chance-constrained MPC policy (the :class:`agents.policy.Policy` protocol).

    Args:
        config: the MPC's options (:class:`~safety_filter.config.FilterConfig`); keyword
            ``filter_options`` override single fields. The robot radius and the process noise
            come from the env at the first ``act``.
        route_around_obstacles: ground robots track routes around static obstacles (module
            docstring); ``False``: the goal itself, whatever is in the way (the paper's MPC).
    """

    def __init__(self, config: FilterConfig | None = None, route_around_obstacles: bool = True,
                 **filter_options: Any):
        if not isinstance(route_around_obstacles, bool):
            raise ValueError(f"route_around_obstacles must be true or false, "
                             f"got {route_around_obstacles!r}")
        self.config = make_config(config, **filter_options)
        self.route_around_obstacles = route_around_obstacles
        self.router = Router()
        self.filters: dict[str, SafetyFilter] = {}
        self.last_infos: dict[str, SolveInfo] = {}

    def reset(self, seed: int | None = None) -> None:
        """Forget the previous plans and routes (the MPC is deterministic: ``seed`` is
        unused)."""
        self.router.reset()
        for safety_filter in self.filters.values():
            safety_filter.reset()
        self.last_infos = {}

    def act(self, observations: dict[str, np.ndarray], env: Any) -> dict[str, np.ndarray]:
        """Plan every agent in ``observations`` to its goal; publish the plans."""
        base = env.unwrapped
        agents = list(observations)
        goals = destinations = np.array([base.goal(a) for a in agents]).reshape(len(agents), -1)
        if agents and self.route_around_obstacles and \
                base.model.kinematics.drives_around_obstacles:
            means = np.array([base.belief(a).mean for a in agents])
            goals = self.router.aims(base, means, goals)
        actions, infos = {}, {}
        plans = StepPlans()
        filters = [self._filter(agent, base) for agent in agents]
        # simultaneous robots plan together (the same numbers as one call each)
        together = all(f.coordination == "simultaneous" for f in filters)
        for group in [range(len(agents))] if together else [[i] for i in range(len(agents))]:
            results = plan_together([
                (filters[i], base.belief(agents[i]), goals[i],
                 plans.neighbours(base, agents[i], filters[i].horizon), destinations[i])
                for i in group])
            for i, (u, info) in zip(group, results, strict=True):
                infos[agents[i]] = info
                actions[agents[i]] = np.clip(base.input_to_action(u), -1.0, 1.0)
                plans.add(agents[i], filters[i].coordination, info)
        for agent, info in infos.items():
            base.publish_plan(agent, info.plan_means, info.publish_covs)
        self.last_infos = infos
        return actions

    def _filter(self, agent: str, base: Any) -> SafetyFilter:
        if agent not in self.filters:
            self.filters[agent] = SafetyFilter.for_env(base, self.config)
        return self.filters[agent]
