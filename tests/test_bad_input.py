"""Every wrong input of issue 13 (but the CLI's) is answered at the boundary.

Each gives a clear ``ValueError`` (naming the field, or the agent whose action is wrong) or
the documented fallback, the same through the bare env and through every wrapper; a ``step``
that raises leaves the env and every filter as they were (same trajectory after a retry).
"""

import functools
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from pettingzoo.utils import BaseParallelWrapper

import pcc_envs
from safety_filter.probability import collision_probability
from safety_filter.wrappers import CollisionRiskWrapper, SafetyFilterGymWrapper, SafetyFilterWrapper

AGENTS = ("robot_0", "robot_1", "robot_2")
SEED = 7


def _swap(n_agents=3, **config):
    return pcc_envs.parallel_env(n_agents=n_agents, scenario="swap", **config)


def _unicycle_gym(**config):
    return gym.make("pcc_envs/UnicycleNav-v0", **config).unwrapped


class _Recorder(BaseParallelWrapper):
    """Keeps the actions the wrapped env last received."""

    def step(self, actions):
        self.received = {a: np.array(u) for a, u in actions.items()}
        return self.env.step(actions)


# ------------------------------------------------------------------ malformed actions (item 1)
BAD_ACTIONS = [
    ("scalar", 1.0, r"must have shape \(2,\); got \(\)"),
    ("shape (1,)", np.array([1.0]), r"must have shape \(2,\); got \(1,\)"),
    ("shape (3,)", np.zeros(3), r"must have shape \(2,\); got \(3,\)"),
    ("shape (1, 2)", np.zeros((1, 2)), r"must have shape \(2,\); got \(1, 2\)"),
    ("empty", np.zeros(0), r"must have shape \(2,\); got \(0,\)"),
    ("+inf", np.array([np.inf, 0.0]), "is not finite"),
    ("-inf", np.array([0.0, -np.inf]), "is not finite"),
    ("nan", np.array([np.nan, 0.0]), "is not finite"),
    ("strings", np.array(["1", "0"]), "numeric"),
    ("complex", np.array([1j, 0.0]), "numeric"),
    ("bool", np.array([True, False]), "numeric"),
    ("None", None, "numeric"),
    ("ragged", [[1.0], [1.0, 2.0]], "numeric array"),
]
BAD_IDS = [case[0] for case in BAD_ACTIONS]
PARALLEL_TARGETS = {
    "bare": lambda: _swap(),
    "risk": lambda: CollisionRiskWrapper(_swap()),
    "filter": lambda: SafetyFilterWrapper(_swap()),
}
GYM_TARGETS = {
    "gym bare": lambda: _unicycle_gym(),
    "gym filter": lambda: SafetyFilterGymWrapper(_unicycle_gym()),
}


@pytest.mark.parametrize("target", list(PARALLEL_TARGETS))
@pytest.mark.parametrize(("case", "action", "message"), BAD_ACTIONS, ids=BAD_IDS)
def test_malformed_action_of_one_robot_is_rejected_naming_it(target, case, action, message):
    env = PARALLEL_TARGETS[target]()
    env.reset(seed=0)
    actions = {"robot_0": np.zeros(2), "robot_1": action, "robot_2": np.zeros(2)}
    with pytest.raises(ValueError, match=f"^action of robot_1 .*{message}"):
        env.step(actions)


@pytest.mark.parametrize("target", list(GYM_TARGETS))
@pytest.mark.parametrize(("case", "action", "message"), BAD_ACTIONS, ids=BAD_IDS)
def test_malformed_action_of_the_gym_robot_is_rejected(target, case, action, message):
    env = GYM_TARGETS[target]()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=f"^action of robot_0 .*{message}"):
        env.step(action)


@pytest.mark.parametrize("target", list(PARALLEL_TARGETS))
@pytest.mark.parametrize("seed", [-1, True, 1.5, "7", np.float64(7.0)], ids=repr)
def test_a_seed_that_is_not_an_integer_from_0_is_rejected(target, seed):
    env = PARALLEL_TARGETS[target]()
    with pytest.raises(ValueError, match=r"seed: must be an integer >= 0, got"):
        env.reset(seed=seed)
    env.reset(seed=np.int64(SEED))  # numpy integers are seeds too


