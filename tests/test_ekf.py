"""The batched EKF: algebra, angle wrapping, and consistency (NEES) inside the environment."""

import numpy as np
import pytest
from scipy import stats

import pcc_envs
from pcc_envs.ekf import ExtendedKalmanFilter, wrap_angle
from pcc_envs.models import GRAVITY, quadrotor, unicycle

RUNS, STEPS = 100, 50


def _unicycle_filter():
    model = unicycle()
    return model, ExtendedKalmanFilter(model, 1e-4 * np.eye(3), np.diag([0.02, 0.02, 4e-4]))


def test_update_matches_the_textbook_kalman_update():
    model, ekf = _unicycle_filter()
    rng = np.random.default_rng(0)
    root = rng.normal(size=(3, 3))
    mean, cov = np.array([[0.1, 0.2, 0.3]]), (root @ root.T + np.eye(3))[None] * 0.01
    z = np.array([[0.15, 0.1, 0.35]])
    new_mean, new_cov = ekf.update(mean, cov, z)
    gain = cov[0] @ np.linalg.inv(cov[0] + ekf.measurement_cov)
    np.testing.assert_allclose(new_mean[0], mean[0] + gain @ (z[0] - mean[0]), atol=1e-12)
    np.testing.assert_allclose(new_cov[0], (np.eye(3) - gain) @ cov[0], atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov[0] - new_cov[0]) > -1e-15)


def test_heading_innovation_is_wrapped():
    _, ekf = _unicycle_filter()
    mean, cov = np.array([[0.0, 0.0, np.pi - 0.01]]), np.eye(3)[None] * 1e-2
    new_mean, _ = ekf.update(mean, cov, np.array([[0.0, 0.0, -np.pi + 0.01]]))
    # the measurement is 0.02 rad away across +-pi, not 2 pi - 0.02
    assert abs(wrap_angle(new_mean[0, 2] - np.pi)) < 0.02


def test_predict_along_repeats_predict_and_grows_covariance():
    model, ekf = _unicycle_filter()
    mean, cov = np.array([0.0, 0.0, 0.2]), 1e-3 * np.eye(3)
    inputs = np.tile([0.4, 0.3], (10, 1))
    means, covs = ekf.predict_along(mean, cov, inputs)
    assert means.shape == (11, 3) and covs.shape == (11, 3, 3)
    m, c = mean[None], cov[None]
    for k in range(10):
        m, c = ekf.predict(m, c, inputs[k][None])
        np.testing.assert_allclose(means[k + 1], m[0])
        np.testing.assert_allclose(covs[k + 1], c[0])
    assert np.all(np.diff(np.trace(covs, axis1=1, axis2=2)) > 0)


def test_quadrotor_update_keeps_a_unit_quaternion():
    model = quadrotor()
    ekf = ExtendedKalmanFilter(model, 1e-5 * np.eye(10), 1e-3 * np.eye(7))
    mean = np.array([[0, 0, 1.0, 1, 0, 0, 0, 0, 0, 0]])
    z = np.array([[0.1, 0, 1.0, 0.9, 0.1, 0.0, 0.05]])
    new_mean, new_cov = ekf.update(mean, 0.01 * np.eye(10)[None], z)
    assert abs(np.linalg.norm(new_mean[0, 3:7]) - 1) < 1e-12
    np.testing.assert_allclose(new_cov, np.swapaxes(new_cov, 1, 2))


def test_bad_covariances_raise():
    model = unicycle()
    with pytest.raises(ValueError, match="process_cov"):
        ExtendedKalmanFilter(model, -np.eye(3), np.eye(3))
    with pytest.raises(ValueError, match="measurement_cov"):
        ExtendedKalmanFilter(model, np.eye(3), np.zeros((3, 3)))


def _average_nees(model: str, u: np.ndarray, error_basis, **config) -> np.ndarray:
    """NEES averaged over RUNS seeded episodes at every step ``(STEPS + 1,)``."""
    env = pcc_envs.parallel_env(model=model, n_agents=1, max_steps=STEPS, **config)
    action = env.input_to_action(u)
    nees = np.zeros((RUNS, STEPS + 1))
    for run in range(RUNS):
        _, infos = env.reset(seed=run)
        for k in range(STEPS + 1):
            info = infos["robot_0"]
            error = info["state"] - info["belief_mean"]
            if model == "unicycle":
                error[2] = wrap_angle(error[2])
            basis = error_basis(info["belief_mean"])
            e, cov = basis.T @ error, basis.T @ info["belief_cov"] @ basis
            nees[run, k] = e @ np.linalg.solve(cov, e)
            if k < STEPS:
                _, _, terminations, _, infos = env.step({"robot_0": action})
                assert not terminations["robot_0"]
    return nees.mean(axis=0)


def _unicycle_basis(mean):
    return np.eye(3)


def _quadrotor_tangent_basis(mean):
    """The 9 directions orthogonal to the quaternion's radial direction (q has 3 DOF)."""
    radial = np.zeros(10)
    radial[3:7] = mean[3:7]
    return np.linalg.svd(np.eye(10) - np.outer(radial, radial))[0][:, :9]


@pytest.mark.parametrize(
    ("model", "u", "basis", "dof", "config"),
    [
        ("unicycle", np.array([0.3, 0.5]), _unicycle_basis, 3, {}),
        ("unicycle", np.array([0.3, 0.5]), _unicycle_basis, 3, {"measurement_noise_scale": 16}),
        ("quadrotor", np.array([GRAVITY, 0.2, -0.1, 0.1]), _quadrotor_tangent_basis, 9, {}),
    ],
)
def test_ekf_is_consistent_average_nees_in_the_95_percent_band(model, u, basis, dof, config):
    average = _average_nees(model, u, basis, **config)
    low, high = stats.chi2.ppf([0.025, 0.975], RUNS * dof) / RUNS
    assert low < average.mean() < high
    # per step, the run-average is inside its 95% band most of the time (steps are correlated)
    assert np.mean((average > low) & (average < high)) >= 0.8


