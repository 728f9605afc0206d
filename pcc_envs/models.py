"""Robot models, written once in CasADi and reused by the simulator, the EKF and the MPC.

Every model is a :class:`RobotModel`: a discrete-time map ``x_next = f(x, u)`` over one control
period ``dt`` (seconds), built from CasADi ``SX`` symbols, so the same definition gives

* numpy evaluation (``model.step`` for one robot, ``model.step_batch`` for many: one mapped
  CasADi call through its zero-copy buffer interface, :class:`BufferedFunction`),
* exact Jacobians ``A = df/dx``, ``B = df/du`` (``model.jacobians_batch``; the EKF uses
  ``model.step_with_jacobian_batch`` for ``f`` and ``A`` in one call),
* symbolic expressions for the MPC (call ``model.f`` on ``MX``/``SX`` arguments).

Conventions: SI units (m, s, rad); the world frame is x-y(-z) with z up; the position of a robot
is always ``x[..., :model.position_dim]``. Inputs are physical (m/s, rad/s, m/s^2), bounded by
``model.u_low``/``model.u_high``.

Models:

* ``unicycle`` -- state ``(x, y, theta)``, input ``(v, omega)``; exact arc integration
  ``x+ = x + v dt sinc(omega dt / 2) cos(theta + omega dt / 2)`` (and ``sin`` for ``y``),
  ``theta+ = theta + omega dt``, which is the paper's kinematics written so that the limit
  ``omega -> 0`` (straight line) is smooth: ``sinc`` switches to its Taylor series near 0.
  Default bounds ``0 <= v <= 0.5`` m/s (no reversing unless ``v_min < 0`` is configured),
  ``|omega| <= 1.5`` rad/s.
* ``quadrotor`` -- the RPG-MPC model: state ``(p (3), q (4, unit quaternion w-x-y-z), v (3))``,
  input ``(T, w_x, w_y, w_z)``: mass-normalised collective thrust (m/s^2, body z axis) and body
  rates (rad/s); ``p' = v``, ``q' = 0.5 q (x) (0, w)``, ``v' = R(q) (0, 0, T) - (0, 0, g)``.
  Integrated with RK4 over ``substeps`` sub-intervals, the quaternion renormalised at the end.
  Bounds ``T in [2, 20]``, ``|w_x|, |w_y| <= 3``, ``|w_z| <= 1``.

State limits (``model.state_limits``, a :class:`StateLimits`): operating limits that the MPC
(:mod:`safety_filter.mpc`) plans within, softly (one slack per planned step, exact penalty);
the simulator does not enforce them. The unicycle has none. The quadrotor's (options of
:func:`quadrotor`, e.g. ``parallel_env(model="quadrotor", model_options={"tilt_max": 0.6})``;
``None`` switches one off):

* ``tilt_max`` (rad, default 0.698 = 40 deg): angle between the body z axis and world z,
  ``cos(tilt) = 1 - 2 (q_x^2 + q_y^2)``, i.e. ``q_x^2 + q_y^2 <= sin^2(tilt_max / 2)``, written
  as the octagon ``|cos(a) q_x + sin(a) q_y| <= sin(tilt_max / 2)``, ``a = 0, 45, 90, 135 deg``
  (linear in ``q``, so it holds exactly on the QP's planned states from any linearisation
  point; exact in those 8 directions, up to 8 % larger in ``sin(tilt/2)`` in between: 43.5 deg
  for the default); rows scaled by 2 so they read as radians of tilt (``2 sin(t/2) ~ t``);
* ``z_min`` (m, default 0.3) and ``z_max`` (m, default ``None``): altitude band
  ``z_min <= p_z <= z_max`` (there is no ground plane);
* ``speed_max`` (m/s, default 4.0): ``sqrt(|v|^2 + 0.1^2) <= sqrt(speed_max^2 + 0.1^2)``
  (m/s; convex and smooth at rest). The QP sees its linearisation at the warm start, the
  half-space ``|v| <= speed_max`` along the warm start's velocity direction: exact when that
  direction holds, vacuous at rest, so a plan may exceed it by second-order terms until the
  next solve. The nominal controllers cruise at about 2 m/s; 4 m/s bounds run-aways while
  staying clear of ordinary encounters.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from pcc_envs import codegen
from pcc_envs.kinematics import GRAVITY, Kinematics, PlanarKinematics, RigidBodyKinematics

# model functions smaller than this stay interpreted: compiling them would not pay back
_CODEGEN_MIN_INSTRUCTIONS = 1_000


class _EvaluatorCache(dict):
    """Buffer evaluators of one model; pickled and copied empty (they hold raw pointers)."""

    def __reduce__(self):
        return (_EvaluatorCache, ())


class BufferedFunction:
    """Call a CasADi function through its zero-copy buffers (no ``DM`` conversions).

    The inputs are copied into, and the outputs read from, numpy arrays that CasADi reads and
    writes in place: by default the dense nonzeros ``(nnz,)`` of each input and output;
    ``input_shapes`` / ``output_shapes`` give other C-order shapes of the same memory. Not
    re-entrant: one call at a time.
    """

    def __init__(self, function: ca.Function,
                 input_shapes: list[tuple[int, ...]] | None = None,
                 output_shapes: list[tuple[int, ...]] | None = None):
        self._buffer, self._evaluate = function.buffer()
        self._inputs = [np.zeros(shape) for shape in input_shapes
                        or [(function.nnz_in(i),) for i in range(function.n_in())]]
        self._outputs = [np.zeros(shape) for shape in output_shapes
                         or [(function.nnz_out(i),) for i in range(function.n_out())]]
        for i, array in enumerate(self._inputs):
            self._buffer.set_arg(i, memoryview(array))
        for i, array in enumerate(self._outputs):
            self._buffer.set_res(i, memoryview(array))

    def evaluate(self, *args: np.ndarray) -> list[np.ndarray]:
        """The outputs of one call: the buffer arrays themselves (the next call overwrites
        them)."""
        for array, value in zip(self._inputs, args, strict=True):
            array[...] = value
        self._evaluate()
        return self._outputs

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        """The outputs of one call, copied."""
        return [out.copy() for out in self.evaluate(*args)]

    def stats(self) -> dict:
        """Statistics of the last call (e.g. those of a QP solver the function wraps)."""
        return self._buffer.stats()


class _BatchEvaluator:
    """Evaluate ``function`` mapped over ``n`` points through a :class:`BufferedFunction`.

    CasADi stores matrices column-major, so the mapped input ``(k, n)`` is exactly the numpy
    array ``(n, k)`` and the mapped output ``(r, n c)`` is ``(n, c, r)``; no ``DM`` conversion.
    """

    interim = False  # whether a compiled library of the function is still being built

    def __init__(self, function: ca.Function, n: int):
        self._call = BufferedFunction(
            function.map(n),
            [(n, function.numel_in(i)) for i in range(function.n_in())],
            [(n, function.size2_out(i), function.size1_out(i)) for i in range(function.n_out())])
        self._squeeze = [function.size2_out(i) == 1 for i in range(function.n_out())]

    def __call__(self, *args: np.ndarray) -> tuple[np.ndarray, ...]:
        return tuple(
            out[:, 0, :].copy() if squeeze else out.transpose(0, 2, 1).copy()
            for out, squeeze in zip(self._call.evaluate(*args), self._squeeze, strict=True)
        )


@dataclass(frozen=True, eq=False)
class StateLimits:
    """Soft operating limits on the state: ``lower <= rows(x) <= upper`` componentwise.

    Attributes:
        names: one label per row (e.g. ``"tilt_0"``, ``"z_min"``).
        rows: ``casadi.Function`` ``x (nx,) -> (L,)``; each row is scaled to a physical unit
            (rad, m or m/s) so that one slack can be shared and its value read as a distance.
        lower / upper: ``(L,)`` bounds, ``-inf`` / ``inf`` where a row is one-sided.
        values: the configured limits by option name (e.g. ``{"tilt_max": 0.698, ...}``), for
            reports; units as documented by the model (``None``: switched off).
        attitude_rows: indices of the rows whose large violation means the state is far
            outside the region where the model's linearisation is useful (quadrotor: the tilt
            rows); the MPC re-linearises a warm start that violates them
            (``ChanceConstrainedMPC(relinearise_above=...)``).
    """

    names: tuple[str, ...]
    rows: ca.Function
    lower: np.ndarray
    upper: np.ndarray
    values: dict[str, float | None]
    attitude_rows: tuple[int, ...] = ()
    _evaluators: _EvaluatorCache = field(default_factory=lambda: _EvaluatorCache(), repr=False)

    @property
    def size(self) -> int:
        return len(self.names)

    def evaluate(self, states: np.ndarray) -> np.ndarray:
        """The rows at states ``(n, nx)``: ``(n, L)``."""
        states = np.atleast_2d(np.asarray(states, dtype=float))
        n = len(states)
        if n not in self._evaluators:
            self._evaluators[n] = _BatchEvaluator(self.rows, n)
        return self._evaluators[n](states)[0]

    def violations(self, states: np.ndarray) -> np.ndarray:
        """Violation of every row at states ``(n, nx)``: ``(n, L)`` (row units, >= 0)."""
        values = self.evaluate(states)
        return np.maximum(np.maximum(self.lower - values, values - self.upper), 0.0)

    def violation(self, states: np.ndarray) -> np.ndarray:
        """Largest row violation of each state ``(n, nx) -> (n,)`` (row units, >= 0)."""
        return self.violations(states).max(axis=1)


def tilt_angle(states: np.ndarray) -> np.ndarray:
    """Quadrotor tilt (rad): angle between body z and world z, of states ``(..., 10)``."""
    q = np.asarray(states)[..., 3:7]
    cos_tilt = (q[..., 0] ** 2 + q[..., 3] ** 2 - q[..., 1] ** 2 - q[..., 2] ** 2) / np.sum(
        q**2, axis=-1
    )
    return np.arccos(np.clip(cos_tilt, -1.0, 1.0))


@dataclass(frozen=True, eq=False)
class RobotModel:
    """A discrete-time robot model ``x_next = f(x, u)`` with CasADi and numpy faces.

    Attributes:
        name: ``"unicycle"`` or ``"quadrotor"``.
        dt: control period in seconds (one call of ``f``).
        state_names / input_names: labels of the state and input components.
        position_dim: 2 (planar) or 3; the position is ``x[:position_dim]``.
        u_low / u_high: physical input bounds (same units as ``input_names``).
        f: ``casadi.Function`` ``(x, u) -> x_next`` (SX-based, accepts SX/MX/DM arguments).
        measurement_indices: state components measured by the pose sensor (mocap-like).
        angle_indices: state components that are angles (wrapped to (-pi, pi] in innovations).
        fallback_input: the documented safe input (unicycle: brake ``(0, 0)``; quadrotor: hover
            ``(g, 0, 0, 0)``).
        state_limits: soft operating limits the MPC plans within (:class:`StateLimits`), or
            ``None`` (unicycle).
        kinematics: the model-specific geometry and scripted control laws
            (:class:`pcc_envs.kinematics.Kinematics`).
        default_horizon: MPC planning steps when none is asked for (the paper's 1 s for the
            unicycle, 2 s for the quadrotor).
        default_refinements: extra real-time iterations the safety filter spends on a step
            whose first plan needs slack, when none is asked for (quadrotor 2: its attitude
            dynamics move far from one linearisation in aggressive flight; unicycle 0).
        stop_action: name of the model's last-resort fallback manoeuvre, as the safety filter
            reports it (unicycle ``"brake"``, quadrotor ``"level_out"``: decelerate and level).
        default_coordination: how robots of this model plan within one env step when none is
            asked for (:mod:`safety_filter.coordination`; quadrotor ``"sequential"``: fast
            3-D re-planning made simultaneous planners swerve into each other; unicycle
            ``"simultaneous"``).
        jacobian_template: the structure of ``A = df/dx`` ``(nx, nx)``: the value of every
            entry that does not depend on ``(x, u)`` (structural zeros included) and ``nan``
            where it does; :func:`pcc_envs.ekf.propagate_covariance` skips the arithmetic
            that the constant entries make unnecessary.
    """

    name: str
    dt: float
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    position_dim: int
    u_low: np.ndarray
    u_high: np.ndarray
    f: ca.Function
    measurement_indices: tuple[int, ...]
    angle_indices: tuple[int, ...]
    fallback_input: np.ndarray
    _jacobians: ca.Function = field(repr=False)
    _transition: ca.Function = field(repr=False)
    kinematics: Kinematics = field(default_factory=PlanarKinematics, repr=False)
    default_horizon: int = 10
    default_refinements: int = 0
    stop_action: str = "brake"
    default_coordination: str = "simultaneous"
    state_limits: StateLimits | None = None
    jacobian_template: np.ndarray | None = field(default=None, repr=False)
    _evaluators: _EvaluatorCache = field(default_factory=_EvaluatorCache, repr=False)

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def input_dim(self) -> int:
        return len(self.input_names)

    @property
    def measurement_dim(self) -> int:
        return len(self.measurement_indices)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step for one robot: ``x`` shape ``(state_dim,)``, ``u`` ``(input_dim,)``."""
        call = self._evaluators.get("step")
        if call is None:
            call = self._evaluators["step"] = BufferedFunction(self.f)
        return call(np.ravel(x), np.ravel(u))[0]

    def step_batch(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step for ``n`` robots at once: ``x`` ``(n, state_dim)``, ``u`` ``(n, input_dim)``."""
        return self._evaluator(self.f, len(x))(x, u)[0]

    def jacobians_batch(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``A = df/dx`` ``(n, nx, nx)`` and ``B = df/du`` ``(n, nx, nu)`` at ``n`` points."""
        return self._evaluator(self._jacobians, len(x))(x, u)

    def step_with_jacobian_batch(
        self, x: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``f(x, u)`` ``(n, nx)`` and ``A = df/dx`` ``(n, nx, nx)`` in one call (the EKF's
        prediction; cheaper than :meth:`jacobians_batch` as it skips ``B``)."""
        return self._evaluator(self._transition, len(x))(x, u)

    def _evaluator(self, function: ca.Function, n: int) -> _BatchEvaluator:
        """The cached buffer evaluator of ``function`` over ``n`` points (not thread-safe):
        of its compiled library once that is ready (:mod:`pcc_envs.codegen`, built in the
        background on first use; the same numbers), of the interpreted function until then."""
        key = (function.name(), n)
        evaluator = self._evaluators.get(key)
        if evaluator is None or evaluator.interim:
            build = self._evaluators.get(function.name())
            if build is None:
                build = self._evaluators[function.name()] = codegen.build(
                    function, _CODEGEN_MIN_INSTRUCTIONS)
            compiled = build.poll()
            if evaluator is None or compiled is not None:
                evaluator = self._evaluators[key] = _BatchEvaluator(
                    function if compiled is None else compiled, n)
                evaluator.interim = compiled is None and build.reason == "pending"
        return evaluator

    def rollout(self, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """States ``(len(inputs) + 1, nx)`` of applying ``inputs (k, nu)`` open loop from
        ``x0 (nx,)``: ``f`` chained ``k`` times in one CasADi call (``mapaccum``; the numbers
        of ``k`` calls of :meth:`step`)."""
        steps = len(inputs)
        states = np.empty((steps + 1, self.state_dim))
        states[0] = x0
        if steps:
            key = ("rollout", steps)
            if key not in self._evaluators:
                self._evaluators[key] = BufferedFunction(
                    self.f.mapaccum(steps), [(self.state_dim,), (steps, self.input_dim)],
                    [(steps, self.state_dim)])
            states[1:] = self._evaluators[key].evaluate(x0, inputs)[0]
        return states

    def position(self, x: np.ndarray) -> np.ndarray:
        """Positions ``x[..., :position_dim]`` in metres (world frame)."""
        return np.asarray(x)[..., : self.position_dim]

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        """Clip physical inputs to ``[u_low, u_high]``."""
        return np.clip(u, self.u_low, self.u_high)


def _sinc(z: ca.SX) -> ca.SX:
    """``sin(z)/z``, smooth through 0 (Taylor series for ``|z| < 1e-3``, error < 1e-21)."""
    small = ca.fabs(z) < 1e-3
    z_safe = ca.if_else(small, 1.0, z)
    return ca.if_else(small, 1 - z**2 / 6 + z**4 / 120, ca.sin(z_safe) / z_safe)


def _finish(name: str, x: ca.SX, u: ca.SX, x_next: ca.SX, **fields) -> RobotModel:
    f = ca.Function(f"{name}_step", [x, u], [x_next], ["x", "u"], ["x_next"])
    a = ca.densify(ca.jacobian(x_next, x))
    jacobians = ca.Function(
        f"{name}_jacobians", [x, u], [a, ca.densify(ca.jacobian(x_next, u))], ["x", "u"], ["A", "B"]
    )
    transition = ca.Function(f"{name}_transition", [x, u], [x_next, a], ["x", "u"], ["x_next", "A"])
    return RobotModel(name=name, f=f, _jacobians=jacobians, _transition=transition,
                      jacobian_template=_constant_entries(a), **fields)


def _constant_entries(matrix: ca.SX) -> np.ndarray:
    """The entries of a dense ``SX`` matrix that are constants, ``nan`` where they are not."""
    values = np.full(matrix.shape, np.nan)
    for i in range(matrix.shape[0]):
        for j in range(matrix.shape[1]):
            entry = matrix[i, j]
            if entry.is_constant():
                values[i, j] = float(entry)
    return values


def unicycle(
    dt: float = 0.1,
    v_min: float = 0.0,
    v_max: float = 0.5,
    omega_max: float = 1.5,
) -> RobotModel:
    """The paper's unicycle with exact arc integration (see the module docstring)."""
    if not dt > 0:
        raise ValueError(f"unicycle: dt must be > 0 s, got {dt}")
    if not (v_min <= v_max and v_max > 0 and omega_max > 0):
        raise ValueError(
            f"unicycle: need v_min <= v_max, v_max > 0, omega_max > 0; "
            f"got v_min={v_min}, v_max={v_max}, omega_max={omega_max}"
        )
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 2)
    theta, v, omega = x[2], u[0], u[1]
    half = omega * dt / 2
    chord = v * dt * _sinc(half)
    x_next = ca.vertcat(
        x[0] + chord * ca.cos(theta + half),
        x[1] + chord * ca.sin(theta + half),
        theta + omega * dt,
    )
    return _finish(
        "unicycle",
        x,
        u,
        x_next,
        dt=float(dt),
        state_names=("x", "y", "theta"),
        input_names=("v", "omega"),
        position_dim=2,
        u_low=np.array([v_min, -omega_max]),
        u_high=np.array([v_max, omega_max]),
        measurement_indices=(0, 1, 2),
        angle_indices=(2,),
        fallback_input=np.zeros(2),
        kinematics=kinematics("unicycle"),
        default_horizon=10,
        stop_action="brake",
    )


def _quat_multiply(q: ca.SX, r: ca.SX) -> ca.SX:
    """Hamilton product of quaternions stored (w, x, y, z)."""
    w1, x1, y1, z1 = q[0], q[1], q[2], q[3]
    w2, x2, y2, z2 = r[0], r[1], r[2], r[3]
    return ca.vertcat(
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    )


def _body_z_axis(q: ca.SX) -> ca.SX:
    """Third column of the rotation matrix R(q) (body z axis in the world frame)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(2 * (w * y + x * z), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


DEFAULT_TILT_MAX = math.radians(40.0)  # rad
DEFAULT_Z_MIN = 0.3  # m
DEFAULT_SPEED_MAX = 4.0  # m/s
_SPEED_SMOOTHING = 0.1  # m/s


def quadrotor(
    dt: float = 0.1,
    substeps: int = 2,
    thrust_min: float = 2.0,
    thrust_max: float = 20.0,
    rate_xy_max: float = 3.0,
    rate_z_max: float = 1.0,
    tilt_max: float | None = DEFAULT_TILT_MAX,
    z_min: float | None = DEFAULT_Z_MIN,
    z_max: float | None = None,
    speed_max: float | None = DEFAULT_SPEED_MAX,
) -> RobotModel:
    """The RPG-MPC quadrotor, RK4 with ``substeps`` sub-intervals per ``dt``.

    ``tilt_max`` (rad, in ``(0, pi/2)``), ``z_min`` (m, finite) and ``speed_max`` (m/s, > 0) are
    the soft state limits of the module docstring; ``None`` switches a limit off.
    """
    if not dt > 0:
        raise ValueError(f"quadrotor: dt must be > 0 s, got {dt}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"quadrotor: substeps must be a positive integer, got {substeps}")
    if not (0 <= thrust_min < GRAVITY < thrust_max):
        raise ValueError(
            f"quadrotor: need 0 <= thrust_min < g < thrust_max (hover must be feasible); "
            f"got [{thrust_min}, {thrust_max}]"
        )
    if not (rate_xy_max > 0 and rate_z_max > 0):
        raise ValueError("quadrotor: body-rate bounds must be > 0")
    limits = _quadrotor_limits(tilt_max, z_min, z_max, speed_max)
    x = ca.SX.sym("x", 10)
    u = ca.SX.sym("u", 4)

    def derivative(s: ca.SX) -> ca.SX:
        q, vel = s[3:7], s[7:10]
        q_dot = 0.5 * _quat_multiply(q, ca.vertcat(0, u[1], u[2], u[3]))
        v_dot = _body_z_axis(q) * u[0] - ca.vertcat(0, 0, GRAVITY)
        return ca.vertcat(vel, q_dot, v_dot)

    h = dt / substeps
    s = x
    for _ in range(int(substeps)):
        k1 = derivative(s)
        k2 = derivative(s + h / 2 * k1)
        k3 = derivative(s + h / 2 * k2)
        k4 = derivative(s + h * k3)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    q_next = s[3:7] / ca.norm_2(s[3:7])
    x_next = ca.vertcat(s[0:3], q_next, s[7:10])
    return _finish(
        "quadrotor",
        x,
        u,
        x_next,
        dt=float(dt),
        state_names=("px", "py", "pz", "qw", "qx", "qy", "qz", "vx", "vy", "vz"),
        input_names=("thrust", "wx", "wy", "wz"),
        position_dim=3,
        u_low=np.array([thrust_min, -rate_xy_max, -rate_xy_max, -rate_z_max]),
        u_high=np.array([thrust_max, rate_xy_max, rate_xy_max, rate_z_max]),
        measurement_indices=(0, 1, 2, 3, 4, 5, 6),
        angle_indices=(),
        fallback_input=np.array([GRAVITY, 0.0, 0.0, 0.0]),
        kinematics=kinematics("quadrotor"),
        default_horizon=20,
        default_refinements=2,
        stop_action="level_out",
        default_coordination="sequential",
        state_limits=limits,
    )


def _real_option(name: str, value: object) -> float:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not (ok and math.isfinite(value)):
        raise ValueError(f"quadrotor: {name} must be a finite number or None, got {value!r}")
    return float(value)


def _smooth_norm(v: ca.SX, smoothing: float) -> ca.SX:
    """``sqrt(|v|^2 + smoothing^2)``: convex, smooth at 0, ``~|v|`` away from 0."""
    return ca.sqrt(ca.sumsqr(v) + smoothing**2)


def _quadrotor_limits(
    tilt_max: float | None, z_min: float | None, z_max: float | None, speed_max: float | None
) -> StateLimits | None:
    """The quadrotor's :class:`StateLimits` (module docstring), validated."""
    x = ca.SX.sym("x", 10)
    names, rows, lower, upper, values = [], [], [], [], {}
    if tilt_max is not None:
        tilt_max = _real_option("tilt_max", tilt_max)
        if not 0.0 < tilt_max < math.pi / 2:
            raise ValueError(f"quadrotor: tilt_max must be in (0, pi/2) rad, got {tilt_max}")
        bound = 2.0 * math.sin(tilt_max / 2)  # sqrt(q_x^2 + q_y^2) = sin(tilt / 2)
        for k, angle in enumerate((0.0, math.pi / 4, math.pi / 2, 3 * math.pi / 4)):
            names.append(f"tilt_{45 * k}")
            rows.append(2.0 * (math.cos(angle) * x[4] + math.sin(angle) * x[5]))
            lower.append(-bound)
            upper.append(bound)
        values["tilt_max"] = tilt_max
    if z_min is not None or z_max is not None:
        low = -math.inf if z_min is None else _real_option("z_min", z_min)
        high = math.inf if z_max is None else _real_option("z_max", z_max)
        if not low < high:
            raise ValueError(f"quadrotor: need z_min < z_max, got {z_min}, {z_max}")
        names.append("altitude")
        rows.append(x[2])
        lower.append(low)
        upper.append(high)
        values.update({"z_min": z_min, "z_max": z_max})
    if speed_max is not None:
        speed_max = _real_option("speed_max", speed_max)
        if not speed_max > 0:
            raise ValueError(f"quadrotor: speed_max must be > 0 m/s, got {speed_max}")
        names.append("speed_max")
        rows.append(_smooth_norm(x[7:10], _SPEED_SMOOTHING))
        lower.append(-math.inf)
        upper.append(math.hypot(speed_max, _SPEED_SMOOTHING))
        values["speed_max"] = speed_max
    if not names:
        return None
    function = ca.Function("quadrotor_state_limits", [x], [ca.vertcat(*rows)], ["x"], ["rows"])
    attitude = tuple(i for i, name in enumerate(names) if name.startswith("tilt"))
    return StateLimits(tuple(names), function, np.array(lower), np.array(upper), values, attitude)


#: Every model by name: its factory and its :class:`Kinematics` (which :func:`kinematics`
#: returns without building the CasADi functions).
_MODELS: dict[str, tuple[Callable[..., RobotModel], Kinematics]] = {
    "unicycle": (unicycle, PlanarKinematics()),
    "quadrotor": (quadrotor, RigidBodyKinematics()),
}
MODEL_NAMES: tuple[str, ...] = tuple(_MODELS)


def _entry(name: str) -> tuple[Callable[..., RobotModel], Kinematics]:
    if name not in _MODELS:
        raise ValueError(f"unknown model {name!r}; valid models: {', '.join(MODEL_NAMES)}")
    return _MODELS[name]


_BUILT: dict[tuple, RobotModel] = {}


def make_model(name: str, **options) -> RobotModel:
    """The model of a name (``"unicycle"`` or ``"quadrotor"``) with keyword options.

    Models are immutable, so the envs of one process that ask for the same model with the same
    (hashable) options share one object: the safety filter then batches the model calls of
    their robots (:func:`safety_filter.filter.certify_together` groups robots by model)."""
    factory = _entry(name)[0]
    try:
        key = (name, tuple(sorted(options.items())))
        hash(key)
    except TypeError:  # an unhashable option value: a model of its own
        return factory(**options)
    if key not in _BUILT:
        _BUILT[key] = factory(**options)
    return _BUILT[key]


def kinematics(name: str) -> Kinematics:
    """The :class:`Kinematics` of a model name (the one its ``RobotModel`` carries)."""
    return _entry(name)[1]


def model_options(name: str) -> tuple[str, ...]:
    """The keyword options of :func:`make_model` for model ``name`` other than ``dt``."""
    return tuple(option for option in inspect.signature(_entry(name)[0]).parameters
                 if option != "dt")
