"""The safety filter: project a nominal command onto the chance-constrained safe set.

``SafetyFilter.certify_action(belief, u_nominal, neighbours)`` solves, for one robot and one
control step, the MPC of :mod:`safety_filter.mpc` with the filter cost
``||u_0 - u_nominal||^2_W + (small) plan terms`` and, for every neighbour ``j`` and planned step
``k = 1..N``, the constraint of the selected method, which guarantees

    P(robot sphere and neighbour sphere overlap at step k) <= epsilon

for the Gaussian beliefs used in the solve (robot: EKF covariance propagated along the previous
plan; neighbour: its communicated plan or prediction). By default ``epsilon`` is a per-step,
per-neighbour bound, not a bound over the whole horizon; ``risk_allocation="horizon"`` splits
it over the ``N`` planned steps (``epsilon / N`` each), which bounds the probability of an
overlap with that neighbour anywhere in the plan by ``epsilon`` (union bound);
``risk_allocation="episode"`` makes ``epsilon`` the probability that this robot has any
collision during the episode: every executed step's believed risk is charged to a budget and
each step is planned with the remaining budget spread over the remaining steps
(:mod:`safety_filter.risk`, derivation in ``docs/safety_filter.md``).

Beliefs over the horizon ("last loop", as in the paper): the robot's covariance is propagated by
the EKF prediction with the Jacobians ``A_k`` of the previous solve's linearisation (the
previous plan, shifted by one step), so covariances are numbers during a solve. With
``plan_uncertainty="replanning"`` (default) and a known measurement covariance the prediction
expects the pose to be measured at every step (:func:`pcc_envs.ekf.propagate_covariance`):
the row of planned step ``k`` uses the one-step covariance the robot will account with when
it gets there, so a plan that is feasible now stays feasible for the beliefs it predicts, and
the plan it publishes carries the measured re-planning deviation on top
(:mod:`safety_filter.replanning`). ``"open_loop"`` is the paper's
``P_{k+1} = A_k P_k A_k^T + Q`` without measurements, published as it is.

The constraint coefficients of each (step, neighbour) pair come from
:func:`safety_filter.constraints.constraint_coefficients` at the warm-start relative mean; each
row is scaled by the inverse norm of its gradient there, so constraint values and slacks are
approximately distances to the constraint boundary in metres.

Fallback (never raised, never NaN): when the solver fails or the plan needs a slack above
``slack_tolerance``, the filter applies the candidate plan with the least believed risk
(:mod:`safety_filter.fallback`): the MPC's own minimum-violation plan (``"recovery"``, it
moves away as far as the linearisation sees), the previous plan shifted by one step
(``"shifted_plan"``), the stop (``"brake"`` for the unicycle, ``"level_out"`` for the
quadrotor: decelerate to rest and turn body z back to vertical) or, for a unicycle at rest
facing what it is too close to, turning in place away from it (``"turn_away"``). Every step
reports the believed risk it ran (``SolveInfo.step_risk``) and, on a fallback, every
candidate's risk.

Every call reports a :class:`SolveInfo`; the plan it reports (and that the wrappers publish to
the other robots) is the one the robot follows.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, NamedTuple

import numpy as np

from pcc_envs.ekf import check_covariance, propagate_covariances, wrap_angle
from pcc_envs.models import RobotModel
from safety_filter import fallback as recovery
from safety_filter.config import FilterConfig, make_config
from safety_filter.constraints import (
    TABLE_EPSILONS,
    checked_covariance,
    pair_coefficients,
    plainly_valid_covariance,
)
from safety_filter.mpc import (
    RTI_SOLVERS,
    ChanceConstrainedMPC,
    CollisionParameters,
    CostParameters,
    MPCProblem,
    filter_cost,
    goal_cost,
)
from safety_filter.replanning import PlanDeviation
from safety_filter.risk import (
    RiskBudget,
    arrival_steps,
    plan_risk,
    reach_relevance,
    split_budget,
    step_risk,
)
from safety_filter.validation import vector_norm

_ACTIVE_TOLERANCE = 1e-4  # m: a row within this of its boundary (or with a multiplier) is active
_MIN_GRADIENT = 1e-3  # floor of the row-scaling gradient norm
_OVERSPEND_TOLERANCE = 1e-3  # relative: step risk above budget * (1 + this) is overspent
_COPIED_STATE = ("budget", "deviation")  # state objects a step updates (see snapshot)
_LIMIT_TOLERANCE = 0.1  # row units (rad, m, m/s): state-limit violation a fallback may plan

@dataclass(frozen=True)
class SolveInfo:
    """What one :meth:`SafetyFilter.certify_action` call did.

    Attributes:
        status: ``"ok"`` (the MPC plan is applied) or ``"fallback"``.
        solver_status: the solver's own return status (HPIPM: ``0`` = success).
        solve_time: wall time of the MPC solve, QP data and QP (s); with refinements, of the
            solve whose plan is kept (that of ``SafetyFilter.last_problem``).
        solve_cpu_time: its process CPU time (s), insensitive to other processes' load.
        solves_time: wall time of every MPC solve of the call, the first and each refinement
            (kept or not) (s): the call's time in the solver, against ``total_time``.
        total_time: wall time of the whole call, covariances and coefficients included (s; for
            robots certified together, :func:`certify_together`, with an even share of the
            calls they share).
        iterations: solver iterations (QP iterations for RTI; -1 if the solver does not say).
        max_slack: largest slack or constraint violation of the MPC solution (m, see the module
            docstring); 0 means every chance constraint holds at every planned step. It decides
            whether the filter falls back.
        applied_slack: the same for the plan the robot follows (after a fallback: the
            fallback's plan, whose violation may be smaller or, when nothing is safe, larger).
        active_constraints: ``(neighbour name, step)`` of the collision rows the MPC pushes
            against (positive multiplier) or that are at the chance-constraint boundary.
        correction_norm: ``||a_safe - a_nominal||_2`` in action units (the env's ``[-1, 1]`` box).
        plan_states: the plan the robot follows ``(N + 1, nx)``; plan_inputs: ``(N, nu)``.
        plan_means: its positions ``(N + 1, d)`` (m), for publication.
        plan_covs: their covariances ``(N + 1, d, d)`` (m^2), those the rows were planned with.
        refinements: extra real-time iterations this step solved because its plan needed
            slack (``FilterConfig.rti_refinements``); the reported solve is the last one
            kept (the one with the least slack).
        publish_covs: the covariances the plan is published with (what neighbours plan
            against): ``plan_covs`` plus the measured re-planning deviation
            (:mod:`safety_filter.replanning`) with ``plan_uncertainty="replanning"``.
        fallback: whether a fallback action was applied.
        fallback_reason: why (``"solver failed: ..."`` or ``"slack ..."``), else ``None``.
        fallback_action: the plan applied on a fallback, the least-risk candidate of
            :mod:`safety_filter.fallback`: ``"recovery"`` (the MPC's minimum-violation plan),
            ``"shifted_plan"``, ``"brake"``, ``"turn_away"`` or ``"level_out"``; else ``None``.
        turned_away: the unicycle recovery :func:`safety_filter.fallback.turn_away` replaced
            the plan (with or without a fallback): the robot turns in place, away from the
            neighbours whose constraint (or margin) it is inside.
        step_risk: believed probability that the executed step ends in a collision, summed over
            the neighbours (an upper bound, :func:`safety_filter.risk.step_risk`, at the
            EKF prediction of the next state under ``u_safe``); this is what the step consumed.
        step_budget: the sum over neighbours of the probabilities the first planned step's rows
            were planned with (``"episode"``: the budget ``b_t`` of this step).
        budget_steps: ``L_t``, the steps the ``"episode"`` budget left was spread over at this
            step, ``b_t = R_t / L_t`` (``min(T - t, A_t)`` with a destination,
            :meth:`safety_filter.risk.RiskBudget.allocation`); 0 for the other allocations.
        episode_risk: the risk consumed since :meth:`SafetyFilter.reset`, this step included.
        risk_remaining: the budget left for the coming steps, ``epsilon - (episode_risk -
            risk_excess)`` (meaningful for ``"episode"``; see :class:`safety_filter.risk.
            RiskBudget`).
        risk_excess: the sum since reset of every step's risk beyond its budget: the
            ``"episode"`` account promises ``P(collision) <= epsilon + risk_excess``.
        overspent: ``step_risk`` exceeded ``step_budget`` (a fallback that no candidate could
            keep within budget; its risk is charged, as excess).
        fallback_risks: on a fallback, every candidate's believed plan risk (sum over planned
            steps and neighbours of the half-space bound), else empty.
    """

    status: str
    solver_status: str
    solve_time: float
    solve_cpu_time: float
    solves_time: float
    total_time: float
    iterations: int
    max_slack: float
    active_constraints: tuple[tuple[str, int], ...]
    correction_norm: float
    plan_states: np.ndarray
    plan_inputs: np.ndarray
    plan_means: np.ndarray
    plan_covs: np.ndarray
    publish_covs: np.ndarray
    refinements: int
    fallback: bool
    fallback_reason: str | None
    fallback_action: str | None
    turned_away: bool
    applied_slack: float = 0.0
    step_risk: float = 0.0
    step_budget: float = 0.0
    budget_steps: int = 0
    episode_risk: float = 0.0
    risk_remaining: float = 0.0
    risk_excess: float = 0.0
    overspent: bool = False
    fallback_risks: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """The fields as a plain dict (arrays not copied), as the wrappers put it in ``infos``."""
        return {name: getattr(self, name) for name in _SOLVE_INFO_FIELDS}


_SOLVE_INFO_FIELDS = tuple(f.name for f in fields(SolveInfo))


@dataclass(frozen=True)
class _Plan:
    """The plan a step applies: states ``(N + 1, nx)``, inputs ``(N, nu)``, the fallback
    action (``None`` without a fallback), whether it turns away, every candidate's risk."""

    states: np.ndarray
    inputs: np.ndarray
    action: str | None
    turned_away: bool
    fallback_risks: dict[str, float]


@dataclass(frozen=True)
class _Pairs:
    """The (planned step, neighbour) pairs of a step's chance-constraint rows: the centres
    ``(N, k, d)`` and, flat over ``N * k``, :func:`~safety_filter.constraints.
    pair_coefficients`' arguments after the method."""

    centres: np.ndarray
    d_ref: np.ndarray
    cov_robot: np.ndarray
    cov_obstacle: np.ndarray
    radius: np.ndarray
    epsilon: np.ndarray

    def arguments(self) -> tuple[np.ndarray, ...]:
        """``pair_coefficients``' arguments after the method."""
        return self.d_ref, self.cov_robot, self.cov_obstacle, self.radius, self.epsilon


@dataclass(frozen=True)
class _Started:
    """One robot's step up to its pairs (:meth:`SafetyFilter._start`): the checked inputs,
    the warm start, the covariances along it and the step's budget (``"episode"``
    allocation; ``None`` otherwise)."""

    elapsed: float  # s spent so far
    cost: CostParameters
    u_nominal: np.ndarray | None
    mean: np.ndarray
    cov: np.ndarray
    names: list[str]
    radii: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    mpc: ChanceConstrainedMPC
    guess_states: np.ndarray
    guess_inputs: np.ndarray
    robot_covs: np.ndarray
    budget: float | None


@dataclass(frozen=True)
class _Prepared(_Started):
    """One robot's step up to its chance-constraint rows (:func:`_prepared_together`): the
    probability of every (planned step, neighbour) row ``(N, k)`` and the rows' pairs."""

    pair_epsilon: np.ndarray
    pairs: _Pairs | None  # None without neighbours


# the fields a _Prepared takes over from its _Started, after ``elapsed`` (its first)
_CARRIED = tuple(f.name for f in fields(_Started))[1:]


@dataclass(frozen=True)
class _Solved:
    """One robot's step up to its risk charge (:meth:`SafetyFilter._solved`): what the charge
    and the report need."""

    u_safe: np.ndarray
    step_budget: float
    solution: Any
    plan: _Plan
    names: list[str]
    values: np.ndarray
    robot_covs: np.ndarray
    u_nominal: np.ndarray | None
    max_slack: float
    applied_slack: float
    reason: str | None
    refinements: int
    solves_time: float


class SafetyFilter:
    """Chance-constrained MPC safety filter for one robot (keeps its previous plan).

    Args:
        model: the robot model (``pcc_envs.models``).
        config: the filter options (:class:`~safety_filter.config.FilterConfig`, default: its
            defaults); ``options`` (its field names as keywords) override single fields.
            ``epsilon`` bounds the probability that the robot and one neighbour overlap at one
            planned step (``risk_allocation="step"``) or at any planned step (``"horizon"``:
            every step is planned at ``epsilon / N``, so ``P(overlap with that neighbour at
            some step 1..N) <= sum_k P_k <= epsilon`` for the beliefs of the solve, a valid,
            conservative union bound); the per-step bound in use is :attr:`step_epsilon`. The
            ``margin`` (m) is planned softly beyond the chance constraint, so that robots do not
            sit at its boundary, where per-step risk accumulates; only a violation of the
            chance constraint itself counts as slack (``docs/safety_filter.md``).
        robot_radius: radius of the robot sphere (m).
        process_cov: per-step process-noise covariance ``(nx, nx)`` of the EKF prediction over
            the horizon (default: zero, i.e. the covariance is only transported).
        measurement_cov: covariance ``(nz, nz)`` of the pose measurement (``model``'s
            ``measurement_indices``), for the filtered prediction of ``plan_uncertainty=
            "replanning"`` (:meth:`for_env` takes the env's; default ``None``: not known, the
            robot's own covariances are predicted open-loop, which is more conservative).
        max_neighbours: neighbour slots of the MPC (default: the number seen at the first call;
            more neighbours later rebuild it once, cached).
        episode_steps: ``T``, the episode length (steps) the ``"episode"`` budget is spread
            over (:meth:`for_env` takes the env's ``max_steps``; ``None``: the length is not
            known and the budget is spread as in ``safety_filter.risk.OPEN_ENDED_STEPS``, valid
            for any length but thinner). The step index is the number of calls since
            :meth:`reset`.
    """

    def __init__(
        self,
        model: RobotModel,
        config: FilterConfig | None = None,
        *,
        robot_radius: float = 0.2,
        process_cov: np.ndarray | None = None,
        measurement_cov: np.ndarray | None = None,
        max_neighbours: int | None = None,
        episode_steps: int | None = None,
        **options: Any,
    ):
        config = make_config(config, **options)
        if not (isinstance(robot_radius, (int, float)) and np.isfinite(robot_radius)
                and robot_radius > 0):
            raise ValueError(f"robot_radius must be a finite number > 0 m, got {robot_radius!r}")
        if episode_steps is not None and (
            isinstance(episode_steps, bool)
            or not isinstance(episode_steps, (int, np.integer))
            or episode_steps < 1
        ):
            raise ValueError(f"episode_steps must be an integer >= 1, got {episode_steps!r}")
        nx = model.state_dim
        if process_cov is None:
            process_cov = np.zeros((nx, nx))
        process_cov = np.asarray(process_cov, dtype=float)
        if process_cov.shape != (nx, nx) or not np.all(np.isfinite(process_cov)):
            raise ValueError(f"process_cov must be a finite ({nx}, {nx}) matrix")
        if measurement_cov is not None:
            measurement_cov = check_covariance(measurement_cov, model.measurement_dim,
                                               "measurement_cov", definite=True)
        self.model = model
        self.config = config
        self.epsilon = config.epsilon
        self.risk_allocation = config.risk_allocation
        self.method = config.method
        self.horizon = model.default_horizon if config.horizon is None else int(config.horizon)
        self.solver = config.solver
        self.refinements = 0 if config.solver not in RTI_SOLVERS else (
            model.default_refinements if config.rti_refinements is None
            else int(config.rti_refinements))
        self.coordination = (model.default_coordination if config.coordination is None
                             else config.coordination)
        self.robot_radius = float(robot_radius)
        self.process_cov = process_cov
        self.plan_uncertainty = config.plan_uncertainty
        self._measurement = None
        if measurement_cov is not None and self.plan_uncertainty == "replanning":
            self._measurement = (tuple(model.measurement_indices), measurement_cov)
        self.deviation = PlanDeviation(self.horizon, model.position_dim)
        self.margin = config.margin
        self.slack_tolerance = config.slack_tolerance
        self.episode_steps = None if episode_steps is None else int(episode_steps)
        self.budget = RiskBudget(self.epsilon, self.episode_steps)
        if self.risk_allocation == "step":
            self.step_epsilon = self.epsilon
        elif self.risk_allocation == "horizon":
            self.step_epsilon = self.epsilon / self.horizon
        else:
            self.step_epsilon = self.budget.allocation()
        self._mpc: ChanceConstrainedMPC | None = None
        if max_neighbours is not None:
            self._mpc = ChanceConstrainedMPC(model, self.horizon, max_neighbours, self.solver)
        self.last_problem: MPCProblem | None = None
        self.reset()

    @classmethod
    def for_env(cls, env: Any, config: FilterConfig | None = None, **options: Any) -> SafetyFilter:
        """A filter for a robot of a ``pcc_envs`` env (or a wrapper of one).

        Takes ``model`` and ``robot_radius`` from ``env.unwrapped`` and the per-step process
        noise and measurement covariance from its configuration (``config.process_cov()``,
        ``config.measurement_cov()``; for the single-agent envs those of ``parallel_env``) when
        it has one, and, for ``risk_allocation="episode"``,
        ``episode_steps`` from its ``max_steps`` unless given; ``config`` and ``options`` as the
        constructor's.
        """
        base = env.unwrapped
        env_config = getattr(getattr(base, "parallel_env", base), "config", None)
        process_cov = env_config.process_cov() if env_config is not None else None
        measurement_cov = env_config.measurement_cov() if env_config is not None else None
        episode_steps = options.pop("episode_steps", None)
        config = make_config(config, **options)
        if episode_steps is None and env_config is not None and config.risk_allocation == "episode":
            episode_steps = env_config.max_steps
        return cls(base.model, config, robot_radius=base.robot_radius, process_cov=process_cov,
                   measurement_cov=measurement_cov, episode_steps=episode_steps)

    def snapshot(self) -> dict[str, Any]:
        """The filter's episode state (previous plan, risk budget and what else a step
        updates), for :meth:`restore`; lets a wrapper make a multi-robot step all-or-nothing.
        A step rebinds state, never mutates it in place: the filter's own attributes, and
        those of the budget and the re-planning deviation (:class:`~safety_filter.risk.
        RiskBudget`, :class:`~safety_filter.replanning.PlanDeviation`), of which shallow
        copies are taken."""
        state = dict(vars(self))
        for name in _COPIED_STATE:
            state[name] = copy.copy(state[name])
        return state

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Return to the state of :meth:`snapshot` (the compiled MPC is kept)."""
        mpc = self._mpc
        vars(self).clear()
        vars(self).update(snapshot)
        for name in _COPIED_STATE:
            vars(self)[name] = copy.copy(snapshot[name])
        if mpc is not None and (self._mpc is None or self._mpc.max_neighbours < mpc.max_neighbours):
            self._mpc = mpc

    @property
    def mpc(self) -> ChanceConstrainedMPC | None:
        """The MPC in use (``None`` until the first call unless ``max_neighbours`` was given)."""
        return self._mpc

    def reset(self) -> None:
        """Forget the previous plan and start a new risk budget (call at every episode start)."""
        self._plan_states: np.ndarray | None = None
        self._plan_inputs: np.ndarray | None = None
        self._jacobians: np.ndarray | None = None
        self.last_problem = None
        self.budget.reset()
        self.deviation.reset()

    def certify_action(
        self, belief: Any, u_nominal: np.ndarray, neighbours: Sequence[Any],
        destination: np.ndarray | None = None,
    ) -> tuple[np.ndarray, SolveInfo]:
        """The safe input closest to ``u_nominal`` and what the filter did.

        Args:
            belief: the robot's belief, with ``mean (nx,)`` and ``cov (nx, nx)``.
            u_nominal: nominal physical input ``(nu,)`` (inside or outside the bounds).
            neighbours: ``pcc_envs`` ``Neighbour`` predictions (``name``, ``radius``,
                ``means (>= N+1, d)``, ``covs (>= N+1, d, d)``), e.g. from
                ``env.neighbour_predictions(agent, horizon)``.
            destination: the position ``(d,)`` (m) where the robot's episode ends, its goal
                in ``pcc_envs`` (the wrappers pass it). It only shapes the ``"episode"`` budget:
                the remaining budget is spread over the steps the robot is expected to need
                (:func:`safety_filter.risk.arrival_steps`) instead of all steps left.
                ``None``: spread over all steps left.

        Returns:
            ``u_safe`` ``(nu,)`` within the input bounds, and a :class:`SolveInfo`.

        Raises:
            ValueError: on malformed inputs (shapes, NaN), never because of the solver.
        """
        return certify_together([(self, belief, u_nominal, neighbours, destination)])[0]

    def _certify_request(
        self, belief: Any, u_nominal: Any, neighbours: Sequence[Any],
        destination: np.ndarray | None,
    ) -> _StartRequest:
        """:meth:`certify_action`'s arguments checked, as the request of its step."""
        u_nominal = np.asarray(u_nominal, dtype=float)
        if u_nominal.shape != (self.model.input_dim,) or not np.isfinite(u_nominal).all():
            raise ValueError(
                f"u_nominal must be a finite array of shape ({self.model.input_dim},), "
                f"got {u_nominal!r}"
            )
        cost = filter_cost(self.model, self.horizon, u_nominal)
        if destination is not None:
            destination = self._checked_position("destination", destination)
        return _StartRequest(belief, neighbours, cost, u_nominal, u_nominal, destination)

    def plan_to_goal(
        self, belief: Any, goal: np.ndarray, neighbours: Sequence[Any],
        destination: np.ndarray | None = None,
    ) -> tuple[np.ndarray, SolveInfo]:
        """MPC-only mode (the paper's set-up): the same MPC tracking ``goal (d,)`` (m) itself.

        Same arguments, constraints, fallback and report as :meth:`certify_action`
        (``correction_norm`` is 0: there is no nominal command). ``destination`` as
        ``certify_action``'s; default ``goal`` (pass the real goal when ``goal`` is a point on
        the way, such as a route's aim point).
        """
        return plan_together([(self, belief, goal, neighbours, destination)])[0]

    def _plan_request(
        self, belief: Any, goal: Any, neighbours: Sequence[Any], destination: Any,
    ) -> _StartRequest:
        """:meth:`plan_to_goal`'s arguments checked, as the request of its step."""
        goal = self._checked_position("goal", goal)
        destination = goal if destination is None else self._checked_position(
            "destination", destination)
        cost = goal_cost(self.model, self.horizon, goal)
        return _StartRequest(belief, neighbours, cost, self.model.fallback_input, None,
                             destination)

    # ------------------------------------------------------------------ internals
    def _checked_position(self, name: str, position: Any) -> np.ndarray:
        position = np.asarray(position, dtype=float)
        if position.shape != (self.model.position_dim,) or not np.all(np.isfinite(position)):
            raise ValueError(f"{name} must be a finite array of shape "
                             f"({self.model.position_dim},), got {position!r}")
        return position

    def _arrival(self, mean: np.ndarray, destination: np.ndarray | None) -> int | None:
        """:func:`safety_filter.risk.arrival_steps` from the belief mean to ``destination``."""
        if destination is None:
            return None
        distance = vector_norm(destination - mean[: self.model.position_dim])
        return arrival_steps(distance, self.model.kinematics.travel_speed(self.model),
                             self.model.dt)

    def _solved(self, prepared: _Prepared, collision: CollisionParameters) -> _Solved:
        """The step from its chance-constraint rows to its input: solve, check, plan choice
        (fallback)."""
        p = prepared
        mean, radii, means, covs, mpc = p.mean, p.radii, p.means, p.covs, p.mpc
        robot_covs, pair_epsilon = p.robot_covs, p.pair_epsilon
        problem = MPCProblem(mean, p.guess_states, p.guess_inputs, p.cost, collision)
        self.last_problem = problem
        solution = mpc.solve(problem)
        solves_time = solution.solve_time
        values, max_slack, reason = self._check(solution, collision)
        refinements = 0
        for _ in range(self.refinements if reason is not None and solution.success else 0):
            # the plan needs slack: re-linearise at it and solve again while that helps
            refined, refined_rows, refined_covs, refined_problem = self._refine(p, solution)
            check = self._check(refined, refined_rows)
            refinements += 1
            solves_time += refined.solve_time
            if not refined.success or check[1] >= max_slack:
                break
            solution, collision, robot_covs = refined, refined_rows, refined_covs
            values, max_slack, reason = check
            self.last_problem = refined_problem
            if reason is None:
                break
        plan = self._plan(mean, solution, collision, reason, robot_covs, radii, means, covs)
        self._plan_states, self._plan_inputs = plan.states, plan.inputs
        d = self.model.position_dim
        applied_slack = max_slack if reason is None and not plan.turned_away else float(
            max(-(collision.values(plan.states[1:, :d]) + self.margin).min(), 0.0))
        u_safe = plan.inputs[0].copy()
        step_budget = float(pair_epsilon[0].sum()) if len(p.names) else 0.0
        return _Solved(u_safe, step_budget, solution, plan, p.names, values, robot_covs,
                       p.u_nominal, max_slack, applied_slack, reason, refinements, solves_time)

    def _accounted(self, solved: _Solved, risks: np.ndarray | None, start: float
                   ) -> tuple[np.ndarray, SolveInfo]:
        """Charge the step's believed risk (the sum of ``risks``, its pairs' ``step_risk``) to
        the budget and report (``total_time`` counted from ``start``)."""
        consumed = 0.0 if risks is None else float(risks.sum())
        s = solved
        excess = self.budget.charge(consumed, s.step_budget)
        return s.u_safe, self._report(
            start, s.solution, s.plan, s.names, s.values, s.robot_covs, s.u_safe, s.u_nominal,
            max_slack=s.max_slack, applied_slack=s.applied_slack, reason=s.reason,
            step_risk=consumed, step_budget=s.step_budget, refinements=s.refinements,
            solves_time=s.solves_time,
            overspent=excess > s.step_budget * _OVERSPEND_TOLERANCE,
        )

    def _refine(self, prepared: _Prepared, solution: Any
                ) -> tuple[Any, CollisionParameters, np.ndarray, MPCProblem]:
        """One more real-time iteration: the problem linearised at ``solution`` (dynamics,
        covariances along it and collision rows, the same per-pair probabilities) and solved
        again; returns the solution, its collision rows, covariances and problem."""
        p = prepared
        states, inputs = solution.states.copy(), solution.inputs
        states[0] = p.mean
        jacobians = self.model.jacobians_batch(states[:-1], inputs)[0]
        robot_covs = _propagated([self], [p.cov], [jacobians])[0]
        pairs = _prepared_together([self], [replace(p, guess_states=states, robot_covs=robot_covs)],
                                   [p.pair_epsilon])[0].pairs
        collision = self._rows(p.mpc, pairs, None if pairs is None else _scaled_rows(
            pair_coefficients(self.method, *pairs.arguments()), pairs.d_ref, self.margin))
        problem = MPCProblem(p.mean, states, inputs, p.cost, collision)
        return p.mpc.solve(problem), collision, robot_covs, problem

    def _check(
        self, solution: Any, collision: CollisionParameters
    ) -> tuple[np.ndarray, float, str | None]:
        """``g`` of the solution's rows ``(N, M)``, its largest chance-constraint violation or
        slack (the margin is not one), and why the filter falls back (``None``: it does not)."""
        d = self.model.position_dim
        values = collision.values(solution.states[1:, :d]) + self.margin  # (N, M), g itself
        max_slack = float(max(solution.slacks.max() - self.margin, -values.min(), 0.0))
        reason = None
        if not solution.success:
            reason = f"solver failed: {solution.status}"
        elif max_slack > self.slack_tolerance:
            reason = f"slack {max_slack:.3g} m"
        return values, max_slack, reason

    def _plan(
        self,
        mean: np.ndarray,
        solution: Any,
        collision: CollisionParameters,
        reason: str | None,
        robot_covs: np.ndarray,
        radii: np.ndarray,
        means: np.ndarray,
        covs: np.ndarray,
    ) -> _Plan:
        """The plan the robot follows: the MPC's (or turning away, when the robot stands
        facing what it is too close to), else the least-risk fallback; sets the Jacobians
        the next warm start reuses (only the MPC plan's linearisation is kept)."""
        d = self.model.position_dim
        if reason is None:
            self._jacobians = solution.jacobians
            escape = recovery.turn_away(self.model, mean, solution.states, solution.inputs,
                                        collision)
            if escape is not None and collision.values(escape[0][1:, :d]).min() + self.margin < 0:
                escape = None  # standing still would violate a chance constraint of this step
            if escape is None:
                return _Plan(solution.states, solution.inputs, None, False, {})
            self._jacobians = None
            return _Plan(escape[0], escape[1], None, True, {})

        def risk(plan_states: np.ndarray) -> np.ndarray:
            return plan_risk(
                plan_states[..., 1:, :d], robot_covs[1:, :d, :d], means[:, 1:], covs[:, 1:],
                self.robot_radius, radii,
            )

        action, states, inputs, fallback_risks = self._fallback(mean, solution, collision, risk)
        self._jacobians = None
        return _Plan(states, inputs, action, action == "turn_away", fallback_risks)

    def _report(
        self,
        start: float,
        solution: Any,
        plan: _Plan,
        names: list[str],
        values: np.ndarray,
        robot_covs: np.ndarray,
        u_safe: np.ndarray,
        u_nominal: np.ndarray | None,
        **risk: Any,
    ) -> SolveInfo:
        """The :class:`SolveInfo` of one call (``risk``: the slack and risk fields)."""
        d = self.model.position_dim
        n_active = len(names)
        active = (values[:, :n_active] <= _ACTIVE_TOLERANCE) | (
            solution.multipliers[:, :n_active] > 1e-6
        )
        steps, slots = np.nonzero(active)
        correction = 0.0
        if u_nominal is not None:
            span = self.model.u_high - self.model.u_low
            correction = vector_norm(2.0 * (u_safe - u_nominal) / span)
        reason = risk.pop("reason")
        return SolveInfo(
            status="ok" if reason is None else "fallback",
            solver_status=solution.status,
            solve_time=solution.solve_time,
            solve_cpu_time=solution.cpu_time,
            total_time=time.perf_counter() - start,
            iterations=solution.iterations,
            active_constraints=tuple(
                (names[j], int(k) + 1) for k, j in zip(steps, slots, strict=True)
            ),
            correction_norm=correction,
            plan_states=plan.states,
            plan_inputs=plan.inputs,
            plan_means=plan.states[:, :d].copy(),
            plan_covs=robot_covs[:, :d, :d].copy(),
            publish_covs=self._published_covs(plan.states[:, :d], robot_covs[:, :d, :d]),
            fallback=reason is not None,
            fallback_reason=reason,
            fallback_action=plan.action,
            turned_away=plan.turned_away,
            budget_steps=self.budget.steps_left,  # 0 unless "episode" allocates
            episode_risk=self.budget.consumed,
            risk_remaining=self.budget.remaining,
            risk_excess=self.budget.excess,
            fallback_risks=plan.fallback_risks,
            **risk,
        )

    def _published_covs(self, plan_means: np.ndarray, covs: np.ndarray) -> np.ndarray:
        """The covariances the plan is published with: ``covs (N + 1, d, d)``, plus the
        measured re-planning deviation with ``plan_uncertainty="replanning"`` (which this
        updates with the belief mean now, ``plan_means[0]``)."""
        if self.plan_uncertainty != "replanning":
            return covs.copy()
        self.deviation.update(plan_means[0], plan_means)
        return covs + self.deviation.covariances()

    def _mpc_for(self, n_neighbours: int) -> ChanceConstrainedMPC:
        if self._mpc is None or self._mpc.max_neighbours < n_neighbours:
            self._mpc = ChanceConstrainedMPC(
                self.model, self.horizon, max(n_neighbours, 1), self.solver
            )
        return self._mpc

    def _warm_start(
        self, mean: np.ndarray, cold_input: np.ndarray, last_state: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Shifted previous plan (``x_0`` = belief mean) and the Jacobians along it;
        ``last_state`` is the model's step from the previous plan's last state and input
        (``None`` without a previous plan).

        Without a previous plan: the rollout of ``cold_input`` from the mean, or of the model's
        fallback input for a model with state limits (a quadrotor holding a nominal body rate
        for the whole horizon would flip, and the first linearisation would follow it).
        """
        model = self.model
        if self._plan_states is None:
            cold = cold_input if model.state_limits is None else model.fallback_input
            inputs = np.tile(model.clip_input(cold), (self.horizon, 1))
            states = model.rollout(mean, inputs)
            return states, inputs, model.jacobians_batch(states[:-1], inputs)[0]
        prev_states, prev_inputs = self._plan_states, self._plan_inputs
        states, inputs = np.empty_like(prev_states), np.empty_like(prev_inputs)
        states[:-1], inputs[:-1], inputs[-1] = prev_states[1:], prev_inputs[1:], prev_inputs[-1]
        states[-1] = last_state
        if model.angle_indices:  # keep the plan's angles continuous with the wrapped belief
            idx = list(model.angle_indices)
            delta = mean[idx] - states[0, idx]
            states[:, idx] += delta - wrap_angle(delta)
        states[0] = mean
        if self._jacobians is None:
            jacobians = model.jacobians_batch(states[:-1], inputs)[0]
        else:
            jacobians = np.concatenate([self._jacobians[1:], self._jacobians[-1:]])
        return states, inputs, jacobians

    def _rows(
        self, mpc: ChanceConstrainedMPC, pairs: _Pairs | None,
        rows: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    ) -> CollisionParameters:
        """The MPC's rows in its neighbour slots from the pairs' :func:`_scaled_rows` (flat
        ``quadratic, linear, offset``); unused slots give 1."""
        n, d, m = self.horizon, self.model.position_dim, mpc.max_neighbours
        centres = np.zeros((n, m, d))
        quadratic = np.zeros((n, m, d, d))
        linear = np.zeros((n, m, d))
        offset = np.full((n, m), -1.0)
        if pairs is not None:
            k = pairs.centres.shape[1]
            centres[:, :k] = pairs.centres
            q, c, b = (a.reshape((n, k) + a.shape[1:]) for a in rows)
            quadratic[:, :k], linear[:, :k], offset[:, :k] = q, c, b
        return CollisionParameters(centres, quadratic, linear, offset)

    def _fallback(
        self,
        mean: np.ndarray,
        solution: Any,
        collision: CollisionParameters,
        risk: Any,
    ) -> tuple[str, np.ndarray, np.ndarray, dict[str, float]]:
        """The least-risk plan among the candidates of :mod:`safety_filter.fallback`.

        ``risk`` maps the candidates' stacked planned states to the risk bound of each one's
        (step, neighbour) pairs. For a model with state limits, candidates whose rollout
        violates them by more than the stop does (or ``_LIMIT_TOLERANCE``) are not
        considered: a recovery must not tumble.
        """
        model, n = self.model, self.horizon
        candidates: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if solution.success:
            candidates["recovery"] = (model.rollout(mean, solution.inputs),
                                      solution.inputs)
        shifted = recovery.shifted_plan(model, mean, self._plan_inputs)
        if shifted is not None:
            candidates["shifted_plan"] = shifted
        stop_and_escapes = recovery.stop_and_escape_plans(model, mean, n)
        stop_states, stop_inputs = candidates[model.stop_action] = stop_and_escapes.pop(
            model.stop_action)
        escape = recovery.turn_away(model, mean, stop_states, stop_inputs, collision)
        if escape is not None:
            candidates["turn_away"] = escape
        candidates.update(stop_and_escapes)
        limits = model.state_limits
        if limits is not None:  # no recovery that leaves the operating limits (tilt, speed, z)
            allowed = max(float(limits.violation(stop_states[1:]).max()), _LIMIT_TOLERANCE)
            candidates = {
                name: plan
                for name, plan in candidates.items()
                if name == model.stop_action
                or limits.violation(plan[0][1:]).max() <= allowed
            }
        return recovery.least_risk(candidates, risk)

    def _checked_belief(self, belief: Any) -> tuple[np.ndarray, np.ndarray]:
        nx = self.model.state_dim
        try:
            mean = np.asarray(belief.mean, dtype=float)
            cov = np.asarray(belief.cov, dtype=float)
        except (AttributeError, TypeError, ValueError) as error:
            raise ValueError(f"belief must have numeric .mean and .cov: {error}") from None
        if mean.shape != (nx,) or cov.shape != (nx, nx):
            raise ValueError(
                f"belief must have mean ({nx},) and cov ({nx}, {nx}); "
                f"got {mean.shape} and {cov.shape}"
            )
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            raise ValueError("belief mean and cov must be finite (no NaN/inf)")
        return mean, cov

    def _checked_neighbours(
        self, neighbours: Sequence[Any]
    ) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
        """Names, radii ``(k,)``, means ``(k, N+1, d)`` and covariances ``(k, N+1, d, d)``.

        Predictions of one length (the env's) are checked together; anything else, and any
        invalid input, goes through :meth:`_checked_one_by_one`, which names the neighbour."""
        n, d = self.horizon, self.model.position_dim
        try:
            names = [str(neighbour.name) for neighbour in neighbours]
            radii = np.array([float(neighbour.radius) for neighbour in neighbours])
            means = np.array([neighbour.means for neighbour in neighbours], dtype=float)
            covs = np.array([neighbour.covs for neighbour in neighbours], dtype=float)
        except (AttributeError, TypeError, ValueError):
            return self._checked_one_by_one(neighbours)
        if not names:
            return names, np.zeros(0), np.zeros((0, n + 1, d)), np.zeros((0, n + 1, d, d))
        steps = means.shape[1] if means.ndim == 3 else 0
        if not (means.ndim == 3 and steps >= n + 1 and means.shape[2] == d
                and covs.shape == (len(names), steps, d, d) and np.all(radii > 0)
                and np.isfinite(means).all() and np.isfinite(covs).all()):
            return self._checked_one_by_one(neighbours)
        return (names, radii, np.ascontiguousarray(means[:, : n + 1]),
                np.ascontiguousarray(covs[:, : n + 1]))

    def _checked_one_by_one(
        self, neighbours: Sequence[Any]
    ) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_checked_neighbours` neighbour by neighbour (errors name the neighbour)."""
        n, d = self.horizon, self.model.position_dim
        names, radii, means, covs = [], [], [], []
        for i, neighbour in enumerate(neighbours):
            try:
                name, radius = str(neighbour.name), float(neighbour.radius)
                mu = np.asarray(neighbour.means, dtype=float)
                sigma = np.asarray(neighbour.covs, dtype=float)
            except (AttributeError, TypeError, ValueError) as error:
                raise ValueError(
                    f"neighbour {i} must have name, radius, means and covs: {error}"
                ) from None
            if mu.ndim != 2 or mu.shape[0] < n + 1 or mu.shape[1] != d:
                raise ValueError(
                    f"neighbour {name}: means must be (>= {n + 1}, {d}), got {mu.shape}"
                )
            if sigma.shape != (mu.shape[0], d, d):
                raise ValueError(
                    f"neighbour {name}: covs must be ({mu.shape[0]}, {d}, {d}), got {sigma.shape}"
                )
            if not (radius > 0 and np.all(np.isfinite(mu)) and np.all(np.isfinite(sigma))):
                raise ValueError(f"neighbour {name}: radius must be > 0 and means/covs finite")
            names.append(name)
            radii.append(radius)
            means.append(mu[: n + 1])
            covs.append(sigma[: n + 1])
        if not names:
            return names, np.zeros(0), np.zeros((0, n + 1, d)), np.zeros((0, n + 1, d, d))
        return names, np.array(radii), np.stack(means), np.stack(covs)


class _StartRequest(NamedTuple):
    """One robot's step before its belief and neighbours are checked."""

    belief: Any
    neighbours: Sequence[Any]
    cost: CostParameters
    cold_input: np.ndarray  # the input a cold start rolls out (no previous plan)
    u_nominal: np.ndarray | None  # None for SafetyFilter.plan_to_goal
    destination: np.ndarray | None

#: One robot's :meth:`SafetyFilter.certify_action` arguments: the filter, the belief, the
#: nominal input, the neighbours and the destination (``None``: none).
CertifyRequest = tuple["SafetyFilter", Any, Any, Sequence[Any], "np.ndarray | None"]


def certify_together(requests: Sequence[CertifyRequest]) -> list[tuple[np.ndarray, SolveInfo]]:
    """:meth:`SafetyFilter.certify_action` of several robots of one step, in order, with the
    work outside the solves done for all of them at once: the warm starts' model steps and
    covariance propagations (:func:`_started_together`), the per-pair probabilities and the
    pairs' validation (:func:`_prepared_together`), the constraint coefficients (one call per
    method) and their row scaling, and the risk charges (one
    :func:`~safety_filter.risk.step_risk` call, :func:`_risks_together`).

    For robots whose neighbours do not include each other's plans of this step
    (``coordination="simultaneous"``), so that every robot's rows can be formed before any
    of them solves. Everything is computed robot by robot or pair by pair inside those calls,
    so every robot gets the numbers of its own call: this only saves the per-call overhead,
    which on a filter's small arrays is most of the cost. Each report's ``total_time`` is its
    own part plus an even share of the shared ones. An invalid request raises before any
    robot is solved.
    """
    filters = [request[0] for request in requests]
    started = _started_together(filters, [
        f._certify_request(belief, u_nominal, neighbours, destination)
        for f, belief, u_nominal, neighbours, destination in requests])
    return _solve_together(filters, _prepared_together(filters, started))


#: One robot's :meth:`SafetyFilter.plan_to_goal` arguments: the filter, the belief, the goal,
#: the neighbours and the destination (``None``: the goal).
PlanRequest = tuple["SafetyFilter", Any, Any, Sequence[Any], "np.ndarray | None"]


def plan_together(requests: Sequence[PlanRequest]) -> list[tuple[np.ndarray, SolveInfo]]:
    """:meth:`SafetyFilter.plan_to_goal` of several robots of one step, in order, with the
    work outside the solves done for all of them at once, as :func:`certify_together` does
    for :meth:`SafetyFilter.certify_action` (the same conditions: robots that do not see each
    other's plans of this step; the same numbers as one call each)."""
    filters = [request[0] for request in requests]
    started = _started_together(filters, [
        f._plan_request(belief, goal, neighbours, destination)
        for f, belief, goal, neighbours, destination in requests])
    return _solve_together(filters, _prepared_together(filters, started))


def _started_together(filters: Sequence[SafetyFilter], requests: Sequence[_StartRequest]
                      ) -> list[_Started]:
    """Every robot's step up to its pairs: its belief and neighbours checked, the warm start
    (:meth:`SafetyFilter._warm_start`; the previous plans' new last states from one model
    call per model), the covariances along it (:func:`pcc_envs.ekf.propagate_covariances`,
    one call per shape) and, with ``risk_allocation="episode"``, this step's budget
    :meth:`safety_filter.risk.RiskBudget.allocation` (over the steps expected until the
    destination, from the belief mean). Every belief and neighbour list is checked before
    any budget is allocated; each step's ``elapsed`` is an even share of the call."""
    start = time.perf_counter()
    beliefs = [f._checked_belief(r.belief) for f, r in zip(filters, requests, strict=True)]
    neighbours = [f._checked_neighbours(r.neighbours)
                  for f, r in zip(filters, requests, strict=True)]
    mpcs = [f._mpc_for(len(names)) for f, (names, *_) in zip(filters, neighbours, strict=True)]
    last: list[np.ndarray | None] = [None] * len(filters)
    shifted: dict[int, list[int]] = {}
    for i, f in enumerate(filters):
        if f._plan_states is not None:
            shifted.setdefault(id(f.model), []).append(i)
    for members in shifted.values():
        states = filters[members[0]].model.step_batch(
            np.array([filters[i]._plan_states[-1] for i in members]),
            np.array([filters[i]._plan_inputs[-1] for i in members]))
        for i, state in zip(members, states, strict=True):
            last[i] = state
    warm = [f._warm_start(mean, r.cold_input, state) for f, (mean, _), r, state in zip(
        filters, beliefs, requests, last, strict=True)]
    robot_covs = _propagated(filters, [cov for _, cov in beliefs], [w[2] for w in warm])
    budgets: list[float | None] = []
    for f, (guess_states, *_), r in zip(filters, warm, requests, strict=True):
        budget = None
        if f.risk_allocation == "episode":
            budget = f.budget.allocation(f._arrival(guess_states[0], r.destination))
            f.step_epsilon = budget
        budgets.append(budget)
    share = (time.perf_counter() - start) / max(len(filters), 1)
    return [_Started(share, r.cost, r.u_nominal, mean, cov, *checked, mpc, states, inputs,
                     covs, budget)
            for r, (mean, cov), checked, mpc, (states, inputs, _), covs, budget in zip(
                requests, beliefs, neighbours, mpcs, warm, robot_covs, budgets, strict=True)]


def _propagated(filters: Sequence[SafetyFilter], covs: Sequence[np.ndarray],
                jacobians: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Every robot's EKF-predicted covariances over the horizon ``(N + 1, nx, nx)`` along its
    Jacobians (open-loop, or with the expected measurements, see the module docstring), in
    one :func:`~pcc_envs.ekf.propagate_covariances` call per (model, horizon, measured
    components): each robot's numbers are those of its own call."""
    result: list[np.ndarray] = [np.empty(0)] * len(filters)
    shapes: dict[tuple, list[int]] = {}
    for i, f in enumerate(filters):
        measured = None if f._measurement is None else f._measurement[0]
        shapes.setdefault((id(f.model), len(jacobians[i]), measured), []).append(i)
    for members in shapes.values():
        first = filters[members[0]]
        measurement = None if first._measurement is None else (
            first._measurement[0], np.array([filters[i]._measurement[1] for i in members]))
        out = propagate_covariances(
            np.array([covs[i] for i in members]), np.array([jacobians[i] for i in members]),
            np.array([filters[i].process_cov for i in members]), measurement,
            first.model.jacobian_template)
        for r, i in enumerate(members):
            result[i] = out[r]
    return result


def _prepared_together(filters: Sequence[SafetyFilter], started: Sequence[_Started],
                       pair_epsilon: Sequence[np.ndarray] | None = None) -> list[_Prepared]:
    """The started steps' per-pair probabilities and pairs, the steps of one shape (horizon,
    neighbours, position dimension) together.

    Per-pair probabilities ``(N, k)``: ``pair_epsilon`` when given (a re-linearised step
    keeps its own), else ``epsilon`` for ``"step"``, ``epsilon / N`` for ``"horizon"``
    (``step_epsilon``), and for ``"episode"`` the step's budget split over its neighbours by
    their reach (:func:`safety_filter.risk.split_budget` of
    :func:`safety_filter.risk.reach_relevance`), the same split at every planned step (later
    steps will get at least this budget, see :mod:`safety_filter.risk`): one call for all
    steps of a shape, every row of it a robot's own numbers. The pairs' covariances are
    validated in one :func:`~safety_filter.constraints.plainly_valid_covariance` check per
    shape; only where that does not plainly accept, robot by robot
    (:func:`~safety_filter.constraints.checked_covariance`, whose errors name the robot's
    covariance and the index in it). Each step's ``elapsed`` gets an even share of this call.
    """
    start = time.perf_counter()
    epsilon: list[np.ndarray | None] = (
        [None] * len(started) if pair_epsilon is None else list(pair_epsilon))
    pairs: list[_Pairs | None] = [None] * len(started)
    shapes: dict[tuple[int, int, int, bool], list[int]] = {}
    for i, (f, s) in enumerate(zip(filters, started, strict=True)):
        split = pair_epsilon is None and f.risk_allocation == "episode"
        if len(s.radii):
            shapes.setdefault((f.horizon, len(s.radii), f.model.position_dim, split),
                              []).append(i)
        elif pair_epsilon is None:
            epsilon[i] = np.zeros((f.horizon, 0))
    for (n, k, d, split), members in shapes.items():
        group = [started[i] for i in members]
        positions = np.array([s.guess_states[1:, :d] for s in group])  # (R, N, d)
        own = np.array([s.robot_covs[1:, :d, :d] for s in group])  # (R, N, d, d)
        means = np.array([s.means[:, 1:] for s in group])  # (R, k, N, d)
        covs = np.array([s.covs[:, 1:] for s in group])  # (R, k, N, d, d)
        radius = np.array([filters[i].robot_radius + s.radii for i, s in zip(members, group,
                                                                              strict=True)])
        if pair_epsilon is not None:
            shares = np.array([epsilon[i] for i in members])  # (R, N, k)
        elif split:
            budgets = np.array([s.budget for s in group])
            shares = np.broadcast_to(split_budget(budgets, reach_relevance(
                positions, own, means, covs, radius))[:, None], (len(group), n, k))
        else:
            shares = np.broadcast_to(np.array([filters[i].step_epsilon for i in members])[
                :, None, None], (len(group), n, k))
        if not plainly_valid_covariance(own, d):
            own = np.array([checked_covariance("cov_robot", s.robot_covs[1:, :d, :d], d)
                            for s in group])
        if not plainly_valid_covariance(covs, d):
            covs = np.array([checked_covariance("cov_obstacle", s.covs[:, 1:], d)
                             for s in group])
        centres = np.swapaxes(means, 1, 2)  # (R, N, k, d)
        d_ref = (positions[:, :, None] - centres).reshape(len(group), n * k, d)
        cov_robot = np.broadcast_to(own[:, :, None], (len(group), n, k, d, d)).reshape(
            len(group), n * k, d, d)
        cov_obstacle = np.swapaxes(covs, 1, 2).reshape(len(group), n * k, d, d)
        pair_radii = np.broadcast_to(radius[:, None], (len(group), n, k)).reshape(
            len(group), n * k)
        flat_epsilon = np.ascontiguousarray(shares, dtype=float).reshape(len(group), n * k)
        for r, i in enumerate(members):
            epsilon[i] = shares[r]
            pairs[i] = _Pairs(centres[r], d_ref[r], cov_robot[r], cov_obstacle[r],
                              pair_radii[r], flat_epsilon[r])
    share = (time.perf_counter() - start) / max(len(started), 1)
    return [_Prepared(s.elapsed + share, *(getattr(s, name) for name in _CARRIED), e, p)
            for s, e, p in zip(started, epsilon, pairs, strict=True)]


def _solve_together(filters: Sequence[SafetyFilter], prepared: list[_Prepared]
                    ) -> list[tuple[np.ndarray, SolveInfo]]:
    """The prepared steps' rows (one coefficient call per method and run of
    :func:`_table_chunks`), each step solved in order, then every risk charge in one call
    and each step accounted and reported in order."""
    start = time.perf_counter()
    scaled: list[tuple[np.ndarray, ...] | None] = [None] * len(prepared)
    for method in dict.fromkeys(f.method for f in filters):
        members = [i for i, (f, p) in enumerate(zip(filters, prepared, strict=True))
                   if f.method == method and p.pairs is not None]
        for chunk in _table_chunks(members, prepared):
            arguments = [np.concatenate(parts) for parts in zip(
                *(prepared[i].pairs.arguments() for i in chunk), strict=True)]
            counts = [len(prepared[i].pairs.radius) for i in chunk]
            margins = np.repeat([filters[i].margin for i in chunk], counts)
            joined = _scaled_rows(pair_coefficients(method, *arguments), arguments[0], margins)
            ends = np.cumsum(counts)[:-1]
            for i, *parts in zip(chunk, *(np.split(a, ends) for a in joined), strict=True):
                scaled[i] = tuple(parts)
    rows = [f._rows(p.mpc, p.pairs, c)
            for f, p, c in zip(filters, prepared, scaled, strict=True)]
    share = (time.perf_counter() - start) / max(len(prepared), 1)
    solved, elapsed = [], []
    for f, p, r in zip(filters, prepared, rows, strict=True):
        begin = time.perf_counter()
        solved.append(f._solved(p, r))
        elapsed.append(p.elapsed + share + time.perf_counter() - begin)
    start = time.perf_counter()
    risks = _risks_together(filters, prepared, solved)
    share = (time.perf_counter() - start) / max(len(solved), 1)
    return [f._accounted(s, risk, time.perf_counter() - e - share)
            for f, s, risk, e in zip(filters, solved, risks, elapsed, strict=True)]


def _scaled_rows(coefficients: tuple[np.ndarray, np.ndarray, np.ndarray], d_ref: np.ndarray,
                 margin: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat pair coefficients ``quadratic (B, d, d), linear (B, d), offset (B,)`` as MPC rows:
    each scaled by the inverse norm of its gradient at the pair's reference ``d_ref (B, d)``
    (floored at ``_MIN_GRADIENT``), so that row values and slacks are about distances in
    metres, and ``margin`` (m; a number or one per pair) added to the offset."""
    q, c, b = coefficients
    gradient = 2.0 * np.einsum("pab,pb->pa", q, d_ref) + c
    scale = 1.0 / np.maximum(np.linalg.norm(gradient, axis=-1), _MIN_GRADIENT)
    return q * scale[:, None, None], c * scale[:, None], b * scale + margin


def _risks_together(filters: Sequence[SafetyFilter], prepared: Sequence[_Prepared],
                    solved: Sequence[_Solved]) -> list[np.ndarray | None]:
    """Every step's believed risk per neighbour (``None`` without neighbours) of executing its
    ``u_safe``, in one :func:`~safety_filter.risk.step_risk` call (pair by pair: each robot's
    numbers). The robot's next state is believed ``N(f(mean, u), A cov A^T + Q)`` (the EKF
    prediction, ``A`` at the mean and ``u``; one model call per model for all its robots);
    the neighbours are at index 1 of their predictions."""
    risks: list[np.ndarray | None] = [None] * len(solved)
    charged = [i for i, p in enumerate(prepared) if len(p.radii)]
    if not charged:
        return risks
    by_model: dict[int, list[int]] = {}
    for i in charged:
        by_model.setdefault(id(filters[i].model), []).append(i)
    next_means: dict[int, np.ndarray] = {}
    next_covs: dict[int, np.ndarray] = {}
    for members in by_model.values():
        model = filters[members[0]].model
        d = model.position_dim
        means, jac = model.step_with_jacobian_batch(
            np.array([prepared[i].mean for i in members]),
            np.array([solved[i].u_safe for i in members]))
        cov = jac @ np.array([prepared[i].cov for i in members]) @ np.swapaxes(jac, -1, -2) + (
            np.array([filters[i].process_cov for i in members]))
        cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
        for r, i in enumerate(members):
            next_means[i], next_covs[i] = means[r, :d], cov[r, :d, :d]
    counts = [len(prepared[i].radii) for i in charged]
    joined = step_risk(
        np.repeat(np.array([next_means[i] for i in charged]), counts, axis=0),
        np.repeat(np.array([next_covs[i] for i in charged]), counts, axis=0),
        np.concatenate([prepared[i].means[:, 1] for i in charged]),
        np.concatenate([prepared[i].covs[:, 1] for i in charged]),
        np.repeat([filters[i].robot_radius for i in charged], counts),
        np.concatenate([prepared[i].radii for i in charged]))
    for i, part in zip(charged, np.split(joined, np.cumsum(counts)[:-1]), strict=True):
        risks[i] = part
    return risks


def _table_chunks(members: list[int], prepared: list[_Prepared]) -> list[list[int]]:
    """``members`` in consecutive runs whose per-pair probabilities take at most
    :data:`~safety_filter.constraints.TABLE_EPSILONS` values together (a robot whose own
    take more forms a run alone): every run's call then serves each robot as its own call
    would (the ncx2 tables, or ``chndtrinc`` for that robot alone)."""
    chunks: list[list[int]] = []
    values: set[float] = set()
    for i in members:
        own = set(prepared[i].pairs.epsilon.tolist())
        if chunks and len(values | own) <= TABLE_EPSILONS:
            chunks[-1].append(i)
            values |= own
        else:
            chunks.append([i])
            values = own
    return chunks
