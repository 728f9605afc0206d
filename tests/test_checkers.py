"""The ecosystem's own checkers on the bare envs and on every wrapper, both models.

PettingZoo: ``parallel_api_test``, ``parallel_seed_test``, ``api_test`` and ``seed_test`` (on
the AEC conversion), ``render_test``, ``state_test``, ``max_cycles_test``; Gymnasium's and
Stable-Baselines3's ``check_env`` on the single-agent envs. Episodes are kept short
(``max_steps``) and small (two robots) so that the whole module stays cheap on CI.
"""

from types import SimpleNamespace

import gymnasium as gym
import matplotlib
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
    seed_test,
    state_test,
)
from pettingzoo.utils import parallel_to_aec
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import pcc_envs
from agents.routed_goals import RoutedGoals
from pcc_envs import multi_robot_v0
from safety_filter.wrappers import CollisionRiskWrapper, SafetyFilterGymWrapper, SafetyFilterWrapper

MODELS = ("unicycle", "quadrotor")
STEPS = 6  # episode length of the parallel checks (all of them truncate there)
WRAPPERS = {
    "bare": lambda env: env,
    "risk": CollisionRiskWrapper,
    "filter": lambda env: SafetyFilterWrapper(env, risk_readout=True),
    "routed": RoutedGoals,
}
CASES = [(model, name) for model in MODELS for name in WRAPPERS]

pytestmark = [
    pytest.mark.filterwarnings("ignore:.*state space value is"),
    pytest.mark.filterwarnings("ignore:.*observation space m..imum value is"),
    pytest.mark.filterwarnings("ignore:.*different from the unwrapped version"),
    pytest.mark.filterwarnings("ignore:.*old environment creation API"),
]


def _parallel(model, wrapper, max_steps=STEPS, **config):
    env = pcc_envs.parallel_env(
        model=model, n_agents=2, scenario="swap", max_steps=max_steps, **config
    )
    return WRAPPERS[wrapper](env)


@pytest.fixture
def headless_human(monkeypatch):
    """``render_mode="human"`` without a display: Agg backend, no pause."""
    import matplotlib.pyplot as plt

    monkeypatch.setattr(plt, "pause", lambda interval: None)
    backend = matplotlib.get_backend()
    plt.switch_backend("Agg")
    yield
    plt.close("all")
    plt.ioff()
    plt.switch_backend(backend)


@pytest.mark.parametrize(("model", "wrapper"), CASES)
def test_parallel_api_test(model, wrapper):
    parallel_api_test(_parallel(model, wrapper), num_cycles=STEPS + 2)


@pytest.mark.parametrize(("model", "wrapper"), CASES)
def test_parallel_seed_test(model, wrapper):
    parallel_seed_test(lambda: _parallel(model, wrapper), num_cycles=STEPS + 2)


@pytest.mark.parametrize(("model", "wrapper"), CASES)
def test_api_test_on_the_aec_conversion(model, wrapper):
    api_test(parallel_to_aec(_parallel(model, wrapper)), num_cycles=STEPS + 2)


@pytest.mark.parametrize(("model", "wrapper"), CASES)
def test_seed_test_on_the_aec_conversion(model, wrapper):
    seed_test(lambda: parallel_to_aec(_parallel(model, wrapper)), num_cycles=STEPS + 2)


@pytest.mark.parametrize(("model", "wrapper"), CASES)
def test_render_test(model, wrapper, headless_human, monkeypatch):
    if wrapper != "bare":
        # the wrappers delegate render(); the bare cases draw the real frames, here only the
        # (slow) artists are skipped and the frames come out of the same Renderer, blank
        from pcc_envs import rendering

        monkeypatch.setattr(rendering, "draw_episode", lambda figure, history, **_: None)
    render_test(lambda render_mode=None: parallel_to_aec(
        _parallel(model, wrapper, render_mode=render_mode)))


@pytest.mark.parametrize(("model", "wrapper"), CASES)
def test_state_test(model, wrapper):
    state_test(parallel_to_aec(_parallel(model, wrapper)), _parallel(model, wrapper),
               num_cycles=STEPS)


@pytest.mark.parametrize(("model", "wrapper"), CASES)
def test_max_cycles_test(model, wrapper):
    # PettingZoo's keyword is max_cycles (an alias of max_steps)
    module = SimpleNamespace(
        parallel_env=lambda max_cycles: WRAPPERS[wrapper](pcc_envs.parallel_env(
            model=model, n_agents=2, max_cycles=max_cycles)),
        env=lambda max_cycles: parallel_to_aec(WRAPPERS[wrapper](pcc_envs.parallel_env(
            model=model, n_agents=2, max_cycles=max_cycles))),
    )
    max_cycles_test(module)


def test_max_cycles_test_on_the_versioned_module():
    max_cycles_test(multi_robot_v0)


GYM_IDS = ("pcc_envs/UnicycleNav-v0", "pcc_envs/QuadrotorNav-v0")
GYM_WRAPPERS = {
    "bare": lambda env: env,
    "filter": lambda env: SafetyFilterGymWrapper(env, risk_readout=True),
}
GYM_CASES = [(env_id, name) for env_id in GYM_IDS for name in GYM_WRAPPERS]


def _gym(env_id, wrapper, **kwargs):
    return GYM_WRAPPERS[wrapper](gym.make(env_id, max_steps=20, **kwargs).unwrapped)


@pytest.mark.parametrize(("env_id", "wrapper"), GYM_CASES)
def test_gymnasium_check_env(env_id, wrapper):
    check_env(_gym(env_id, wrapper, render_mode="rgb_array"), skip_render_check=False)


@pytest.mark.parametrize(("env_id", "wrapper"), GYM_CASES)
def test_sb3_check_env(env_id, wrapper):
    sb3_check_env(_gym(env_id, wrapper), warn=True)