@pytest.mark.parametrize("use_template", [False, True], ids=["dense", "template"])
@pytest.mark.parametrize("model", [unicycle(), quadrotor()], ids=["unicycle", "quadrotor"])
def test_filtered_propagation_is_the_ekf_predict_update_recursion(model, use_template):
    """With a measurement, propagate_covariance is predict, then (from step 1 on) the EKF's
    Joseph update before every further predict; step 1 equals the open-loop prediction and
    every later covariance is smaller than the open-loop one (measurements only inform). The
    model's Jacobian template (constant entries skipped) gives the same numbers, to rounding;
    the covariances are exactly symmetric."""
    from pcc_envs.ekf import propagate_covariance

    template = model.jacobian_template if use_template else None

    rng = np.random.default_rng(4)
    nx, nz = model.state_dim, model.measurement_dim
    q = np.diag(rng.uniform(1e-5, 1e-3, nx))
    r = np.diag(rng.uniform(1e-3, 1e-2, nz))
    ekf = ExtendedKalmanFilter(model, q, r)
    x0 = {3: np.array([0.0, 0.0, 0.3]),  # unicycle: heading 0.3 rad
          10: np.array([0, 0, 1.0, 1, 0, 0, 0, 0.5, 0, 0])}[nx]  # quadrotor: level, moving
    inputs = np.tile(model.clip_input(model.u_low + 0.7 * (model.u_high - model.u_low)), (6, 1))
    states = model.rollout(x0, inputs)
    jacobians = model.jacobians_batch(states[:-1], inputs)[0]
    cov0 = np.diag(rng.uniform(1e-3, 1e-2, nx))
    filtered = propagate_covariance(cov0, jacobians, q, (model.measurement_indices, r),
                                    template)
    open_loop = propagate_covariance(cov0, jacobians, q, template=template)
    expected, cov = [cov0], cov0[None]
    for k in range(len(inputs)):
        if k > 0:  # the measured value does not change the covariance
            z = states[k][None, list(model.measurement_indices)]
            cov = ekf.update(states[k][None], cov, z)[1]
        a = jacobians[k]
        cov = (a @ cov[0] @ a.T + q)[None]
        expected.append(cov[0])
    np.testing.assert_allclose(filtered, np.array(expected), rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(filtered[:2], open_loop[:2], rtol=1e-12)
    gap = np.linalg.eigvalsh(open_loop[2:] - filtered[2:])
    assert gap.min() > -1e-12 and gap.max() > 0
    for covs in (filtered, open_loop):
        np.testing.assert_array_equal(covs, np.swapaxes(covs, 1, 2))


def test_propagation_template_applies_only_to_jacobians_with_its_constants():
    """A template whose constant entries the Jacobians do not have is not used: the result is
    the dense recursion's (a constant entry silently assumed would be wrong by 0.5 here)."""
    from pcc_envs.ekf import propagate_covariance

    model = unicycle()
    template = model.jacobian_template
    assert np.isnan(template).any() and (template == 0).any()  # varying and zero entries
    rng = np.random.default_rng(5)
    jacobians = np.where(np.isnan(template), rng.normal(size=(4, 3, 3)), template)
    jacobians[2, 1, 0] = 0.5  # a structural zero of the model
    cov0, q = np.diag([1e-2, 2e-2, 3e-3]), np.diag([1e-4, 1e-4, 1e-5])
    expected = [cov0]
    for a in jacobians:
        expected.append(a @ expected[-1] @ a.T + q)
    np.testing.assert_allclose(propagate_covariance(cov0, jacobians, q, template=template),
                               np.array(expected), rtol=1e-12)
    assert propagate_covariance(cov0, jacobians[:0], q, template=template).shape == (1, 3, 3)


@pytest.mark.parametrize("measured", [False, True])
def test_propagating_several_robots_gives_each_its_own_numbers(measured):
    """``propagate_covariances`` of robots with and without the template's constants (a
    dense and a structured group in one call) is, bit for bit, each robot's own call."""
    from pcc_envs.ekf import propagate_covariance, propagate_covariances

    model = unicycle()
    template = model.jacobian_template
    rng = np.random.default_rng(8)
    robots, steps = 5, 6
    jacobians = np.where(np.isnan(template), rng.normal(size=(robots, steps, 3, 3)), template)
    jacobians[3, 2, 1, 0] = 0.5  # robot 3 breaks a structural zero: the dense function
    a = rng.normal(size=(robots, 3, 3))
    covs = 0.01 * a @ np.swapaxes(a, -1, -2) + 1e-3 * np.eye(3)
    q = np.array([np.diag(rng.uniform(1e-5, 1e-4, 3)) for _ in range(robots)])
    noise = np.array([np.diag(rng.uniform(1e-4, 1e-3, 3)) for _ in range(robots)])
    indices = model.measurement_indices
    together = propagate_covariances(covs, jacobians, q, (indices, noise) if measured else None,
                                     template)
    assert together.shape == (robots, steps + 1, 3, 3)
    for r in range(robots):
        own = propagate_covariance(covs[r], jacobians[r], q[r],
                                   (indices, noise[r]) if measured else None, template)
        np.testing.assert_array_equal(together[r], own)