@pytest.mark.parametrize("target", list(PARALLEL_TARGETS))
@pytest.mark.parametrize(
    ("actions", "message"),
    [
        ([np.zeros(2)] * 3, "must be a dict"),
        ({a: np.zeros(2) for a in AGENTS[:2]}, r"missing actions for live agents \['robot_2'\]"),
        (
            {**{a: np.zeros(2) for a in AGENTS}, "robot_9": np.zeros(2)},
            r"unknown agents \['robot_9'\]",
        ),
    ],
    ids=["not a dict", "missing agent", "unknown agent"],
)
def test_malformed_action_dicts_are_rejected(target, actions, message):
    env = PARALLEL_TARGETS[target]()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(actions)


def test_out_of_range_nominal_is_reported_not_hidden():
    """Documented fallback: the filter certifies the clipped nominal, the env sees in-box
    actions, and the wrapper reports the clipping and the correction against the request."""
    recorder = _Recorder(_swap(n_agents=2))
    env = SafetyFilterWrapper(recorder)
    env.reset(seed=0)
    *_, infos = env.step({"robot_0": np.array([3.0, -2.0]), "robot_1": np.array([0.5, 0.0])})
    assert infos["robot_0"]["filter_nominal_clipped"] == 2
    assert infos["robot_1"]["filter_nominal_clipped"] == 0
    assert infos["robot_0"]["action_clipped"] == 0  # the env received an in-box action
    received = recorder.received["robot_0"]
    assert np.all(np.abs(received) <= 1.0)
    expected = np.linalg.norm(received - np.array([3.0, -2.0]))
    assert infos["robot_0"]["filter"]["correction_norm"] == pytest.approx(expected)

    gym_env = SafetyFilterGymWrapper(_unicycle_gym())
    gym_env.reset(seed=0)
    *_, info = gym_env.step(np.array([0.0, 7.0]))
    assert info["filter_nominal_clipped"] == 1 and info["action_clipped"] == 0
    assert info["filter"]["correction_norm"] >= 6.0


def test_actions_of_done_agents_are_ignored():
    env = SafetyFilterWrapper(_swap(n_agents=2, swap_radius=None))
    env.reset(seed=0)
    env.unwrapped.agents = ["robot_0"]  # robot_1 done: its (bad) action is not looked at
    _, _, _, _, infos = env.step({"robot_0": np.zeros(2), "robot_1": np.array([np.nan])})
    assert list(infos) == ["robot_0"]


# --------------------------------------------------- settings accepted that broke later (item 2)
SETTINGS = [
    ("horizon=0", lambda: SafetyFilterWrapper(_swap(), horizon=0), "horizon"),
    ("horizon=-3", lambda: SafetyFilterWrapper(_swap(), horizon=-3), "horizon"),
    ("horizon=2.7", lambda: SafetyFilterWrapper(_swap(), horizon=2.7), "horizon"),
    ("gym horizon=0", lambda: SafetyFilterGymWrapper(_unicycle_gym(), horizon=0), "horizon"),
    ("epsilon=1e-17 pcc_bound", lambda: SafetyFilterWrapper(_swap(), epsilon=1e-17), "epsilon"),
    (
        "epsilon=1e-17 ncx2_bound",
        lambda: SafetyFilterWrapper(_swap(), epsilon=1e-17, method="ncx2_bound"),
        "epsilon",
    ),
    ("margin=inf", lambda: SafetyFilterWrapper(_swap(), margin=float("inf")), "margin"),
    ("margin=-1", lambda: SafetyFilterWrapper(_swap(), margin=-1.0), "margin"),
    ("method", lambda: SafetyFilterWrapper(_swap(), method="exact"), "method 'exact'"),
    ("unknown option", lambda: SafetyFilterWrapper(_swap(), epsilom=0.1), "unknown filter option"),
    ("risk_method", lambda: SafetyFilterWrapper(_swap(), risk_method="foo"), "risk_method 'foo'"),
    (
        "gym risk_method",
        lambda: SafetyFilterGymWrapper(_unicycle_gym(), risk_method="foo"),
        "risk_method 'foo'",
    ),
    ("readout method", lambda: CollisionRiskWrapper(_swap(), method="foo"), "risk_method 'foo'"),
    ("timings", lambda: SafetyFilterWrapper(_swap(), timings="yes"), "timings"),
    (
        "risk_readout",
        lambda: SafetyFilterGymWrapper(_unicycle_gym(), risk_readout=1),
        "risk_readout",
    ),
    ("gym env to the filter", lambda: SafetyFilterWrapper(_unicycle_gym()), "ParallelEnv"),
    ("gym env to the readout", lambda: CollisionRiskWrapper(_unicycle_gym()), "ParallelEnv"),
    ("parallel env to the gym wrapper", lambda: SafetyFilterGymWrapper(_swap()), "Gymnasium Env"),
    ("model option", lambda: _swap(model_options={"v_maks": 1.0}), "model_options"),
    ("model option value", lambda: _swap(model_options={"v_max": -1.0}), "v_max"),
    (
        "quadrotor model option",
        lambda: pcc_envs.parallel_env(model="quadrotor", model_options={"substeps": 2.5}),
        "substeps",
    ),
    ("gym model option", lambda: _unicycle_gym(model_options={"foo": 1}), "model_options"),
    ("max_cycles != max_steps", lambda: _swap(max_cycles=4, max_steps=5), "max_cycles"),
    ("max_cycles=0", lambda: _swap(max_cycles=0), "max_steps"),
]


