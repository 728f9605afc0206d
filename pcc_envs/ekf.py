"""Extended Kalman filter over a :class:`~pcc_envs.models.RobotModel`, batched over robots.

Motion model ``x_{k+1} = f(x_k, u_k) + n_k``, ``n_k ~ N(0, process_cov)``; measurement
``z_k = x_k[model.measurement_indices] + v_k``, ``v_k ~ N(0, measurement_cov)`` (a pose sensor
such as motion capture, as in the paper). Jacobians come from the model's CasADi definition.

All arrays carry a leading robot axis: means ``(n, nx)``, covariances ``(n, nx, nx)``, inputs
``(n, nu)``, measurements ``(n, nz)``. Covariances are kept symmetric; the update uses the
Joseph form. Angle components (``model.angle_indices``) have their innovation wrapped to
``(-pi, pi]`` and their mean wrapped after the update; quaternion means (quadrotor) are
renormalised after the update.
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from pcc_envs import codegen
from pcc_envs.kinematics import wrap_angle
from pcc_envs.models import BufferedFunction, RobotModel

__all__ = ["ExtendedKalmanFilter", "check_covariance", "joseph_update", "propagate_covariance",
           "propagate_covariances", "wrap_angle"]

# recursions smaller than this stay interpreted: compiling them would not pay back
_CODEGEN_MIN_INSTRUCTIONS = 1_000


def _symmetrise(cov: np.ndarray) -> np.ndarray:
    return 0.5 * (cov + np.swapaxes(cov, -1, -2))


def joseph_update(
    cov: np.ndarray, measured: np.ndarray, noise: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman gain and the Joseph-form updated covariance of a measurement of the state
    components ``measured`` with noise covariance ``noise`` ``(nz, nz)``, for covariances
    ``cov`` ``(..., nx, nx)``: ``K = P H^T (H P H^T + R)^-1``,
    ``P+ = (I - K H) P (I - K H)^T + K R K^T`` (``H`` selects ``measured``)."""
    cov_h = cov[..., :, measured]  # P H^T
    gain = cov_h @ np.linalg.inv(cov_h[..., measured, :] + noise)
    i_kh = np.eye(cov.shape[-1]) - gain @ np.eye(cov.shape[-1])[measured]
    updated = (i_kh @ cov @ np.swapaxes(i_kh, -1, -2)
               + gain @ noise @ np.swapaxes(gain, -1, -2))
    return gain, updated


def propagate_covariance(
    cov: np.ndarray,
    jacobians: np.ndarray,
    process_cov: np.ndarray,
    measurement: tuple[tuple[int, ...], np.ndarray] | None = None,
    template: np.ndarray | None = None,
) -> np.ndarray:
    """The EKF's predicted covariances along the Jacobians ``A_k`` ``(N, nx, nx)`` from
    ``P_0 = cov`` ``(nx, nx)``: ``(N + 1, nx, nx)`` (exactly symmetric for ``k >= 1``).

    Without ``measurement``: the open-loop prediction ``P_{k+1} = A_k P_k A_k^T + Q`` (the
    paper's "last-loop" propagation), the covariance of the state ``k`` steps ahead given only
    what is known now. With ``measurement = (measured indices, R)``: the covariance the EKF will
    *predict* at step ``k`` when the pose is measured at every step in between (the Riccati
    recursion ``P_{k+1} = A_k P_k^+ A_k^T + Q``, ``P_k^+`` the Joseph-form update of ``P_k``
    for ``k >= 1``; ``P_1`` is the same in both). Covariances do not depend on the measured
    values, so these are the one-step covariances the robot will plan and account with when
    it reaches step ``k``.

    The recursion is sequential in ``k``, so it runs as one CasADi function per ``(nx, N,
    measured indices, template)`` (built once per process, :func:`_riccati`; compiled to C in
    the background and cached on disk, :mod:`pcc_envs.codegen`) instead of tens of small
    numpy operations per step. ``template`` (a model's
    :attr:`~pcc_envs.models.RobotModel.jacobian_template`) lets that function skip the
    arithmetic of the Jacobians' constant entries; it is used only when every ``A_k`` has
    exactly those constants (else the dense function runs).
    """
    noise = None if measurement is None else (measurement[0], np.asarray(measurement[1])[None])
    return propagate_covariances(np.asarray(cov, dtype=float)[None],
                                 np.asarray(jacobians, dtype=float)[None],
                                 np.asarray(process_cov, dtype=float)[None], noise, template)[0]


