"""The robot models: exact arc integration, the omega -> 0 limit, quadrotor invariants."""

import numpy as np
import pytest

from pcc_envs.models import GRAVITY, make_model, quadrotor, unicycle


def test_unicycle_exact_arc_matches_closed_form():
    model = unicycle(dt=0.1)
    x0, (v, w) = np.array([0.3, -0.2, 0.7]), (0.4, 1.2)
    expected = np.array(
        [
            x0[0] + v / w * (np.sin(x0[2] + w * 0.1) - np.sin(x0[2])),
            x0[1] - v / w * (np.cos(x0[2] + w * 0.1) - np.cos(x0[2])),
            x0[2] + w * 0.1,
        ]
    )
    np.testing.assert_allclose(model.step(x0, [v, w]), expected, atol=1e-14)


@pytest.mark.parametrize("omega", [0.0, 1e-12, -1e-8, 1e-5, 9.9e-3, 1.01e-2])
def test_unicycle_omega_to_zero_limit_is_smooth(omega):
    model = unicycle(dt=0.1)
    x0, v = np.array([0.0, 0.0, 0.4]), 0.5
    arc = model.step(x0, [v, omega])
    # second-order expansion of the arc in omega: straight line plus the bending term
    straight = x0[:2] + v * 0.1 * np.array([np.cos(0.4), np.sin(0.4)])
    bend = v * 0.1**2 * omega / 2 * np.array([-np.sin(0.4), np.cos(0.4)])
    np.testing.assert_allclose(arc[:2], straight + bend, atol=v * 0.1 * (omega * 0.1) ** 2)
    a, b = model.jacobians_batch(x0[None], np.array([[v, omega]]))
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    # d x / d omega -> -v dt^2 sin(theta) / 2 as omega -> 0 (second derivative ~ v dt^3)
    np.testing.assert_allclose(
        b[0, 0, 1], -v * 0.1**2 * np.sin(0.4) / 2, atol=1e-9 + v * 0.1**3 * abs(omega)
    )


def test_batch_step_matches_single_step():
    rng = np.random.default_rng(0)
    for model in (unicycle(), quadrotor()):
        x = rng.normal(size=(5, model.state_dim))
        if model.name == "quadrotor":
            x[:, 3:7] /= np.linalg.norm(x[:, 3:7], axis=1, keepdims=True)
        u = rng.uniform(model.u_low, model.u_high, size=(5, model.input_dim))
        batch = model.step_batch(x, u)
        single = np.array([model.step(xi, ui) for xi, ui in zip(x, u, strict=True)])
        np.testing.assert_allclose(batch, single, atol=1e-12)


