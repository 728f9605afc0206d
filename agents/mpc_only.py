"""``MPCOnly``: the chance-constrained MPC tracking the goal itself (the paper's set-up).

Every robot plans with :meth:`safety_filter.filter.SafetyFilter.plan_to_goal` (goal tracking
under the same chance constraints, fallback and report as the safety filter) against the
others' communicated plans (``coordination="simultaneous"``, as in the paper: the previous
step's; ``"sequential"``: this step's of the robots that planned before it,
:mod:`safety_filter.coordination`); after all robots have planned, each plan is published to
the env (``env.unwrapped.publish_plan``). Robots that plan simultaneously plan in one
:func:`safety_filter.filter.plan_together` call (the same numbers as one ``plan_to_goal`` call
each, with the work outside the solves shared), and so do the robots of several envs acting
through :meth:`MPCOnly.act_together` (episodes run side by side). The per-agent reports of the
last call are in ``last_infos``.

Ground robots (``Kinematics.drives_around_obstacles``) with ``route_around_obstacles``
(default) track the goal-seeking nominal's aim point instead of the goal wherever the straight
way to the goal is blocked (:class:`agents.routing.Router`): the MPC's horizon is too short to
find the way around an obstacle on its own, and a goal straight behind one holds the robot in
front of it. Use one instance per episode (``reset`` between episodes), as the routes are kept.
"""

from __future__ import annotations

from collections.abc import Sequence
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
        return MPCOnly.act_together([self], [observations], [env])[0]

    @staticmethod
    def act_together(policies: Sequence[MPCOnly], observations: Sequence[dict[str, np.ndarray]],
                     envs: Sequence[Any]) -> list[dict[str, np.ndarray]]:
        """``[p.act(o, env) for p, o, env in zip(policies, observations, envs)]``, the same
        actions and plans, for the policies of separate envs (episodes run side by side,
        :func:`agents.episode.run_episodes_together`): when every robot plans simultaneously,
        all robots of all envs plan in one :func:`~safety_filter.filter.plan_together` call;
        otherwise robot ``i`` of every env plans in round ``i``, after robots ``< i`` of its
        env (``coordination="sequential"``)."""
        acts = [_Acting(p, o, env) for p, o, env in zip(policies, observations, envs,
                                                         strict=True)]
        if all(act.simultaneous for act in acts):
            rounds = [[(act, i) for act in acts for i in range(len(act.agents))]]
        else:
            width = max((len(act.agents) for act in acts), default=0)
            rounds = [[(act, i) for act in acts if i < len(act.agents)] for i in range(width)]
        for members in rounds:
            results = plan_together([act.request(i) for act, i in members])
            for (act, i), result in zip(members, results, strict=True):
                act.take(i, *result)
        return [act.finish() for act in acts]

    def _filter(self, agent: str, base: Any) -> SafetyFilter:
        if agent not in self.filters:
            self.filters[agent] = SafetyFilter.for_env(base, self.config)
        return self.filters[agent]


class _Acting:
    """One :meth:`MPCOnly.act` in progress: its robots' goals, filters and plans so far."""

    def __init__(self, policy: MPCOnly, observations: dict[str, np.ndarray], env: Any) -> None:
        self.policy, self.base = policy, env.unwrapped
        self.agents = agents = list(observations)
        self.destinations = np.array([self.base.goal(a) for a in agents]).reshape(
            len(agents), -1)
        self.goals = self.destinations
        if agents and policy.route_around_obstacles and \
                self.base.model.kinematics.drives_around_obstacles:
            means = np.array([self.base.belief(a).mean for a in agents])
            self.goals = policy.router.aims(self.base, means, self.destinations)
        self.filters = [policy._filter(agent, self.base) for agent in agents]
        self.simultaneous = all(f.coordination == "simultaneous" for f in self.filters)
        self.plans = StepPlans()
        self.actions: dict[str, np.ndarray] = {}
        self.infos: dict[str, SolveInfo] = {}

    def request(self, i: int) -> tuple:
        """Robot ``i``'s :func:`~safety_filter.filter.plan_together` request."""
        agent, safety_filter = self.agents[i], self.filters[i]
        return (safety_filter, self.base.belief(agent), self.goals[i],
                self.plans.neighbours(self.base, agent, safety_filter.horizon),
                self.destinations[i])

    def take(self, i: int, u: np.ndarray, info: SolveInfo) -> None:
        """Robot ``i``'s plan: its action, and its plan for the robots after it."""
        agent = self.agents[i]
        self.infos[agent] = info
        self.actions[agent] = np.clip(self.base.input_to_action(u), -1.0, 1.0)
        self.plans.add(agent, self.filters[i].coordination, info)

    def finish(self) -> dict[str, np.ndarray]:
        """Publish every plan (after all robots planned); the actions."""
        for agent, info in self.infos.items():
            self.base.publish_plan(agent, info.plan_means, info.publish_covs)
        self.policy.last_infos = self.infos
        return self.actions