def propagate_covariances(
    covs: np.ndarray,
    jacobians: np.ndarray,
    process_covs: np.ndarray,
    measurement: tuple[tuple[int, ...], np.ndarray] | None = None,
    template: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`propagate_covariance` of ``R`` robots in one call: ``covs (R, nx, nx)``,
    ``jacobians (R, N, nx, nx)``, ``process_covs (R, nx, nx)``, ``measurement = (measured
    indices, noise covariances (R, nz, nz))``; returns ``(R, N + 1, nx, nx)``.

    One mapped CasADi function runs the recursion of every robot (the robots whose Jacobians
    have ``template``'s constants together, the others with the dense function), the same
    instructions per robot: each robot gets the numbers of its own call, for the per-call
    cost of one.
    """
    covs = np.asarray(covs, dtype=float)
    jacobians = np.asarray(jacobians, dtype=float)
    process_covs = np.asarray(process_covs, dtype=float)
    count, steps, nx = jacobians.shape[0], jacobians.shape[1], covs.shape[-1]
    measured = None if measurement is None else tuple(int(i) for i in measurement[0])
    noise = None if measurement is None else np.asarray(measurement[1], dtype=float)
    fits = np.zeros(count, dtype=bool)
    if template is not None:  # a robot whose constant entries differ runs the dense function
        fits = ~((jacobians != template) & ~np.isnan(template)).any(axis=(1, 2, 3))
        template = np.asarray(template, dtype=float).tobytes()
    out = np.empty((count, steps + 1, nx, nx))
    for key, rows in ((template, fits), (None, ~fits)):
        if not rows.any():
            continue
        every = bool(rows.all())
        args = [a if every else a[rows] for a in (covs, jacobians, process_covs)
                ] + ([] if noise is None else [noise if every else noise[rows]])
        riccati = _riccati(nx, steps, measured, key, int(rows.sum()))
        result = riccati.evaluate(*(np.ravel(a) for a in args))[0].reshape(-1, steps + 1, nx, nx)
        if every:
            out[...] = result
        else:
            out[rows] = result
    return out


def _riccati(nx: int, steps: int, measured: tuple[int, ...] | None,
             template: bytes | None, count: int = 1) -> BufferedFunction:
    """:func:`_recursion` mapped over ``count`` robots as a buffered function (each input
    and the output: the robots' flattened blocks one after another): the compiled recursion
    once its library is ready (:mod:`pcc_envs.codegen`, built in the background on first
    use), the interpreted one until then, with the same numbers. Not re-entrant, like every
    :class:`~pcc_envs.models.BufferedFunction`."""
    compiled = _build(nx, steps, measured, template).poll() is not None
    return _mapped(nx, steps, measured, template, count, compiled)


@functools.lru_cache(maxsize=256)
def _mapped(nx: int, steps: int, measured: tuple[int, ...] | None, template: bytes | None,
            count: int, compiled: bool) -> BufferedFunction:
    function = (_build(nx, steps, measured, template).poll() if compiled
                else _recursion(nx, steps, measured, template))
    return BufferedFunction(function if count == 1 else function.map(count))


@functools.lru_cache(maxsize=64)
def _build(nx: int, steps: int, measured: tuple[int, ...] | None,
           template: bytes | None) -> codegen.Build:
    """The C build of :func:`_recursion` (started on first use, cached on disk)."""
    work = steps * _step(nx, measured, template).n_instructions()
    return codegen.build(_recursion(nx, steps, measured, template), _CODEGEN_MIN_INSTRUCTIONS,
                         work)


@functools.lru_cache(maxsize=64)
def _recursion(nx: int, steps: int, measured: tuple[int, ...] | None,
               template: bytes | None) -> ca.Function:
    """The recursion of :func:`propagate_covariance` as a CasADi function of the row-major
    flattened ``(P_0, A_0..A_{N-1}, Q[, R])`` to the flattened ``(P_0..P_N)``.

    The first prediction, then one step (update and prediction, :func:`_step`) accumulated
    over the other ``N - 1`` (``mapaccum``): compiled, that is the code of one step in a loop.
    The recursion unrolled into one expression is the same arithmetic, but its compiled code
    grows with ``N`` until the rest of a filter step evicts it from the caches
    between two calls, and then runs no faster than interpreted.
    """
    p0, a, q = ca.MX.sym("p0", nx * nx), ca.MX.sym("a", steps * nx * nx), ca.MX.sym("q", nx * nx)
    inputs = [p0, a, q]
    blocks = ca.reshape(a, nx * nx, steps)  # column k: A_k, row-major flattened
    outputs = [p0]
    if steps > 0:
        outputs.append(_step(nx, None, template)(p0, blocks[:, 0], q))
    if measured is not None:
        inputs.append(ca.MX.sym("r", len(measured) ** 2))
    if steps > 1:
        later = _step(nx, measured, template).mapaccum("pcc_riccati_steps", steps - 1)
        constants = [ca.repmat(x, 1, steps - 1) for x in inputs[2:]]  # Q (and R) every step
        outputs.append(ca.reshape(later(outputs[1], blocks[:, 1:], *constants), -1, 1))
    return ca.Function("pcc_riccati", inputs, [ca.vertcat(*outputs)])


@functools.lru_cache(maxsize=64)
def _step(nx: int, measured: tuple[int, ...] | None, template: bytes | None) -> ca.Function:
    """One step of the recursion, an SX function of the row-major flattened ``(P_k, A_k, Q[,
    R])`` to ``P_{k+1}``: with ``measured``, the Joseph-form update of ``P_k`` by the gain of
    the measured components (Cholesky solve of ``S K^T = H P``), then the prediction
    ``A_k P A_k^T + Q``; only the lower triangles are computed (``SX`` functions evaluate
    only what their outputs depend on). ``template``'s constant entries of ``A_k`` are folded
    in (structural zeros and constants; NaN marks a varying entry)."""
    p, a, q = ca.SX.sym("p", nx * nx), ca.SX.sym("a", nx * nx), ca.SX.sym("q", nx * nx)
    inputs = [p, a, q]
    prior, process = _row_major(p, nx, nx), _row_major(q, nx, nx)
    if measured is not None:
        nz = len(measured)
        r = ca.SX.sym("r", nz * nz)
        inputs.append(r)
        noise = _row_major(r, nz, nz)
        select = ca.DM.zeros(nz, nx)
        for row, column in enumerate(measured):
            select[row, column] = 1.0
        innovation = _symmetric(ca.mtimes([select, prior, select.T]) + noise)
        gain = _cholesky_solve(innovation, ca.mtimes(select, prior)).T
        i_kh = ca.DM.eye(nx) - ca.mtimes(gain, select)
        prior = _symmetric(ca.mtimes([i_kh, prior, i_kh.T]) + ca.mtimes([gain, noise, gain.T]))
    block = _row_major(a, nx, nx)
    if template is not None:  # structural zeros, constants and the varying entries
        constants, entries = np.frombuffer(template).reshape(nx, nx), block
        block = ca.SX(nx, nx)
        for i, j in zip(*np.nonzero(constants != 0.0), strict=True):
            block[int(i), int(j)] = (entries[int(i), int(j)] if np.isnan(constants[i, j])
                                     else constants[i, j])
    prior = _symmetric(ca.mtimes([block, prior, block.T]) + process)
    return ca.Function("pcc_riccati_step", inputs, [ca.reshape(prior.T, -1, 1)])


def _row_major(flat: ca.SX, rows: int, columns: int) -> ca.SX:
    """A matrix from its row-major flattened entries (CasADi reshapes column-major)."""
    return ca.reshape(flat, columns, rows).T


def _symmetric(matrix: ca.SX) -> ca.SX:
    """The symmetric matrix of ``matrix``'s lower triangle."""
    return ca.tril2symm(ca.tril(matrix))


def _cholesky_solve(matrix: ca.SX, rhs: ca.SX) -> ca.SX:
    """``matrix^-1 rhs`` for a symmetric positive definite ``matrix`` ``(n, n)``: Cholesky
    ``L L^T``, then forward and back substitution, row by row."""
    n = matrix.shape[0]
    lower = ca.SX(n, n)
    for j in range(n):
        lower[j, j] = ca.sqrt(matrix[j, j] - ca.sumsqr(lower[j, :j]))
        if j + 1 < n:
            lower[j + 1:, j] = (matrix[j + 1:, j]
                                - ca.mtimes(lower[j + 1:, :j], lower[j, :j].T)) / lower[j, j]
    forward = ca.SX(rhs.shape[0], rhs.shape[1])
    for i in range(n):
        forward[i, :] = (rhs[i, :] - ca.mtimes(lower[i, :i], forward[:i, :])) / lower[i, i]
    solution = ca.SX(rhs.shape[0], rhs.shape[1])
    for i in reversed(range(n)):
        solution[i, :] = (forward[i, :]
                          - ca.mtimes(lower[i + 1:, i].T, solution[i + 1:, :])) / lower[i, i]
    return solution


class ExtendedKalmanFilter:
    """EKF for ``n`` robots sharing one model and noise covariances.

    Args:
        model: the robot model (dynamics and Jacobians).
        process_cov: ``(nx, nx)`` covariance of the additive process noise per step.
        measurement_cov: ``(nz, nz)`` covariance of the pose measurement noise.
    """

    def __init__(self, model: RobotModel, process_cov: np.ndarray, measurement_cov: np.ndarray):
        self.model = model
        self.process_cov = check_covariance(process_cov, model.state_dim, "process_cov")
        self.measurement_cov = check_covariance(
            measurement_cov, model.measurement_dim, "measurement_cov", definite=True
        )
        self._measured = np.array(model.measurement_indices)
        self._angle_rows = [model.measurement_indices.index(i) for i in model.angle_indices]

    def predict(
        self, mean: np.ndarray, cov: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Propagate beliefs one step: ``mean+ = f(mean, u)``, ``cov+ = A cov A^T + Q``."""
        mean_next, a = self.model.step_with_jacobian_batch(mean, u)
        cov_next = a @ cov @ a.transpose(0, 2, 1) + self.process_cov
        return mean_next, _symmetrise(cov_next)

    def update(
        self, mean: np.ndarray, cov: np.ndarray, z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Fuse pose measurements ``z`` ``(n, nz)`` (Joseph-form covariance update)."""
        measured, noise = self._measured, self.measurement_cov
        innovation = z - mean[:, measured]
        if self._angle_rows:
            innovation[:, self._angle_rows] = wrap_angle(innovation[:, self._angle_rows])
        gain, cov_next = joseph_update(cov, measured, noise)
        mean_next = mean + (gain @ innovation[:, :, None])[:, :, 0]
        return self.normalise(mean_next), _symmetrise(cov_next)

    def predict_along(
        self, mean: np.ndarray, cov: np.ndarray, inputs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Open-loop prediction of one robot's belief along an input sequence.

        ``mean`` ``(nx,)``, ``cov`` ``(nx, nx)``, ``inputs`` ``(N, nu)``; returns means
        ``(N + 1, nx)`` and covariances ``(N + 1, nx, nx)`` (index 0 is the given belief). This
        is the paper's "last-loop" covariance propagation (:func:`propagate_covariance`, the
        one the safety filter uses) with the Jacobians along the predicted means.
        """
        means = [np.asarray(mean, dtype=float)]
        jacobians = []
        for u in np.atleast_2d(inputs):
            m, a = self.model.step_with_jacobian_batch(means[-1][None], u[None])
            means.append(m[0])
            jacobians.append(a[0])
        cov = np.asarray(cov, dtype=float)
        jacobians = np.array(jacobians).reshape((-1,) + cov.shape)
        return np.stack(means), propagate_covariance(cov, jacobians, self.process_cov,
                                                      template=self.model.jacobian_template)

    def normalise(self, mean: np.ndarray) -> np.ndarray:
        """Wrap angle components and renormalise quaternions of means ``(n, nx)`` in place."""
        return self.model.kinematics.normalise(mean)


def check_covariance(cov: np.ndarray, dim: int, name: str, definite: bool = False) -> np.ndarray:
    """``cov`` as a float ``(dim, dim)`` array, or a ``ValueError`` naming ``name``.

    Checks shape, finiteness, symmetry (to 1e-12) and positive semi-definiteness (definiteness
    with ``definite=True``; eigenvalues down to -1e-12 count as zero).
    """
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (dim, dim):
        raise ValueError(f"{name} must have shape ({dim}, {dim}), got {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise ValueError(f"{name} must be finite")
    if not np.allclose(cov, cov.T, atol=1e-12):
        raise ValueError(f"{name} must be symmetric")
    eig_min = np.linalg.eigvalsh(cov).min()
    if eig_min < -1e-12 or (definite and eig_min <= 0):
        kind = "positive definite" if definite else "positive semi-definite"
        raise ValueError(f"{name} must be {kind} (smallest eigenvalue {eig_min:.3g})")
    return cov