def test_quadrotor_hover_is_an_equilibrium_and_quaternion_stays_unit():
    model = quadrotor()
    x = np.array([1.0, 2.0, 1.5, 1, 0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(model.step(x, model.fallback_input), x, atol=1e-12)
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = model.step(x, rng.uniform(model.u_low, model.u_high))
    assert abs(np.linalg.norm(x[3:7]) - 1) < 1e-12


def test_quadrotor_free_fall_matches_gravity():
    model = quadrotor(thrust_min=0.0)
    x = np.array([0, 0, 10.0, 1, 0, 0, 0, 0, 0, 0])
    x1 = model.step(x, [0.0, 0, 0, 0])
    np.testing.assert_allclose(x1[2], 10 - 0.5 * GRAVITY * 0.1**2, atol=1e-12)
    np.testing.assert_allclose(x1[9], -GRAVITY * 0.1, atol=1e-12)


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(2)
    for model in (unicycle(), quadrotor()):
        x = rng.normal(size=model.state_dim)
        if model.name == "quadrotor":
            x[3:7] /= np.linalg.norm(x[3:7])
        u = rng.uniform(model.u_low, model.u_high)
        a, b = model.jacobians_batch(x[None], u[None])
        h, nx, nu = 1e-6, x.size, u.size
        fd_a = np.array(
            [(model.step(x + h * e, u) - model.step(x - h * e, u)) / (2 * h) for e in np.eye(nx)]
        ).T
        fd_b = np.array(
            [(model.step(x, u + h * e) - model.step(x, u - h * e)) / (2 * h) for e in np.eye(nu)]
        ).T
        np.testing.assert_allclose(a[0], fd_a, atol=1e-6)
        np.testing.assert_allclose(b[0], fd_b, atol=1e-6)


@pytest.mark.parametrize(
    ("name", "options", "message"),
    [
        ("boat", {}, "unknown model"),
        ("unicycle", {"dt": 0.0}, "dt"),
        ("unicycle", {"v_max": -1.0}, "v_max"),
        ("quadrotor", {"thrust_max": 5.0}, "hover"),
        ("quadrotor", {"substeps": 0}, "substeps"),
    ],
)
def test_bad_model_options_raise(name, options, message):
    with pytest.raises(ValueError, match=message):
        make_model(name, **options)


def test_models_pickle_after_use_and_step_with_jacobian_matches():
    import pickle

    rng = np.random.default_rng(3)
    for model in (unicycle(), quadrotor()):
        x = np.tile(
            model.step(
                np.r_[np.zeros(3), 1.0, np.zeros(6)][: model.state_dim], model.fallback_input
            ),
            (3, 1),
        )
        u = rng.uniform(model.u_low, model.u_high, size=(3, model.input_dim))
        x_next, a = model.step_with_jacobian_batch(x, u)
        np.testing.assert_array_equal(x_next, model.step_batch(x, u))
        np.testing.assert_allclose(a, model.jacobians_batch(x, u)[0], atol=1e-14)
        copy = pickle.loads(pickle.dumps(model))
        np.testing.assert_array_equal(copy.step_batch(x, u), x_next)


@pytest.mark.parametrize("make", [unicycle, quadrotor])
def test_kinematics_frames_are_rotations_and_agree(make):
    """Body rotations are orthonormal; the planar fast path of world_to_body equals R^T v."""
    from pcc_envs.kinematics import Kinematics

    model = make()
    geometry = model.kinematics
    rng = np.random.default_rng(3)
    positions = rng.normal(size=(5, model.position_dim))
    goals = rng.normal(size=(5, model.position_dim))
    states = geometry.normalise(geometry.initial_states(positions, goals) + 0.1 * rng.normal(
        size=(5, model.state_dim)))
    rotation = geometry.body_rotations(states)
    np.testing.assert_allclose(rotation @ np.swapaxes(rotation, 1, 2),
                               np.broadcast_to(np.eye(model.position_dim), rotation.shape),
                               atol=1e-12)
    vectors = rng.normal(size=(5, 4, model.position_dim))
    np.testing.assert_allclose(geometry.world_to_body(states, vectors),
                               Kinematics.world_to_body(geometry, states, vectors), atol=1e-12)
    heading = geometry.initial_states(positions, goals)
    forward = geometry.body_rotations(heading)[:, :, 0]  # body x axis faces the goal
    delta = goals - positions
    np.testing.assert_allclose(forward[:, :2] / np.linalg.norm(forward[:, :2], axis=1)[:, None],
                               delta[:, :2] / np.linalg.norm(delta[:, :2], axis=1)[:, None],
                               atol=1e-12)


@pytest.mark.parametrize("make", [unicycle, quadrotor])
def test_rollout_is_repeated_step(make):
    model = make()
    x0 = model.kinematics.initial_states(np.zeros((1, model.position_dim)),
                                         np.ones((1, model.position_dim)))[0]
    inputs = np.tile(0.5 * (model.u_low + model.u_high), (4, 1))
    states = model.rollout(x0, inputs)
    expected = [x0]
    for u in inputs:
        expected.append(model.step(expected[-1], u))
    np.testing.assert_array_equal(states, np.array(expected))


def test_envs_asking_for_the_same_model_share_one():
    # certify_together batches the model calls of robots with one model object, so env
    # copies of one process share their model; other options give another model
    import pcc_envs

    first, second = (pcc_envs.parallel_env(model="unicycle", n_agents=2) for _ in range(2))
    assert first.model is second.model is make_model("unicycle", dt=first.model.dt)
    assert make_model("unicycle", dt=0.2) is not first.model
    assert make_model("unicycle", dt=0.2).dt == 0.2
