"""The PettingZoo ParallelEnv: API, seeding, determinism, accessors, configs and actions."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pettingzoo.test import parallel_api_test, parallel_seed_test

import pcc_envs
from pcc_envs.observations import observation_layout

MODELS = ("unicycle", "quadrotor")
SCENARIOS = ("swap", "crossing", "random")


@pytest.mark.parametrize("model", MODELS)
def test_parallel_api(model):
    parallel_api_test(pcc_envs.parallel_env(model=model, n_agents=3, max_steps=60), num_cycles=80)


@pytest.mark.parametrize("model", MODELS)
def test_parallel_seed(model):
    parallel_seed_test(lambda: pcc_envs.parallel_env(model=model, scenario="random"))


def _rollout(env, seed, steps):
    rng = np.random.default_rng(seed)
    obs, infos = env.reset(seed=seed)
    trace = [(obs, infos)]
    for _ in range(steps):
        if not env.agents:
            break
        actions = {a: rng.uniform(-1.2, 1.2, env.action_space(a).shape) for a in env.agents}
        trace.append(env.step(actions))
    return trace


def _assert_same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _assert_same(a[key], b[key])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    else:
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("model", MODELS)
def test_two_envs_same_seed_are_identical_for_200_steps(model):
    def make():
        return pcc_envs.parallel_env(model=model, scenario="random", n_agents=4, max_steps=300)

    first, second = _rollout(make(), 7, 200), _rollout(make(), 7, 200)
    _assert_same(first, second)
    other = _rollout(make(), 8, 5)
    assert not np.array_equal(first[1][0]["robot_0"], other[1][0]["robot_0"])


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_model_and_scenario_resets_and_steps(model, scenario):
    env = pcc_envs.parallel_env(model=model, scenario=scenario)
    obs, infos = env.reset(seed=1)
    assert set(obs) == set(env.possible_agents)
    for agent, o in obs.items():
        assert env.observation_space(agent).contains(o)
        assert not infos[agent]["collided"]
        assert infos[agent]["min_clearance"] > 0
    neutral = {a: env.input_to_action(env.model.fallback_input) for a in env.agents}
    obs, rewards, terms, truncs, infos = env.step(neutral)
    assert set(rewards) == set(terms) == set(truncs) == set(infos) == set(env.possible_agents)


def test_accessor_contract():
    env = pcc_envs.parallel_env(model="unicycle", n_agents=3, scenario="random", n_obstacles=2)
    env.reset(seed=3)
    model, d = env.model, env.model.position_dim
    assert env.robot_radius == 0.2 and env.dt == 0.1
    np.testing.assert_allclose(env.action_to_input([-1, -1]), model.u_low)
    np.testing.assert_allclose(env.action_to_input([1, 1]), model.u_high)
    u = np.array([0.3, -0.4])
    np.testing.assert_allclose(env.action_to_input(env.input_to_action(u)), u)
    belief = env.belief("robot_0")
    mean, cov = belief
    assert mean.shape == (3,) and cov.shape == (3, 3)
    assert env.goal("robot_0").shape == (d,)

    env.step({a: np.array([1.0, 0.0]) for a in env.agents})
    horizon = 10
    neighbours = env.neighbour_predictions("robot_0", horizon)
    assert [nb.name for nb in neighbours] == ["robot_1", "robot_2", "obstacle_0", "obstacle_1"]
    for nb in neighbours:
        assert nb.means.shape == (horizon + 1, d) and nb.covs.shape == (horizon + 1, d, d)
    robot, obstacle = neighbours[0], neighbours[2]
    assert robot.kind == "robot" and obstacle.kind == "obstacle"
    # constant velocity from the belief, covariance growing along the horizon
    b1 = env.belief("robot_1")
    np.testing.assert_allclose(robot.means[0], b1.mean[:2])
    np.testing.assert_allclose(robot.covs[0], b1.cov[:2, :2])
    heading = np.array([np.cos(b1.mean[2]), np.sin(b1.mean[2])])
    np.testing.assert_allclose(robot.means[-1] - robot.means[0], horizon * 0.1 * 0.5 * heading)
    assert np.all(np.diff(np.trace(robot.covs, axis1=1, axis2=2)) > 0)
    np.testing.assert_allclose(obstacle.covs, obstacle.covs[:1].repeat(horizon + 1, 0))

    # a published plan is shifted by the steps elapsed and padded with its last entry
    plan_means = np.arange(6 * d, dtype=float).reshape(6, d)
    plan_covs = np.broadcast_to(np.eye(d), (6, d, d)) * np.arange(1, 7)[:, None, None]
    env.publish_plan("robot_1", plan_means, plan_covs)
    now = {nb.name: nb for nb in env.neighbour_predictions("robot_0", 3)}["robot_1"]
    np.testing.assert_allclose(now.means, plan_means[:4])
    env.step({a: np.zeros(2) for a in env.agents})
    later = {nb.name: nb for nb in env.neighbour_predictions("robot_0", 6)}["robot_1"]
    np.testing.assert_allclose(later.means, plan_means[[1, 2, 3, 4, 5, 5, 5]])
    np.testing.assert_allclose(later.covs, plan_covs[[1, 2, 3, 4, 5, 5, 5]])
    env.reset(seed=3)
    cleared = {nb.name: nb for nb in env.neighbour_predictions("robot_0", 3)}["robot_1"]
    np.testing.assert_allclose(cleared.means[0], env.belief("robot_1").mean[:2])



def test_constant_velocity_predictions_follow_the_state_and_are_the_callers_own():
    """Every robot without a plan is predicted once per env step and horizon: each caller
    gets the same numbers, its own arrays (changing them changes nobody else's), and the
    predictions after a step are those of the new beliefs."""
    env = pcc_envs.parallel_env(model="unicycle", n_agents=3, scenario="random")
    env.reset(seed=4)

    def robot_2(agent: str, horizon: int = 4):
        return {nb.name: nb for nb in env.neighbour_predictions(agent, horizon)}["robot_2"]

    first, second = robot_2("robot_0"), robot_2("robot_1")
    np.testing.assert_array_equal(first.means, second.means)
    first.means[:] = 99.0
    first.covs[:] = 0.0
    np.testing.assert_array_equal(robot_2("robot_1").means, second.means)
    assert robot_2("robot_0", 2).means.shape == (3, 2)  # another horizon, its own prediction
    env.step({a: np.array([1.0, 0.5]) for a in env.agents})
    moved = robot_2("robot_0")
    np.testing.assert_allclose(moved.means[0], env.belief("robot_2").mean[:2])
    assert not np.allclose(moved.means[0], second.means[0])


def test_shifted_plans_are_the_callers_own_arrays():
    """A published plan read back (shifted or padded) is a copy: changing it does not change
    what the next robot reads."""
    env = pcc_envs.parallel_env(model="unicycle", n_agents=3, scenario="random")
    env.reset(seed=2)
    means = np.arange(12, dtype=float).reshape(6, 2)
    env.publish_plan("robot_1", means, np.broadcast_to(np.eye(2), (6, 2, 2)))
    for horizon in (3, 8):  # within the plan, and padded with its last entry
        first = {nb.name: nb for nb in env.neighbour_predictions("robot_0", horizon)}["robot_1"]
        first.means[:] = -1.0
        first.covs[:] = -1.0
        again = {nb.name: nb for nb in env.neighbour_predictions("robot_2", horizon)}["robot_1"]
        np.testing.assert_array_equal(again.means, means[np.minimum(np.arange(horizon + 1), 5)])
        np.testing.assert_array_equal(again.covs[0], np.eye(2))

def test_observation_layout_goal_and_mask():
    env = pcc_envs.parallel_env(model="unicycle", scenario="crossing", k_nearest=3)
    obs, _ = env.reset(seed=0)
    layout = observation_layout("unicycle", 3)
    o = obs["robot_0"]
    mean = env.belief("robot_0").mean
    np.testing.assert_allclose(o[layout["own_state"]][:2], mean[:2], rtol=1e-6)
    c, s = np.cos(mean[2]), np.sin(mean[2])
    rel = env.goal("robot_0") - mean[:2]
    body = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]])
    np.testing.assert_allclose(o[layout["goal"]], body, rtol=1e-5)
    np.testing.assert_allclose(o[layout["goal_direction"]], body / np.linalg.norm(body),
                               rtol=1e-5)
    slots = o[layout["neighbours"]].reshape(3, 8)
    np.testing.assert_array_equal(slots[:, -1], [1, 0, 0])  # one obstacle, two empty slots
    assert np.all(slots[1:] == 0)
    assert slots[0, -2] == 0 and slots[0, -3] == pytest.approx(0.4)


@pytest.mark.parametrize("model", ["unicycle", "quadrotor"])
def test_goal_direction_is_the_unit_goal_vector_and_zero_at_the_goal(model):
    from pcc_envs.observations import ObservationBuilder

    env = pcc_envs.parallel_env(model=model, n_agents=3, scenario="random", k_nearest=2)
    env.reset(seed=1)
    base = env.unwrapped
    layout = observation_layout(model, 2)
    means = np.array([base.belief(a).mean for a in base.agents])
    covs = np.array([base.belief(a).cov for a in base.agents])
    goals = means[:, : base.model.position_dim].copy()
    goals[1:] += [[0.03] + [0.0] * (goals.shape[1] - 1), [-2.0] + [0.0] * (goals.shape[1] - 1)]
    centres, obstacle_covs, radii = base.static_obstacles()
    build = ObservationBuilder(model, base.robot_radius, goals, centres, obstacle_covs, radii, 2)
    o = build(means, covs, np.zeros((3, goals.shape[1])))
    np.testing.assert_array_equal(o[0, layout["goal_direction"]], 0.0)  # at its goal
    for i in (1, 2):  # 3 cm and 2 m away: unit length, along the goal block
        direction = o[i, layout["goal_direction"]]
        assert np.linalg.norm(direction) == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(direction * np.linalg.norm(o[i, layout["goal"]]),
                                   o[i, layout["goal"]], atol=1e-6)


def test_collision_terminates_and_freezes():
    env = pcc_envs.parallel_env(model="unicycle", scenario="crossing", process_noise=[0, 0, 0])
    env.reset(seed=0)
    for _ in range(60):
        obs, rewards, terms, truncs, infos = env.step({"robot_0": np.array([1.0, 0.0])})
        if terms.get("robot_0"):
            break
    info = infos["robot_0"]
    assert info["collided"] and not info["goal_reached"] and info["min_clearance"] < 0
    assert rewards["robot_0"] < -5 and env.agents == []
    assert env.step({}) == ({}, {}, {}, {}, {})


def test_truncation_at_max_steps():
    env = pcc_envs.parallel_env(model="quadrotor", n_agents=2, max_steps=5)
    env.reset(seed=0)
    hover = env.input_to_action(env.model.fallback_input)
    for _ in range(5):
        _, _, terms, truncs, _ = env.step({a: hover for a in env.agents})
    assert all(truncs.values()) and not any(terms.values()) and env.agents == []


@pytest.mark.parametrize(
    ("config", "field"),
    [
        ({"model": "boat"}, "model"),
        ({"scenario": "maze"}, "scenario"),
        ({"n_agents": 0}, "n_agents"),
        ({"scenario": "crossing", "n_agents": 2}, "n_agents"),
        ({"dt": 0.0}, "dt"),
        ({"dt": -0.1}, "dt"),
        ({"measurement_noise_scale": -1.0}, "measurement_noise_scale"),
        ({"measurement_noise": [0.02, -0.02, 0.1]}, "measurement_noise"),
        ({"measurement_noise": [0.02, 0.02]}, "measurement_noise"),
        ({"process_noise": [1e-4, -1e-4, 0.0]}, "process_noise"),
        ({"obstacle_variance": -0.1}, "obstacle_variance"),
        ({"robot_radius": 0.0}, "robot_radius"),
        ({"max_steps": 0}, "max_steps"),
        ({"k_nearest": -1}, "k_nearest"),
        ({"initial_measurements": 0}, "initial_measurements"),
        ({"initial_measurements": 2.0}, "initial_measurements"),
        ({"render_mode": "ascii"}, "render_mode"),
        ({"swap_radius": 0.1, "n_agents": 4}, "swap_radius"),
        ({"model_options": {"dt": 0.2}}, "model_options"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_bad_config_raises_naming_the_field(config, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        pcc_envs.parallel_env(**config)


def test_bad_model_option_raises():
    with pytest.raises(ValueError, match="v_max"):
        pcc_envs.parallel_env(model_options={"v_max": -1.0})


def test_bad_actions_raise_and_out_of_range_is_clipped_and_counted():
    env = pcc_envs.parallel_env(n_agents=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not finite"):
        env.step({"robot_0": np.array([np.nan, 0.0]), "robot_1": np.zeros(2)})
    with pytest.raises(ValueError, match="not finite"):
        env.step({"robot_0": np.zeros(2), "robot_1": np.array([0.0, np.inf])})
    with pytest.raises(ValueError, match="shape"):
        env.step({"robot_0": np.zeros(3), "robot_1": np.zeros(3)})
    with pytest.raises(ValueError, match="missing"):
        env.step({"robot_0": np.zeros(2)})
    with pytest.raises(ValueError, match="unknown"):
        env.step({"robot_0": np.zeros(2), "robot_1": np.zeros(2), "robot_9": np.zeros(2)})
    _, _, _, _, infos = env.step({"robot_0": np.array([3.0, -2.0]), "robot_1": np.zeros(2)})
    assert infos["robot_0"]["action_clipped"] == 2 and infos["robot_1"]["action_clipped"] == 0
    _, _, _, _, infos = env.step({"robot_0": np.array([3.0, 0.0]), "robot_1": np.zeros(2)})
    assert infos["robot_0"]["action_clipped_total"] == 3


@pytest.mark.parametrize("measurements", [1, 5, 20])
def test_initial_belief_is_the_ekf_posterior_after_measurements_at_rest(measurements):
    """A unicycle at rest has ``F = I``, so each axis follows the scalar Kalman recursion
    ``p <- p + q, p <- p r / (p + r)`` from ``p = r`` (one measurement), ``measurements - 1``
    times."""
    env = pcc_envs.parallel_env(model="unicycle", scenario="random",
                                initial_measurements=measurements)
    env.reset(seed=4)
    r = np.diag(env.unwrapped.config.measurement_cov())
    q = np.diag(env.unwrapped.config.process_cov())
    p = r.copy()
    for _ in range(measurements - 1):
        p = (p + q) * r / (p + q + r)
    for agent in env.possible_agents:
        np.testing.assert_allclose(env.belief(agent).cov, np.diag(p), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("model", ["unicycle", "quadrotor"])
def test_initial_belief_is_consistent(model):
    """The initial mean error is drawn from the initial covariance: over 400 seeded resets of
    4 robots the position NEES averages ``d`` (chi-square: 1600 draws, mean ``d``, standard
    error ``sqrt(2 d / 1600)``; tolerance 4 standard errors)."""
    env = pcc_envs.parallel_env(model=model, scenario="random")
    d = env.unwrapped.model.position_dim
    nees = []
    for seed in range(400):
        _, infos = env.reset(seed=seed)
        for info in infos.values():
            error = info["belief_mean"][:d] - info["state"][:d]
            nees.append(error @ np.linalg.solve(info["belief_cov"][:d, :d], error))
    assert abs(np.mean(nees) - d) <= 4 * np.sqrt(2 * d / len(nees))


def test_localised_start_beliefs_leave_no_risk_at_the_closest_start():
    """Two unicycles at the closest start (surface gap 2 robot_radius + ~0.2 m apart): with a
    one-measurement belief the believed collision probability of the pair is already a few
    percent, which no filter can avoid; after the default 20 measurements at rest it is
    below 1e-4 (exact 2-D probability at the true positions)."""
    from safety_filter.probability import collision_probability

    def start_probability(measurements: int) -> float:
        env = pcc_envs.parallel_env(n_agents=2, swap_radius=0.31,
                                    initial_measurements=measurements)
        _, infos = env.reset(seed=0)
        a, b = infos["robot_0"], infos["robot_1"]
        return collision_probability(a["state"][:2], a["belief_cov"][:2, :2], b["state"][:2],
                                     b["belief_cov"][:2, :2], 0.2, 0.2)

    assert start_probability(1) > 0.02
    assert start_probability(pcc_envs.EnvConfig().initial_measurements) < 1e-4


def test_infos_report_truth_and_belief():
    env = pcc_envs.parallel_env(model="quadrotor", n_agents=4)
    _, infos = env.reset(seed=0)
    info = infos["robot_2"]
    assert info["state"].shape == (10,) and info["belief_cov"].shape == (10, 10)
    np.testing.assert_allclose(info["belief_mean"], env.belief("robot_2").mean)
    np.testing.assert_allclose(
        info["distance_to_goal"], np.linalg.norm(info["state"][:3] - env.goal("robot_2"))
    )
    assert info["min_distance"] > 0.4 and not info["collided"]


def test_deepcopy_of_a_running_env_continues_identically():
    import copy

    env = pcc_envs.parallel_env(model="quadrotor", n_agents=2)
    env.reset(seed=5)
    hover = {a: env.input_to_action(env.model.fallback_input) for a in env.agents}
    env.step(hover)
    twin = copy.deepcopy(env)
    _assert_same(env.step(hover), twin.step(hover))


def test_aec_version_passes_the_pettingzoo_api_test():
    from pettingzoo.test import api_test

    from pcc_envs import multi_robot_v0

    api_test(multi_robot_v0.env(n_agents=2, max_steps=30), num_cycles=40)


def test_pcc_envs_imports_nothing_from_the_packages_above_it():
    import subprocess
    import sys

    code = (
        "import sys, pcc_envs, pcc_envs.rendering, pcc_envs.multi_robot_v0; "
        "top = {m.split('.')[0] for m in sys.modules}; "
        "print(sorted(top & {'safety_filter', 'agents', 'train'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@settings(max_examples=25, deadline=None)
@given(
    model=st.sampled_from(MODELS),
    n_agents=st.integers(1, 8),
    n_obstacles=st.integers(0, 5),
    seed=st.integers(0, 2**31),
)
def test_random_scenarios_start_collision_free(model, n_agents, n_obstacles, seed):
    env = pcc_envs.parallel_env(
        model=model, scenario="random", n_agents=n_agents, n_obstacles=n_obstacles
    )
    obs, infos = env.reset(seed=seed)
    assert all(info["min_clearance"] > 0 for info in infos.values())
    assert all(env.observation_space(a).contains(o) for a, o in obs.items())
    starts = np.array([info["state"][: env.model.position_dim] for info in infos.values()])
    goals = np.array([env.goal(a) for a in env.agents])
    assert np.all(np.linalg.norm(goals - starts, axis=1) >= 1.0)


QUADROTOR_ENV = pcc_envs.parallel_env(model="quadrotor")


@given(action=st.lists(st.floats(-1, 1), min_size=4, max_size=4))
def test_action_mapping_round_trips_within_bounds(action):
    env = QUADROTOR_ENV
    u = env.action_to_input(action)
    assert np.all(u >= env.model.u_low - 1e-12) and np.all(u <= env.model.u_high + 1e-12)
    np.testing.assert_allclose(env.input_to_action(u), action, atol=1e-12)


def test_static_obstacles_are_the_believed_obstacles_of_the_predictions():
    env = pcc_envs.parallel_env(model="unicycle", n_agents=2, scenario="random", n_obstacles=3)
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.static_obstacles()
    env.reset(seed=4)
    means, covs, radii = env.unwrapped.static_obstacles()
    obstacles = [n for n in env.unwrapped.neighbour_predictions("robot_0", 2)
                 if n.kind == "obstacle"]
    assert means.shape == (3, 2) and covs.shape == (3, 2, 2) and radii.shape == (3,)
    for k, obstacle in enumerate(obstacles):
        np.testing.assert_array_equal(obstacle.means[0], means[k])
        np.testing.assert_array_equal(obstacle.covs[0], covs[k])
        assert obstacle.radius == radii[k]
    means[0] += 1.0  # a copy: the env is unchanged
    assert not np.array_equal(env.unwrapped.static_obstacles()[0][0], means[0])
