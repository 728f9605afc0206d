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

import numpy as np

from pcc_envs.kinematics import wrap_angle
from pcc_envs.models import RobotModel

__all__ = ["ExtendedKalmanFilter", "check_covariance", "joseph_update", "propagate_covariance",
           "wrap_angle"]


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
) -> np.ndarray:
    """The EKF's predicted covariances along the Jacobians ``A_k`` ``(N, nx, nx)`` from
    ``P_0 = cov`` ``(nx, nx)``: ``(N + 1, nx, nx)`` (symmetrised).

    Without ``measurement``: the open-loop prediction ``P_{k+1} = A_k P_k A_k^T + Q`` (the
    paper's "last-loop" propagation), the covariance of the state ``k`` steps ahead given only
    what is known now. With ``measurement = (measured indices, R)``: the covariance the EKF will
    *predict* at step ``k`` when the pose is measured at every step in between (the Riccati
    recursion ``P_{k+1} = A_k P_k^+ A_k^T + Q``, ``P_k^+`` the Joseph-form update of ``P_k``
    for ``k >= 1``; ``P_1`` is the same in both). Covariances do not depend on the measured
    values, so these are the one-step covariances the robot will plan and account with when
    it reaches step ``k``. The recursion is sequential in ``k``.
    """
    covs = np.empty((len(jacobians) + 1,) + cov.shape)
    covs[0] = cov
    measured = None if measurement is None else np.asarray(measurement[0])
    prior = cov
    for k, a in enumerate(jacobians):
        if measured is not None and k > 0:
            prior = joseph_update(prior, measured, measurement[1])[1]
        nxt = a @ prior @ a.T + process_cov
        prior = covs[k + 1] = 0.5 * (nxt + nxt.T)
    return covs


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
        return np.stack(means), propagate_covariance(cov, jacobians, self.process_cov)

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
