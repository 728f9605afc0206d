"""Environment wrappers: make any policy probabilistically safe, and show the risk it runs.

* :class:`CollisionRiskWrapper` (PettingZoo) adds ``infos[agent]["collision_probability"]``:
  ``{neighbour name: P(overlap now)}`` from the current beliefs (the robot's and every other
  robot's EKF belief, the obstacle distributions), by ``method`` (default ``"exact"``), at
  ``reset`` and after every ``step``; all agents' pairs go through one vectorised
  :func:`~safety_filter.probability.collision_probability` call (:func:`collision_risks`).
* :class:`SafetyFilterWrapper` (PettingZoo) filters every live agent's action through its own
  :class:`~safety_filter.filter.SafetyFilter` inside ``step``, all or nothing: every action is
  validated, then every robot is certified on the same beliefs and neighbour predictions (each
  filter's state is snapshot first and restored if any robot's certification raises; with
  ``coordination="sequential"`` each robot also sees this step's plans of the robots
  certified before it, :mod:`safety_filter.coordination`; when every robot plans
  simultaneously they are certified together, :func:`~safety_filter.filter.certify_together`,
  the same numbers in fewer calls), then every robot's plan is
  published (``env.publish_plan``) so the others see it at the next step, then the env steps
  with the safe actions. A ``step`` that raises before the env steps
  leaves the env and every filter as they were, so retrying it gives the trajectory of a clean
  run. Both are :class:`~safety_filter.lockstep.LockstepWrapper` s: the steps of several such
  envs (env copies, episodes) can be taken together,
  :func:`safety_filter.lockstep.step_together`, with all their robots certified in one call
  per round and every env's step the same as its own.
* :class:`SafetyFilterGymWrapper` does the same for the single-agent Gymnasium envs
  (``pcc_envs/UnicycleNav-v0``, ``pcc_envs/QuadrotorNav-v0``).

Info keys added per filtered agent-step (the part the PettingZoo and Gymnasium determinism
checkers compare is deterministic: same seed and actions, same infos):

* ``"filter"``: the fields of the agent's :class:`~safety_filter.filter.SolveInfo` as a dict,
  without the wall-clock timings; ``correction_norm`` is ``||a_safe - a_requested||_2`` against
  the action the policy asked for (before clipping to the box).
* ``"filter_nominal_clipped"`` / ``"filter_nominal_clipped_total"``: components of the requested
  action outside the ``[-1, 1]`` box this step / since reset. The filter certifies the clipped
  action and the env receives in-box actions only, so the env's own ``action_clipped`` stays 0
  under the filter; these keys are where a policy asking for out-of-range actions shows.
* ``"filter_timing"`` (only with ``timings=True``): ``{"solve_time", "solve_cpu_time",
  "solves_time", "total_time"}`` of the SolveInfo (s).
* ``"collision_probability"`` (only with ``risk_readout=True``): the readout above.

Actions are validated with the bare env's rules and messages
(:func:`pcc_envs.actions.check_action`: a real array of shape ``(m,)`` with finite entries,
else a ``ValueError`` naming the agent); scalars and other shapes are never broadcast.

The wrapped envs must provide the accessors of ``docs/architecture.md`` on ``env.unwrapped``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo import ParallelEnv

from pcc_envs.actions import check_action, stack_actions
from safety_filter.config import FilterConfig
from safety_filter.coordination import StepPlans
from safety_filter.filter import SafetyFilter, SolveInfo
from safety_filter.lockstep import LockstepWrapper, Stepping, stepping
from safety_filter.probability import METHODS, collision_probability
from safety_filter.validation import check_method, vector_norm

TIMING_KEYS = ("solve_time", "solve_cpu_time", "solves_time", "total_time")
"""The wall-clock fields of :class:`~safety_filter.filter.SolveInfo`: moved from
``info["filter"]`` to ``info["filter_timing"]`` (with ``timings=True``), since they differ
between two otherwise identical runs."""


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


def collision_risks(
    env: Any, agents: Sequence[str], method: str = "exact"
) -> dict[str, dict[str, float]]:
    """:func:`collision_risk` of every agent of ``agents``, from the current beliefs, in one call.

    ``env`` is a ``pcc_envs`` multi-robot env (the unwrapped ``ParallelEnv``). For each agent:
    ``{name: P(overlap now)}`` over every other robot (its EKF belief, done robots included)
    and every obstacle (index 0 of ``neighbour_predictions``), in the order of
    ``neighbour_predictions``. All pairs of all agents are one
    :func:`~safety_filter.probability.collision_probability` call.
    """
    if not agents:
        return {}
    d = env.model.position_dim
    names = list(env.possible_agents)
    beliefs = [env.belief(name) for name in names]
    means = np.array([b.mean[:d] for b in beliefs])
    covs = np.array([b.cov[:d, :d] for b in beliefs])
    obstacles = [n for n in env.neighbour_predictions(agents[0], 0) if n.kind != "robot"]
    rows = np.array([names.index(a) for a in agents])
    n, k = len(names), len(obstacles)
    others = np.array([[j for j in range(n) if j != i] for i in rows], dtype=int).reshape(
        len(rows), n - 1
    )
    first = np.concatenate([np.repeat(rows, n - 1), np.repeat(rows, k)])
    if len(first) == 0:
        return {a: {} for a in agents}
    mu_other = means[others.ravel()]
    cov_other = covs[others.ravel()]
    radii = np.full(len(first), float(env.robot_radius))
    if k:
        mu_obstacle = np.array([o.means[0] for o in obstacles])
        cov_obstacle = np.array([o.covs[0] for o in obstacles])
        mu_other = np.concatenate([mu_other, np.tile(mu_obstacle, (len(rows), 1))])
        cov_other = np.concatenate([cov_other, np.tile(cov_obstacle, (len(rows), 1, 1))])
        radii[len(rows) * (n - 1):] = np.tile([o.radius for o in obstacles], len(rows))
    probabilities = np.atleast_1d(
        collision_probability(
            means[first], covs[first], mu_other, cov_other, env.robot_radius, radii,
            method=method,
        )
    )
    robot_p = probabilities[: len(rows) * (n - 1)].reshape(len(rows), n - 1).tolist()
    obstacle_p = probabilities[len(rows) * (n - 1):].reshape(len(rows), k).tolist()
    obstacle_names = [o.name for o in obstacles]
    result = {}
    for r, agent in enumerate(agents):
        risk = dict(zip((names[j] for j in others[r]), robot_p[r], strict=True))
        risk.update(zip(obstacle_names, obstacle_p[r], strict=True))
        result[agent] = risk
    return result


def _check_flag(name: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def _filter_infos(
    report: SolveInfo, requested: np.ndarray, safe: np.ndarray, clipped: int, total: int,
    timings: bool,
) -> dict[str, Any]:
    """The info entries of one filtered agent-step (module docstring)."""
    values = report.as_dict()
    timing = {key: values.pop(key) for key in TIMING_KEYS}
    values["correction_norm"] = vector_norm(safe - requested)
    infos = {
        "filter": values,
        "filter_nominal_clipped": clipped,
        "filter_nominal_clipped_total": total,
    }
    if timings:
        infos["filter_timing"] = timing
    return infos


def _action(base: Any, u_safe: np.ndarray) -> np.ndarray:
    """A certified physical input as an action (action units, in the box)."""
    return np.clip(base.input_to_action(u_safe), -1.0, 1.0)


class CollisionRiskWrapper(LockstepWrapper):
    """Adds ``infos[agent]["collision_probability"]`` (see the module docstring).

    Args:
        env: a ``pcc_envs`` ParallelEnv (or a wrapper of one).
        method: a :data:`safety_filter.probability.METHODS` name (default ``"exact"``).
    """

    def __init__(self, env: Any, method: str = "exact"):
        if not isinstance(env, ParallelEnv):
            raise ValueError(
                f"env must be a PettingZoo ParallelEnv (pcc_envs.parallel_env), got "
                f"{type(env).__name__}; for the Gymnasium envs use SafetyFilterGymWrapper"
            )
        super().__init__(env)
        self.risk_method = check_method(method, METHODS, "risk_method")
        self.risk_readout = True

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        observations, infos = self.env.reset(seed=seed, options=options)
        return observations, self._with_risk(infos)

    def stepping(self, actions: dict[str, np.ndarray]) -> Stepping:
        observations, rewards, terminations, truncations, infos = yield from stepping(
            self.env, actions)
        return observations, rewards, terminations, truncations, self._with_risk(infos)

    def _with_risk(self, infos: dict[str, dict]) -> dict[str, dict]:
        if self.risk_readout:
            risks = collision_risks(self.env.unwrapped, list(infos), self.risk_method)
            for agent, info in infos.items():
                info["collision_probability"] = risks[agent]
        return infos


class SafetyFilterWrapper(CollisionRiskWrapper):
    """Filters every agent's action through a chance-constrained MPC (module docstring).

    Args:
        env: a ``pcc_envs`` ParallelEnv (or a wrapper of one).
        config: the filter options (:class:`~safety_filter.config.FilterConfig`); keyword
            ``filter_options`` (its field names: ``epsilon``, ``method``, ``margin``, ...)
            override single fields. The robot radius and the process noise come from the env.
        risk_method: probability method of the ``collision_probability`` readout.
        risk_readout: add ``infos[agent]["collision_probability"]`` (default ``False``: it is
            diagnostics, one more probability evaluation per step, which training does not
            need; :class:`CollisionRiskWrapper` always adds it).
        timings: add ``infos[agent]["filter_timing"]`` (wall-clock; default ``False``).
    """

    def __init__(
        self,
        env: Any,
        config: FilterConfig | None = None,
        *,
        risk_method: str = "exact",
        risk_readout: bool = False,
        timings: bool = False,
        **filter_options: Any,
    ):
        super().__init__(env, risk_method)
        self.risk_readout = _check_flag("risk_readout", risk_readout)
        self.timings = _check_flag("timings", timings)
        self.filters = {
            agent: SafetyFilter.for_env(env, config, **filter_options)
            for agent in env.possible_agents
        }
        self.config = self.filters[env.possible_agents[0]].config if self.filters else config
        self._clipped_total = dict.fromkeys(env.possible_agents, 0)

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        for safety_filter in self.filters.values():
            safety_filter.reset()
        self._clipped_total = dict.fromkeys(self._clipped_total, 0)
        return super().reset(seed=seed, options=options)

    def stepping(self, actions: dict[str, np.ndarray]) -> Stepping:
        """The step of the module docstring as a generator
        (:class:`~safety_filter.lockstep.LockstepWrapper`): it yields the certification
        requests (all robots at once, or robot by robot with ``coordination="sequential"``)
        and is sent their results."""
        base = self.env.unwrapped
        live = list(base.agents)
        if not live:  # before reset (the env raises) or after the episode (empty dicts)
            return (yield from super().stepping(actions))
        requested = stack_actions(actions, live, base.possible_agents, base.model.input_dim)
        nominal = np.clip(requested, -1.0, 1.0)
        clipped = np.count_nonzero(nominal != requested, axis=1).tolist()
        filters = [self.filters[agent] for agent in live]
        snapshots = [safety_filter.snapshot() for safety_filter in filters]
        safe, reports = np.empty_like(nominal), []
        plans = StepPlans()
        try:  # certify all robots on the same beliefs (in turn: safety_filter.coordination) ...
            # simultaneous robots have their chance-constraint rows formed together
            together = all(f.coordination == "simultaneous" for f in filters)
            for group in [range(len(live))] if together else [[i] for i in range(len(live))]:
                results = yield [
                    (filters[i], base.belief(live[i]), base.action_to_input(nominal[i]),
                     plans.neighbours(base, live[i], filters[i].horizon), base.goal(live[i]))
                    for i in group]
                for i, (u_safe, report) in zip(group, results, strict=True):
                    safe[i] = _action(base, u_safe)
                    reports.append(report)
                    plans.add(live[i], filters[i].coordination, report)
        except BaseException:  # ... or none: every filter back to its state before the step
            for safety_filter, snapshot in zip(filters, snapshots, strict=True):
                safety_filter.restore(snapshot)
            raise
        for agent, report in zip(live, reports, strict=True):  # then publish every plan
            base.publish_plan(agent, report.plan_means, report.publish_covs)
        safe_actions = dict(zip(live, safe, strict=True))
        observations, rewards, terminations, truncations, infos = yield from super().stepping(
            safe_actions)
        for i, agent in enumerate(live):
            self._clipped_total[agent] += clipped[i]
            infos[agent].update(
                _filter_infos(
                    reports[i], requested[i], safe[i], clipped[i], self._clipped_total[agent],
                    self.timings,
                )
            )
        return observations, rewards, terminations, truncations, infos


class SafetyFilterGymWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """The safety filter for the single-agent envs (``pcc_envs/UnicycleNav-v0`` ...).

    Same arguments and info keys as :class:`SafetyFilterWrapper`, describing the controlled
    robot. A ``step`` that raises leaves the filter as it was.
    """

    def __init__(
        self,
        env: gym.Env,
        config: FilterConfig | None = None,
        *,
        risk_method: str = "exact",
        risk_readout: bool = False,
        timings: bool = False,
        **filter_options: Any,
    ):
        if not isinstance(env, gym.Env):
            raise ValueError(
                f"env must be a Gymnasium Env (gymnasium.make('pcc_envs/UnicycleNav-v0')), got "
                f"{type(env).__name__}; for the PettingZoo env use SafetyFilterWrapper"
            )
        gym.utils.RecordConstructorArgs.__init__(  # lets gymnasium.make(env.spec) rebuild it
            self, config=config, risk_method=risk_method, risk_readout=risk_readout,
            timings=timings, **filter_options,
        )
        super().__init__(env)
        self.risk_method = check_method(risk_method, METHODS, "risk_method")
        self.risk_readout = _check_flag("risk_readout", risk_readout)
        self.timings = _check_flag("timings", timings)
        self.filter = SafetyFilter.for_env(env, config, **filter_options)
        self.config = self.filter.config
        self._clipped_total = 0

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        self.filter.reset()
        self._clipped_total = 0
        observation, info = self.env.reset(**kwargs)
        return observation, self._with_risk(info)

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        base = self.env.unwrapped
        requested = check_action(getattr(base, "agent", "the agent"), action, base.model.input_dim)
        nominal = np.clip(requested, -1.0, 1.0)
        clipped = int(np.count_nonzero(nominal != requested))
        snapshot = self.filter.snapshot()
        try:
            u_safe, report = self.filter.certify_action(
                base.belief(), base.action_to_input(nominal),
                base.neighbour_predictions(self.filter.horizon), base.goal())
            safe = _action(base, u_safe)
            base.publish_plan(report.plan_means, report.publish_covs)
            observation, reward, terminated, truncated, info = self.env.step(safe)
        except BaseException:
            self.filter.restore(snapshot)
            raise
        self._clipped_total += clipped
        info.update(
            _filter_infos(report, requested, safe, clipped, self._clipped_total, self.timings)
        )
        return observation, reward, terminated, truncated, self._with_risk(info)

    def _with_risk(self, info: dict) -> dict:
        if not self.risk_readout:
            return info
        base = self.env.unwrapped
        parallel = getattr(base, "parallel_env", None)
        if parallel is not None and hasattr(base, "agent"):
            info["collision_probability"] = collision_risks(
                parallel, [base.agent], self.risk_method
            )[base.agent]
        else:
            info["collision_probability"] = collision_risk(
                base.belief(), base.neighbour_predictions(0), base.robot_radius, self.risk_method
            )
        return info