@pytest.mark.parametrize(("case", "build", "message"), SETTINGS, ids=[c[0] for c in SETTINGS])
def test_bad_settings_fail_at_construction(case, build, message):
    with pytest.raises(ValueError, match=message):
        build()


@pytest.mark.parametrize("method", ["monte_carlo", "lambert2008"])
@pytest.mark.parametrize("n_samples", [2.5, "10", 0, True])
def test_fractional_sample_count_is_rejected(method, n_samples):
    with pytest.raises(ValueError, match="n_samples must be a positive integer"):
        collision_probability(
            [1.0, 0.0], 0.1 * np.eye(2), [0.0, 0.0], None, 0.2, 0.2, method=method,
            n_samples=n_samples,
        )


def test_huge_sampling_jobs_warn(monkeypatch):
    """1e6 pairs at monte_carlo's default 1e6 samples would take hours: the call says so
    (checked on a small job against a lowered threshold)."""
    from safety_filter import probability

    monkeypatch.setattr(probability, "_SLOW_DRAWS", 100)
    mean = np.zeros((10, 2)) + [1.0, 0.0]
    with pytest.warns(UserWarning, match="takes a long time; method='exact'"):
        collision_probability(mean, 0.1 * np.eye(2), [0.0, 0.0], None, 0.2, 0.2,
                              method="monte_carlo", n_samples=20)
    monkeypatch.setattr(probability, "_SLOW_DRAWS", 1e10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        collision_probability(mean, 0.1 * np.eye(2), [0.0, 0.0], None, 0.2, 0.2,
                              method="monte_carlo", n_samples=20)


# --------------------------------------------------------------------- checkers' needs (item 3)
def test_max_cycles_is_max_steps_and_state_space_matches_state():
    env = _swap(max_cycles=4)
    assert env.config.max_steps == 4 and _swap(max_cycles=4, max_steps=4).config.max_steps == 4
    gym_env = gym.make("pcc_envs/UnicycleNav-v0", max_cycles=3).unwrapped
    assert gym_env.parallel_env.config.max_steps == 3
    with pytest.raises(RuntimeError, match="reset"):
        env.state()
    for config in ({}, {"scenario": "crossing"}, {"scenario": "random", "model": "quadrotor"}):
        env = SafetyFilterWrapper(pcc_envs.parallel_env(**config))
        env.reset(seed=0)
        assert env.state_space.contains(env.state())


def test_filter_info_is_deterministic_and_timings_are_opt_in():
    def run(**options):
        env = SafetyFilterWrapper(_swap(n_agents=2), **options)
        env.reset(seed=1)
        return [env.step({a: np.array([0.8, 0.1]) for a in env.agents})[4] for _ in range(3)]

    first, second = run(), run()
    assert data_equivalence(first, second)
    timed = run(timings=True)
    timing = timed[0]["robot_0"]["filter_timing"]
    assert set(timing) == {"solve_time", "solve_cpu_time", "solves_time", "total_time"}
    assert all(t > 0 for t in timing.values())


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        SafetyFilterWrapper(_swap()).step({a: np.zeros(2) for a in AGENTS})


# ------------------------------------------------------------------ transactional step (item 5)
def _actions(k, agents):
    """Valid, deterministic actions of step ``k`` (some out of range)."""
    return {a: np.array([1.2 - 0.1 * k, 0.3 * (i - 1)]) for i, a in enumerate(agents)}


def _run(env, steps, first=0):
    return [env.step(_actions(k, env.agents)) for k in range(first, first + steps)]


@functools.cache
def _clean_run(pre, post):
    env = SafetyFilterWrapper(_swap())
    env.reset(seed=SEED)
    return _run(env, pre + post)


def test_a_nan_for_the_third_robot_changes_nothing():
    env = SafetyFilterWrapper(_swap())
    env.reset(seed=SEED)
    _run(env, 2)
    bad = {**_actions(2, env.agents), "robot_2": np.array([np.nan, 0.0])}
    with pytest.raises(ValueError, match="robot_2"):
        env.step(bad)
    assert data_equivalence(_run(env, 3, first=2), _clean_run(2, 3)[2:])


def test_a_filter_raising_mid_step_leaves_every_filter_as_before():
    """robot_0 and robot_1 are certified (moving their plans and warm starts), then robot_2's
    filter raises: every filter is restored and nothing is published or stepped."""
    env = SafetyFilterWrapper(_swap())
    env.reset(seed=SEED)
    _run(env, 2)
    third = env.filters["robot_2"]

    def broken(*args, **kwargs):
        raise RuntimeError("solver crashed")

    third._solved = broken  # after robot_0 and robot_1 have solved theirs
    with pytest.raises(RuntimeError, match="crashed"):
        env.step(_actions(2, env.agents))
    del third._solved
    assert data_equivalence(_run(env, 3, first=2), _clean_run(2, 3)[2:])


def test_gym_wrapper_retry_after_a_bad_action_is_a_clean_run():
    def rollout(bad_at=None):
        env = SafetyFilterGymWrapper(_unicycle_gym(max_steps=30))
        env.reset(seed=SEED)
        trace = []
        for k in range(4):
            if k == bad_at:
                with pytest.raises(ValueError, match="robot_0"):
                    env.step(np.array([0.5]))
            trace.append(env.step(np.array([0.9, 0.2 * k - 0.3])))
        return trace

    assert data_equivalence(rollout(bad_at=2), rollout())


# ----------------------------------------------------------- random actions at step (property)
def _action():
    floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
    return st.one_of(
        arrays(np.float64, (2,), elements=st.floats(-3.0, 3.0)),  # valid (maybe out of range)
        arrays(np.float64, (2,), elements=floats),
        arrays(np.float64, st.sampled_from([(), (0,), (1,), (3,), (1, 2), (2, 2)]),
               elements=floats),
        arrays(np.int64, (2,), elements=st.integers(-3, 3)),
        st.lists(st.floats(-2.0, 2.0), max_size=3),
        st.sampled_from([None, "go", 0.5, (0.1, 0.2)]),
    )


@functools.cache
def _property_env():
    recorder = _Recorder(_swap())
    return SafetyFilterWrapper(recorder), recorder


@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.fixed_dictionaries({a: _action() for a in AGENTS}))
def test_random_actions_raise_naming_the_agent_or_give_in_box_actions(actions):
    env, recorder = _property_env()
    env.reset(seed=SEED)
    _run(env, 1)
    try:
        env.step(actions)
    except ValueError as error:
        event("rejected")
        assert any(agent in str(error) for agent in AGENTS), str(error)
        assert data_equivalence(_run(env, 2, first=1), _clean_run(1, 2)[1:])
        return
    event("filtered")
    for agent in AGENTS:
        received = recorder.received[agent]
        assert received.shape == (2,) and np.all(np.isfinite(received))
        assert np.all(np.abs(received) <= 1.0)
