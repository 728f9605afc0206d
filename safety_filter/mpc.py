"""The chance-constrained MPC: one CasADi problem per (model, horizon, neighbour slots, solver).

Optimisation (one robot, one control step; ``N`` steps of ``dt`` seconds, multiple shooting)::

    min   sum_{k<N}  (u_k - ur_k)^T diag(wu_k) (u_k - ur_k)
        + sum_{k=1..N} (x_k - xr_k)^T diag(wx_k) (x_k - xr_k)
        + sum_{k=1..N} rho_1 s_k + rho_2 s_k^2
    s.t.  x_0 = x_init,   x_{k+1} = f(x_k, u_k),   u_low <= u_k <= u_high,   s_k >= 0,
          g_kj(p_k - m_kj) + s_k >= 0          for every neighbour slot j and step k = 1..N,
          lower_i - sigma_k <= h_i(x_k) <= upper_i + sigma_k,   sigma_k >= 0   (state limits),

plus ``tau_1 sigma_k + tau_2 sigma_k^2`` (``limit_weights``) in the cost, where the model has
``model.state_limits`` (:class:`pcc_envs.models.StateLimits`; the quadrotor's tilt, altitude
and speed limits; the unicycle has none and its problem is exactly the one without these
terms),

with ``p_k = x_k[:d]`` the robot position, ``m_kj`` the neighbour's predicted mean and
``g(d) = d^T Q d + c^T d - b`` the chance constraint of :mod:`safety_filter.constraints`, whose
coefficients ``Q, c, b`` are numbers during a solve (covariances from the last loop). Every
quantity that changes between solves is a parameter, so the problem is built once; the two
uses differ only in parameter values (:func:`filter_cost`: ``ur_0 = u_nominal``;
:func:`goal_cost`: ``xr_k = goal``). Unused neighbour slots get ``Q = 0, c = 0, b = -1``
(``g = 1``). The collision rows of one step share one slack ``s_k`` (exact L1 penalty
``rho_1`` plus a small ``rho_2`` for strict convexity); the slacks are extra stage controls so
the problem keeps its optimal-control stage structure, ``w = [x_0, (u_0, s_1), x_1,
(u_1, s_2), ..., x_N]``, and the rows of step ``k + 1`` are written through ``f(x_k, u_k)``
(equal to ``x_{k+1}`` at any feasible point) so that every row involves one stage only; the
state-limit rows of a step share a second slack ``sigma_k``, also a stage control, so that an
operating limit never counts as a collision-constraint violation (the filter falls back only on
the collision slack) and a state that already violates a limit keeps the QP feasible. The
cost has no cross-stage terms for the same reason (HPIPM needs a stage-wise cost): the plan is
regularised towards the reference input instead of by input differences.

Solvers (``solver=``):

* ``"hpipm"`` (default) and ``"piqp"`` -- real-time iteration (RTI): one Gauss-Newton SQP step
  per control step from the warm start (the previous plan shifted by one step). The cost is
  quadratic, so its Hessian is exact; dynamics and collision rows are linearised at the warm
  start. ``g`` is convex in ``d`` for every method (``Q`` positive semi-definite), so the
  linearised collision row under-estimates ``g``: a QP solution with zero slack satisfies the
  true chance constraint at every planned position.
* ``"ipopt"`` -- the same nonlinear program solved to convergence by IPOPT (exact Hessian,
  warm-started, default options otherwise); the baseline of ``pcc bench mpc``.

A warm start that tumbles (tilt rows violated by more than ``relinearise_above``, e.g. a
previous plan that holds a large body rate) is replaced, as the linearisation point only, by
the closed-loop rollout :func:`pcc_envs.scripted.level_out_rollout`
(``MPCSolution.relinearised``).

Measured choice (``pcc bench mpc`` against IPOPT on the same problems; figures and method in
``docs/safety_filter.md``): RTI with HPIPM is the default. HPIPM options that matter:
``inf = 1e4`` (its default 1e8 runs every QP to the iteration limit), ``mode = speed`` with
``iter_max = 50`` and ``warm_start = 1`` (fewer QP iterations from the shifted plan). The
RTI function is called through CasADi's zero-copy buffers. The QP-data function (linearised
dynamics and rows, the part of the RTI outside the QP solver) is compiled to C once per problem
size and machine, in the background, and cached on disk (:mod:`pcc_envs.codegen`;
``PCC_CODEGEN=0`` switches it off, ``PCC_CODEGEN=sync`` waits for the compiler); until it is
ready, and wherever there is no C compiler, the interpreted function is used, with the same
results. ``PCC_BLASFEO`` runs HPIPM on a BLASFEO built for the CPU instead of the generic one
CasADi ships (:mod:`safety_filter.blasfeo`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from pcc_envs import codegen
from pcc_envs.models import BufferedFunction, RobotModel
from pcc_envs.scripted import level_out_rollout
from safety_filter import blasfeo
from safety_filter.constraints import casadi_constraint

SOLVERS = ("hpipm", "piqp", "ipopt")
RTI_SOLVERS = ("hpipm", "piqp")

_QP_OPTIONS = {
    # HPIPM replaces infinite bounds by `inf`; its default 1e8 makes every QP run to iter_max.
    "hpipm": {"inf": 1e4, "hpipm": {"mode": "speed", "iter_max": 50, "warm_start": 1}},
    "piqp": {"piqp": {}},
}
# QP-data functions smaller than this stay interpreted: a compiler run for them would not pay
# back (every filter problem is larger; compiled, its QP data costs a fraction of interpreted)
_CODEGEN_MIN_INSTRUCTIONS = 1_000
_IPOPT_OPTIONS = {"ipopt": {"print_level": 0, "sb": "yes"}, "print_time": False}


@dataclass(frozen=True)
class CostParameters:
    """Quadratic tracking cost of one solve (arrays per stage, physical units).

    Attributes:
        u_ref: reference inputs ``(N, nu)``; u_weight: their diagonal weights ``(N, nu)``.
        x_ref: reference states of steps ``1..N``, ``(N, nx)``; x_weight: weights ``(N, nx)``.
    """

    u_ref: np.ndarray
    u_weight: np.ndarray
    x_ref: np.ndarray
    x_weight: np.ndarray


@dataclass(frozen=True)
class CollisionParameters:
    """Chance-constraint coefficients of every (step ``1..N``, neighbour slot) pair.

    ``g_kj(d) = d^T quadratic[k, j] d + linear[k, j]^T d - offset[k, j] >= 0`` on
    ``d = p_k - centres[k, j]``. Shapes ``(N, M, d)``, ``(N, M, d, d)``, ``(N, M, d)``, ``(N, M)``.
    """

    centres: np.ndarray
    quadratic: np.ndarray
    linear: np.ndarray
    offset: np.ndarray

    def values(self, positions: np.ndarray) -> np.ndarray:
        """``g`` at robot positions ``(N, d)`` of steps ``1..N``: ``(N, M)``."""
        rel = positions[:, None, :] - self.centres
        return (
            np.einsum("kja,kjab,kjb->kj", rel, self.quadratic, rel)
            + np.einsum("kja,kja->kj", self.linear, rel)
            - self.offset
        )


@dataclass(frozen=True)
class MPCProblem:
    """Everything one solve needs: initial state ``(nx,)``, warm start ``guess_states (N+1, nx)``
    and ``guess_inputs (N, nu)``, cost and collision parameters."""

    x_init: np.ndarray
    guess_states: np.ndarray
    guess_inputs: np.ndarray
    cost: CostParameters
    collision: CollisionParameters


@dataclass(frozen=True)
class MPCSolution:
    """Result of one solve.

    Attributes:
        states: planned states ``(N + 1, nx)`` (``states[0] = x_init``).
        inputs: planned inputs ``(N, nu)``.
        slacks: collision slack of steps ``1..N`` ``(N,)`` (constraint units, >= 0).
        limit_slacks: state-limit slack of steps ``1..N`` ``(N,)`` (row units of
            ``model.state_limits``: rad, m or m/s; >= 0); zeros for a model without limits.
        relinearised: the warm start violated the state limits by more than
            ``ChanceConstrainedMPC.relinearise_above`` and was replaced by the level-out
            rollout (see :class:`ChanceConstrainedMPC`).
        multipliers: multipliers of the collision rows ``(N, M)`` (>= 0; > 0 = active).
        success: the solver reported success and returned finite numbers.
        status: the solver's return status.
        iterations: solver iterations (QP iterations for RTI, IPOPT iterations otherwise).
        solve_time: wall time of :meth:`ChanceConstrainedMPC.solve` (s).
        cpu_time: its process CPU time (s): the same minus time the OS gave to other processes.
        jacobians: ``A_k = df/dx (x_k, u_k)`` ``(N, nx, nx)`` at the linearisation point (RTI:
            the warm start; IPOPT: the solution), for the next solve's covariance propagation.
    """

    states: np.ndarray
    inputs: np.ndarray
    slacks: np.ndarray
    multipliers: np.ndarray
    success: bool
    status: str
    iterations: int
    solve_time: float
    cpu_time: float
    jacobians: np.ndarray
    limit_slacks: np.ndarray
    relinearised: bool


@dataclass(frozen=True)
class _Layout:
    """Index arrays of the decision vector ``w`` and the constraint vector."""

    states: np.ndarray  # (N + 1, nx) indices into w
    inputs: np.ndarray  # (N, nu)
    slacks: np.ndarray  # (N,)
    collision_rows: np.ndarray  # (N, M) indices into the constraint vector
    limit_slacks: np.ndarray | None  # (N,) indices into w (None: the model has no limits)
    limit_rows: np.ndarray | None  # (N, L') one-sided limit rows in the constraint vector
    n_w: int
    n_g: int


def filter_cost(
    model: RobotModel,
    horizon: int,
    u_nominal: np.ndarray,
    plan_weight: float = 0.05,
) -> CostParameters:
    """Safety-filter cost: ``||u_0 - u_nominal||^2_W`` plus the continuation terms
    ``s_c plan_weight sum_{k>=1} ||u_k - u_c||^2_W + sum_{k>=2} ||x_k - x_c||^2_{Q_c}``.

    ``W = diag(4 / (u_high - u_low)^2)`` measures inputs in action units (the env's ``[-1, 1]``
    box), so the first input is projected onto the safe set in that metric. The rest of the
    plan follows the model's continuation ``(u_c, x_c, Q_c)`` with its input weights scaled
    by ``s_c`` (:meth:`pcc_envs.kinematics.Kinematics.filter_continuation`: the unicycle holds
    the nominal command, ``u_c = u_nominal``, ``s_c = 1``, ``Q_c = 0``; the quadrotor comes
    to rest).
    """
    weight = _input_weight(model)
    continuation = model.kinematics.filter_continuation(model, u_nominal)
    nx, nu = model.state_dim, model.input_dim
    u_weight, u_ref = np.empty((horizon, nu)), np.empty((horizon, nu))
    x_weight, x_ref = np.empty((horizon, nx)), np.empty((horizon, nx))
    u_weight[1:], u_weight[0] = continuation.input_scale * plan_weight * weight, weight
    u_ref[1:], u_ref[0] = continuation.inputs, u_nominal
    x_weight[1:] = continuation.state_weights
    x_weight[0] = 0.0  # no state term on x_1: u_0 is the nominal command projected, alone
    x_ref[:] = continuation.states
    return CostParameters(u_ref=u_ref, u_weight=u_weight, x_ref=x_ref, x_weight=x_weight)


def goal_cost(
    model: RobotModel,
    horizon: int,
    goal: np.ndarray,
    position_weight: float = 1.0,
    terminal_factor: float = 5.0,
    input_weight: float = 0.02,
) -> CostParameters:
    """Goal-tracking cost (the paper's MPC): positions towards ``goal`` (m), inputs towards
    ``model.fallback_input`` (brake / hover), terminal stage ``terminal_factor`` times heavier.

    Beyond the position, the state reference is the model's
    (:meth:`pcc_envs.kinematics.Kinematics.goal_reference`: the quadrotor also tracks a level
    attitude and zero velocity with small weights, so the plan settles at the goal).
    """
    x_ref, x_weight = model.kinematics.goal_reference(goal, position_weight)
    x_weights = np.tile(x_weight, (horizon, 1))
    x_weights[-1] *= terminal_factor
    return CostParameters(
        u_ref=np.tile(model.fallback_input, (horizon, 1)),
        u_weight=np.tile(input_weight * _input_weight(model), (horizon, 1)),
        x_ref=np.tile(x_ref, (horizon, 1)),
        x_weight=x_weights,
    )


def _input_weight(model: RobotModel) -> np.ndarray:
    return 4.0 / (model.u_high - model.u_low) ** 2


class ChanceConstrainedMPC:
    """The chance-constrained MPC of the module docstring for one model and size.

    Args:
        model: robot model (the same CasADi ``f`` the simulator uses).
        horizon: number of steps ``N``.
        max_neighbours: neighbour slots ``M`` (unused slots are switched off by parameters).
        solver: one of :data:`SOLVERS`.
        slack_weights: ``(rho_1, rho_2)`` of the slack penalty ``rho_1 s + rho_2 s^2``.
        limit_weights: ``(rho_1, rho_2)`` of the state-limit slack penalty (models with
            ``state_limits`` only). Default ``(1e2, 1e1)``: below the collision penalty, so
            when both cannot hold the plan gives way on the operating limit, and far above the
            filter cost's sensitivity, so a limit that can hold does (exact penalty).
        relinearise_above: models with ``state_limits`` only: when the warm start's states
            violate an attitude row (``state_limits.attitude_rows``, the quadrotor's tilt) by
            more than this (row units, about rad: default 0.5, i.e. a tilt near 70 deg for the
            default 40 deg limit), the QP is linearised instead along
            :func:`pcc_envs.scripted.level_out_rollout` from ``x_init`` (level out and stop).
            A linearisation along a tumbling trajectory (e.g. a cold start that holds a
            nominal body rate for the whole horizon) gives plans that are meaningless for the
            nonlinear model. ``None`` switches this off. The collision rows stay valid for
            any linearisation point (they are convex).

    The CasADi functions are built once per ``(model dynamics, horizon, max_neighbours,
    solver)`` and shared by every instance (models compared by value, :func:`_model_key`).
    Copies and pickles carry the arguments and rebuild (cached).
    """

    def __init__(
        self,
        model: RobotModel,
        horizon: int,
        max_neighbours: int,
        solver: str = "hpipm",
        slack_weights: tuple[float, float] = (1e3, 1e1),
        limit_weights: tuple[float, float] = (1e2, 1e1),
        relinearise_above: float | None = 0.5,
    ):
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver {solver!r}; valid solvers: {', '.join(SOLVERS)}")
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon}")
        if int(max_neighbours) != max_neighbours or max_neighbours < 1:
            raise ValueError(f"max_neighbours must be a positive integer, got {max_neighbours}")
        for name, weights in (("slack_weights", slack_weights), ("limit_weights", limit_weights)):
            if not (len(weights) == 2 and weights[0] > 0 and weights[1] > 0):
                raise ValueError(f"{name} must be two positive numbers, got {weights}")
        self.model = model
        self.horizon = int(horizon)
        self.max_neighbours = int(max_neighbours)
        self.solver = solver
        self.slack_weights = (float(slack_weights[0]), float(slack_weights[1]))
        self.limit_weights = (float(limit_weights[0]), float(limit_weights[1]))
        if relinearise_above is not None and not relinearise_above >= 0:
            raise ValueError(f"relinearise_above must be >= 0 or None, got {relinearise_above}")
        self.relinearise_above = None if relinearise_above is None else float(relinearise_above)
        self._limits = model.state_limits
        self._problem = _problem_for(model, self.horizon, self.max_neighbours, solver)
        layout = self._problem.layout
        self._lbx = np.full(layout.n_w, -np.inf)
        self._ubx = np.full(layout.n_w, np.inf)
        self._lbx[layout.inputs] = model.u_low
        self._ubx[layout.inputs] = model.u_high
        self._lbx[layout.slacks] = 0.0
        if layout.limit_slacks is not None:
            self._lbx[layout.limit_slacks] = 0.0
        sizes = parameter_sizes(model, self.horizon, self.max_neighbours)
        self._param_slices = _parameter_slices(sizes)
        self._params = np.zeros(sum(sizes.values()))
        self._params[self._param_slices["slack_weights"]] = self.slack_weights
        if self._limits is not None:
            self._params[self._param_slices["limit_weights"]] = self.limit_weights

    def __getstate__(self) -> dict:
        return {
            "model": self.model,
            "horizon": self.horizon,
            "max_neighbours": self.max_neighbours,
            "solver": self.solver,
            "slack_weights": self.slack_weights,
            "limit_weights": self.limit_weights,
            "relinearise_above": self.relinearise_above,
        }

    def __setstate__(self, state: dict) -> None:
        self.__init__(**state)

    def solve(self, problem: MPCProblem) -> MPCSolution:
        """Solve ``problem`` once from its warm start.

        RTI solvers linearise at the warm start and solve one QP; IPOPT iterates to
        convergence. Solver exceptions and non-finite results are reported as
        ``success=False`` (the warm start is returned), never raised.
        """
        start, start_cpu = time.perf_counter(), time.process_time()
        layout = self._problem.layout
        x_init, cost, collision = problem.x_init, problem.cost, problem.collision
        params = self._params  # written in place: the layout of parameter_sizes
        part = self._param_slices
        params[part["x_init"]] = x_init
        params[part["u_ref"]] = cost.u_ref.ravel()
        params[part["u_weight"]] = cost.u_weight.ravel()
        params[part["x_ref"]] = cost.x_ref.ravel()
        params[part["x_weight"]] = cost.x_weight.ravel()
        params[part["centres"]] = collision.centres.ravel()
        params[part["quadratic"]] = collision.quadratic.ravel()
        params[part["linear"]] = collision.linear.ravel()
        params[part["offset"]] = collision.offset.ravel()
        guess_states, guess_inputs = problem.guess_states, problem.guess_inputs
        relinearised = False
        if layout.limit_slacks is not None:
            violations = self._limits.violations(guess_states[1:])  # (N, L)
            attitude = list(self._limits.attitude_rows)
            limit = self.relinearise_above
            if limit is not None and attitude and violations[:, attitude].max() > limit:
                guess_states, guess_inputs = level_out_rollout(self.model, x_init, self.horizon)
                violations = self._limits.violations(guess_states[1:])
                relinearised = True
            violation = violations.max(axis=1)
        w0 = np.zeros(layout.n_w)
        w0[layout.states] = guess_states
        w0[layout.inputs] = guess_inputs
        guess_positions = guess_states[1:, : self.model.position_dim]
        w0[layout.slacks] = np.maximum(0.0, -collision.values(guess_positions).min(axis=1))
        if layout.limit_slacks is not None:
            w0[layout.limit_slacks] = violation
        lbx, ubx = self._lbx, self._ubx  # only x_0's bounds change between solves
        lbx[layout.states[0]] = ubx[layout.states[0]] = x_init
        try:
            w, lam_g, jac, success, status, iterations = self._problem.run(w0, params, lbx, ubx)
        except RuntimeError as error:  # a solver crash is reported, never raised
            w, lam_g, jac = w0, np.zeros(layout.n_g), None
            success, status, iterations = False, f"exception: {error}", 0
        if not (np.isfinite(w).all() and np.isfinite(lam_g).all()):
            w, lam_g, jac = w0, np.zeros(layout.n_g), None
            success, status = False, f"non-finite solution ({status})"
        if jac is None:
            jac = self._problem.jacobians(w0)
        return MPCSolution(
            states=w[layout.states],
            inputs=np.clip(w[layout.inputs], self.model.u_low, self.model.u_high),
            slacks=np.maximum(w[layout.slacks], 0.0),
            multipliers=np.maximum(-lam_g[layout.collision_rows], 0.0),
            success=bool(success),
            status=status,
            iterations=int(iterations),
            solve_time=time.perf_counter() - start,
            cpu_time=time.process_time() - start_cpu,
            jacobians=jac,
            limit_slacks=(
                np.zeros(self.horizon)
                if layout.limit_slacks is None
                else np.maximum(w[layout.limit_slacks], 0.0)
            ),
            relinearised=relinearised,
        )


@dataclass(frozen=True)
class _Problem:
    """Built CasADi functions of one problem size.

    ``rti(w_bar, p, lbx, ubx) -> (w, lam_a, A)`` linearises at ``w_bar`` and solves the QP in
    one CasADi call (no Python round trip of the QP matrices); ``nlp`` is the IPOPT solver;
    ``dynamics_jacobian(w) -> A`` gives the blocks ``A_k`` stacked as ``(nx, N * nx)``.
    """

    layout: _Layout
    rti: _RTI | None
    nlp: ca.Function | None
    dynamics_jacobian: ca.Function
    lbg: np.ndarray
    ubg: np.ndarray

    def run(
        self, w0: np.ndarray, params: np.ndarray, lbx: np.ndarray, ubx: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, bool, str, int]:
        """Solve; returns ``w, lam_g, A (or None), success, status, iterations``."""
        if self.rti is not None:
            w, lam_g, jac = self.rti(w0, params, lbx, ubx)
            stats = self.rti.stats()  # the embedded QP solver's statistics
            jac = self._blocks(jac)
        else:
            sol = self.nlp(x0=w0, p=params, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
            w, lam_g, jac = sol["x"], sol["lam_g"], None
            stats = self.nlp.stats()
        status = _named_status(stats.get("return_status", ""))
        return (
            np.asarray(w).ravel(),
            np.asarray(lam_g).ravel(),
            jac,
            bool(stats.get("success", False)),
            status,
            int(stats.get("iter_count", -1)),
        )

    def jacobians(self, w: np.ndarray) -> np.ndarray:
        """``A_k`` ``(N, nx, nx)`` at the states and inputs of ``w``."""
        return self._blocks(self.dynamics_jacobian(w))

    def _blocks(self, stacked: np.ndarray | ca.DM) -> np.ndarray:
        """``(nx, N * nx)`` column-major (flat buffer or DM) to ``(N, nx, nx)``."""
        nx = self.layout.states.shape[1]
        flat = np.asarray(stacked).ravel(order="F")
        return flat.reshape(-1, nx, nx).transpose(0, 2, 1)


_HPIPM_STATUS = {
    0: "success",
    1: "maximum iterations reached",
    2: "minimum step length reached",
    3: "NaN in the solution",
    4: "inconsistent equality constraints",
}


def _named_status(status: object) -> str:
    """The solver's status as text; HPIPM's integer codes (hpipm ``hpipm_status``) get their
    name, e.g. ``"1 (maximum iterations reached)"``."""
    text = str(status)
    try:
        code = int(text)
    except ValueError:
        return text
    return f"{code} ({_HPIPM_STATUS[code]})" if code in _HPIPM_STATUS else text


class _RTI:
    """The RTI function ``rti(w_bar, p, lbx, ubx) -> (w, lam_a, A)`` called through
    :class:`~pcc_envs.models.BufferedFunction`, with the QP data compiled to C
    (:mod:`pcc_envs.codegen`).

    Until the compiled library of the QP-data function is ready (built in the background on
    first use, then cached on disk) the interpreted function is used; the switch happens
    between two calls. Both run the same instruction sequence, so the switch does not change
    the numbers.
    """

    def __init__(self, make: Callable[[ca.Function], ca.Function], qp_data: ca.Function,
                 work: int):
        self._make = make
        self.build = codegen.build(qp_data, _CODEGEN_MIN_INSTRUCTIONS, work)
        compiled = self.build.poll()
        self._call = BufferedFunction(make(compiled if compiled is not None else qp_data))
        self._pending = compiled is None and self.build.reason == "pending"

    @property
    def compiled(self) -> bool:
        """Whether the compiled QP-data function is in use."""
        return self.build.ready and not self._pending

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        if self._pending:
            compiled = self.build.poll()
            if compiled is not None:
                self._call = BufferedFunction(self._make(compiled))
            self._pending = compiled is None and self.build.reason == "pending"
        return self._call(*args)

    def stats(self) -> dict:
        """Statistics of the last call (those of its QP solver)."""
        return self._call.stats()


def _one_sided_limits(model: RobotModel) -> list[tuple[int, float, float]]:
    """The state-limit rows as one-sided ``(row index, sign, bound)``:
    ``sign * h_i(x) + sigma >= sign * bound``."""
    limits, rows = model.state_limits, []
    if limits is not None:
        for i in range(limits.size):
            if np.isfinite(limits.lower[i]):
                rows.append((i, 1.0, float(limits.lower[i])))
            if np.isfinite(limits.upper[i]):
                rows.append((i, -1.0, -float(limits.upper[i])))
    return rows


def parameter_sizes(model: RobotModel, horizon: int, max_neighbours: int) -> dict[str, int]:
    """Sizes of the parameter vector's parts, in packing order (each part C-ordered)."""
    nx, nu, d = model.state_dim, model.input_dim, model.position_dim
    n, m = horizon, max_neighbours
    return {
        "x_init": nx,
        "u_ref": n * nu,
        "u_weight": n * nu,
        "x_ref": n * nx,
        "x_weight": n * nx,
        "slack_weights": 2,
        "limit_weights": 2 if _one_sided_limits(model) else 0,
        "centres": n * m * d,
        "quadratic": n * m * d * d,
        "linear": n * m * d,
        "offset": n * m,
    }


def _parameter_slices(sizes: dict[str, int]) -> dict[str, slice]:
    slices, start = {}, 0
    for name, size in sizes.items():
        slices[name] = slice(start, start + size)
        start += size
    return slices


@dataclass
class _Symbols:
    """The named CasADi variables of one problem: parameters ``p`` (by part), states ``x_k``,
    inputs ``u_k``, collision slacks ``s_{k+1}`` and state-limit slacks ``sigma_{k+1}``."""

    p: ca.SX
    part: dict[str, ca.SX]
    xs: list[ca.SX]
    us: list[ca.SX]
    ss: list[ca.SX]  # ss[k]: the collision slack of step k + 1
    ls: list[ca.SX]  # ls[k]: the state-limit slack of step k + 1 (empty without limits)

    def column(self, name: str, rows: int, index: int) -> ca.SX:
        """Row ``index`` of a C-ordered ``(.., rows)`` part (a column of its column-major
        reshape)."""
        return ca.reshape(self.part[name], rows, -1)[:, index]


def _symbols(model: RobotModel, n: int, m: int, has_limits: bool) -> _Symbols:
    nx, nu = model.state_dim, model.input_dim
    sizes = parameter_sizes(model, n, m)
    p = ca.SX.sym("p", sum(sizes.values()))
    part = {name: p[where] for name, where in _parameter_slices(sizes).items()}
    return _Symbols(
        p=p,
        part=part,
        xs=[ca.SX.sym(f"x_{k}", nx) for k in range(n + 1)],
        us=[ca.SX.sym(f"u_{k}", nu) for k in range(n)],
        ss=[ca.SX.sym(f"s_{k + 1}") for k in range(n)],
        ls=[ca.SX.sym(f"sigma_{k + 1}") for k in range(n)] if has_limits else [],
    )


def _cost(sym: _Symbols, nx: int, nu: int, n: int) -> ca.SX:
    """The cost of the module docstring, accumulated stage by stage: state tracking of step
    ``k``, then input tracking, collision-slack and state-limit-slack penalties of stage ``k``."""
    rho_1, rho_2 = sym.part["slack_weights"][0], sym.part["slack_weights"][1]
    if sym.ls:
        tau_1, tau_2 = sym.part["limit_weights"][0], sym.part["limit_weights"][1]
    cost = 0
    for k in range(n + 1):
        if k > 0:  # (x_k - xr_k)^T diag(wx_k) (x_k - xr_k)
            dx = sym.xs[k] - sym.column("x_ref", nx, k - 1)
            cost += ca.dot(sym.column("x_weight", nx, k - 1) * dx, dx)
        if k == n:
            break
        du = sym.us[k] - sym.column("u_ref", nu, k)  # (u_k - ur_k)^T diag(wu_k) (u_k - ur_k)
        cost += ca.dot(sym.column("u_weight", nu, k) * du, du) + rho_1 * sym.ss[k] + (
            rho_2 * sym.ss[k] ** 2)  # + rho_1 s_{k+1} + rho_2 s_{k+1}^2
        if sym.ls:  # + tau_1 sigma_{k+1} + tau_2 sigma_{k+1}^2
            cost += tau_1 * sym.ls[k] + tau_2 * sym.ls[k] ** 2
    return cost


def _collision_rows(sym: _Symbols, x_next: ca.SX, k: int, d: int, m: int) -> ca.SX:
    """``g_kj(p_{k+1} - m_kj) + s_{k+1} >= 0`` for every neighbour slot ``j``, with
    ``p_{k+1}`` written through ``f(x_k, u_k)``."""
    part, rows = sym.part, []
    for j in range(m):
        pair = k * m + j
        rel = x_next[:d] - part["centres"][pair * d : (pair + 1) * d]
        quad = ca.reshape(part["quadratic"][pair * d * d : (pair + 1) * d * d], d, d).T
        lin = part["linear"][pair * d : (pair + 1) * d]
        rows.append(casadi_constraint(rel, quad, lin, part["offset"][pair]) + sym.ss[k])
    return ca.vertcat(*rows)


@dataclass
class _Rows:
    """Decision vector ``w``, constraint vector ``g`` with its bounds, and their layout."""

    w: ca.SX
    g: ca.SX
    lbg: np.ndarray
    ubg: np.ndarray
    layout: _Layout


def _rows(model: RobotModel, sym: _Symbols, n: int, m: int) -> _Rows:
    """``w = [x_0, (u_0, s_1[, sigma_1]), x_1, ...]`` and the rows of every stage ``k`` in
    HPIPM order: the gap ``f(x_k, u_k) - x_{k+1} = 0``, the collision rows of step ``k + 1``
    and its state-limit rows ``lower_i - sigma <= h_i(f(x_k, u_k)) <= upper_i + sigma``, all
    written through ``f(x_k, u_k)`` so that every row involves stage-``k`` variables only."""
    nx, nu, d = model.state_dim, model.input_dim, model.position_dim
    one_sided = _one_sided_limits(model)
    n_l = len(one_sided)
    w_parts, g_parts = [], []
    state_idx, input_idx, slack_idx, row_idx = [], [], [], []
    limit_slack_idx, limit_row_idx, limit_bounds = [], [], []
    n_w = n_g = 0
    for k in range(n + 1):
        state_idx.append(np.arange(n_w, n_w + nx))
        w_parts.append(sym.xs[k])
        n_w += nx
        if k == n:
            break
        input_idx.append(np.arange(n_w, n_w + nu))
        slack_idx.append(n_w + nu)
        w_parts += [sym.us[k], sym.ss[k]]
        n_w += nu + 1
        if n_l:
            limit_slack_idx.append(n_w)
            w_parts.append(sym.ls[k])
            n_w += 1
        x_next = model.f(sym.xs[k], sym.us[k])
        g_parts.append(x_next - sym.xs[k + 1])  # dynamics: x_{k+1} = f(x_k, u_k)
        n_g += nx
        row_idx.append(np.arange(n_g, n_g + m))
        g_parts.append(_collision_rows(sym, x_next, k, d, m))  # chance constraints, step k+1
        n_g += m
        if n_l:  # state limits of step k + 1, one shared slack
            h = model.state_limits.rows(x_next)
            g_parts.append(ca.vertcat(*[sign * h[i] + sym.ls[k] for i, sign, _ in one_sided]))
            limit_row_idx.append(np.arange(n_g, n_g + n_l))
            limit_bounds.append([bound for _, _, bound in one_sided])
            n_g += n_l
    layout = _Layout(
        states=np.array(state_idx),
        inputs=np.array(input_idx),
        slacks=np.array(slack_idx),
        collision_rows=np.array(row_idx),
        limit_slacks=np.array(limit_slack_idx) if n_l else None,
        limit_rows=np.array(limit_row_idx) if n_l else None,
        n_w=n_w,
        n_g=n_g,
    )
    lbg, ubg = np.zeros(n_g), np.zeros(n_g)
    ubg[layout.collision_rows] = np.inf
    if n_l:
        lbg[layout.limit_rows] = np.array(limit_bounds)
        ubg[layout.limit_rows] = np.inf
    return _Rows(ca.vertcat(*w_parts), ca.vertcat(*g_parts), lbg, ubg, layout)


def _rti(model: RobotModel, rows: _Rows, cost: ca.SX, p: ca.SX, jac: ca.SX,
         n: int, m: int, solver: str) -> _RTI:
    """The RTI function: a QP in ``w`` itself (not in a step), with the dynamics and collision
    rows linearised at ``w_bar``, solved in the same CasADi call as its data (the QP-data
    function: :func:`_stage_data` mapped over the stages, and the cost's Hessian and gradient,
    which depend on the parameters only; ``jac`` is the whole Jacobian of the rows, for its
    sparsity)."""
    w, layout = rows.w, rows.layout
    n_w = layout.n_w
    hess, grad = ca.hessian(cost, w)  # constant in w: the cost is quadratic
    q = ca.substitute(grad - ca.mtimes(hess, w), w, ca.DM.zeros(n_w))
    cost_data = ca.Function("pcc_mpc_cost_data", [p], [hess, q])
    stage, stage_w, stage_p, order = _stage_data(model, rows, p, jac.sparsity(), n, m)
    w_bar, p_in = ca.MX.sym("w_bar", n_w), ca.MX.sym("p", p.numel())
    nonzeros, shift, blocks = stage.map(n)(
        ca.reshape(w_bar[stage_w.ravel(order="F").tolist()], stage_w.shape[0], n),
        ca.reshape(p_in[stage_p.ravel(order="F").tolist()], stage_p.shape[0], n))
    a = ca.MX(jac.sparsity(), ca.vec(nonzeros)[order])  # the stages' entries, in A's order
    shift = ca.vec(shift)  # rows are stage-ordered
    qp_data = ca.Function(
        "pcc_mpc_qp_data",
        [w_bar, p_in],
        [*cost_data(p_in), a, ca.DM(rows.lbg) + shift, ca.DM(rows.ubg) + shift, blocks],
    )
    work = n * stage.n_instructions() + cost_data.n_instructions()
    options = {**_QP_OPTIONS[solver], "error_on_fail": False}
    if solver == "hpipm":
        n_l = 0 if layout.limit_rows is None else layout.limit_rows.shape[1]
        nx, nu = model.state_dim, model.input_dim
        n_c = nu + 1 + int(n_l > 0)  # stage controls: inputs, collision (and limit) slack
        options.update(N=n, nx=[nx] * (n + 1), nu=[n_c] * n + [0], ng=[m + n_l] * n + [0])
        blasfeo.in_use()  # loads PCC_BLASFEO's library before CasADi loads its HPIPM plugin
    qp = ca.conic("pcc_mpc_qp", solver, {"h": hess.sparsity(), "a": a.sparsity()}, options)
    w_in, p_in = ca.MX.sym("w_bar", n_w), ca.MX.sym("p", p.numel())
    lbx_in, ubx_in = ca.MX.sym("lbx", n_w), ca.MX.sym("ubx", n_w)

    def rti_function(data: ca.Function) -> ca.Function:
        h_, q_, a_, lba_, uba_, blocks_ = data(w_in, p_in)
        sol = qp(h=h_, g=q_, a=a_, lba=lba_, uba=uba_, lbx=lbx_in, ubx=ubx_in, x0=w_in)
        return ca.Function(
            "pcc_mpc_rti",
            [w_in, p_in, lbx_in, ubx_in],
            [ca.densify(sol["x"]), ca.densify(sol["lam_a"]), ca.densify(blocks_)],
        )

    return _RTI(rti_function, qp_data, work)


def _stage_data(model: RobotModel, rows: _Rows, p: ca.SX, sparsity: ca.Sparsity, n: int,
                m: int) -> tuple[ca.Function, np.ndarray, np.ndarray, list[int]]:
    """The linearised rows of one stage, the same function for every stage: ``stage(w_k,
    p_k) -> (the nonzeros of d g_k / d w_k, d g_k / d w_k w_k - g_k, A_k)`` on the stage's
    variables ``w_k = (x_k, u_k, s_{k+1}[, sigma_{k+1}], x_{k+1})`` and the collision
    parameters of step ``k + 1``; with the indices of every stage's ``w_k`` in ``w`` and
    ``p_k`` in ``p`` (columns ``k``), and where each nonzero of the whole Jacobian ``d g / d
    w`` (of ``sparsity``) is among the stages' nonzeros (stage ``k``'s after stage
    ``k - 1``'s).

    Mapped over the horizon this is the arithmetic of the whole problem's Jacobian, entry by
    entry (the same expressions, so the same numbers), but compiled it is one stage's code in
    a loop: the whole expression's straight-line code grows with the horizon until the rest
    of a filter step evicts it from the caches between two calls.
    """
    w, g, layout = rows.w, rows.g, rows.layout
    nx, d = model.state_dim, model.position_dim
    n_l = 0 if layout.limit_rows is None else layout.limit_rows.shape[1]
    limit_slacks = [] if layout.limit_slacks is None else [layout.limit_slacks]
    stage_w = np.vstack([layout.states[:-1].T, layout.inputs.T, layout.slacks[None],
                         *[s[None] for s in limit_slacks], layout.states[1:].T])  # (n_wk, N)
    stage_rows = layout.collision_rows[:, :1].T - nx + np.arange(nx + m + n_l)[:, None]
    slices = _parameter_slices(parameter_sizes(model, n, m))
    per_step = {"centres": m * d, "quadratic": m * d * d, "linear": m * d, "offset": m}
    stage_p = np.vstack([slices[name].start + k0 + np.arange(n)[None] * size
                         for name, size in per_step.items() for k0 in range(size)])
    rows_0 = g[stage_rows[:, 0].tolist()]
    w_0 = ca.vertcat(*[w[int(i)] for i in stage_w[:, 0]])
    jacobian = ca.jacobian(rows_0, w_0)
    stage = ca.Function("pcc_mpc_stage", [w_0, ca.vertcat(*[p[int(i)] for i in stage_p[:, 0]])],
                        [ca.vertcat(*jacobian.nonzeros()), ca.mtimes(jacobian, w_0) - rows_0,
                         ca.densify(jacobian[:nx, :nx])])
    entry_rows, entry_columns = jacobian.sparsity().get_triplet()
    position = {(int(stage_rows[r, k]), int(stage_w[c, k])): k * len(entry_rows) + e
                for k in range(n)
                for e, (r, c) in enumerate(zip(entry_rows, entry_columns, strict=True))}
    order = [position[int(r), int(c)] for r, c in zip(*sparsity.get_triplet(), strict=True)]
    return stage, stage_w, stage_p, order


def _model_key(model: RobotModel) -> tuple:
    """What the built problem depends on of a model, by value: its name, dynamics, input
    bounds and state limits (CasADi functions by their serialisation)."""
    limits = model.state_limits
    return (
        model.name, model.state_dim, model.input_dim, model.position_dim, model.f.serialize(),
        model.u_low.tobytes(), model.u_high.tobytes(),
        None if limits is None else (limits.rows.serialize(), limits.lower.tobytes(),
                                     limits.upper.tobytes(), tuple(limits.attitude_rows)),
    )


_PROBLEMS: dict[tuple, _Problem] = {}


def _problem_for(model: RobotModel, horizon: int, max_neighbours: int, solver: str) -> _Problem:
    """The built problem of this size, shared by every model with the same dynamics (every
    env makes its own model object; a rebuild costs far more than a filter step)."""
    key = (_model_key(model), horizon, max_neighbours, solver)
    if key not in _PROBLEMS:
        _PROBLEMS[key] = _build(model, horizon, max_neighbours, solver)
    return _PROBLEMS[key]


def _build(model: RobotModel, horizon: int, max_neighbours: int, solver: str) -> _Problem:
    """Build the NLP of the module docstring (SX, stage-ordered) and its solver."""
    nx, nu = model.state_dim, model.input_dim
    n, m = horizon, max_neighbours
    sym = _symbols(model, n, m, bool(_one_sided_limits(model)))
    cost = _cost(sym, nx, nu, n)
    rows = _rows(model, sym, n, m)
    w, g, layout = rows.w, rows.g, rows.layout
    jac = ca.jacobian(g, w)
    gap_rows = np.concatenate([np.arange(r[0] - nx, r[0]) for r in layout.collision_rows])
    # A_k = d gap_k / d x_k, stacked side by side: (nx, N * nx)
    blocks = ca.horzcat(
        *[jac[gap_rows[k * nx : (k + 1) * nx], layout.states[k]] for k in range(n)])
    dynamics_jacobian = ca.Function("pcc_mpc_dynamics_jacobian", [w], [ca.densify(blocks)])
    if solver == "ipopt":
        nlp = ca.nlpsol(
            "pcc_mpc_ipopt", "ipopt", {"x": w, "p": sym.p, "f": cost, "g": g}, _IPOPT_OPTIONS
        )
        return _Problem(layout, None, nlp, dynamics_jacobian, rows.lbg, rows.ubg)
    rti = _rti(model, rows, cost, sym.p, jac, n, m, solver)
    return _Problem(layout, rti, None, dynamics_jacobian, rows.lbg, rows.ubg)
