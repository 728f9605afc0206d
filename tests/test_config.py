"""FilterConfig: one declaration of the filter options, validated at construction; the public
API of the safety_filter package."""

import dataclasses

import numpy as np
import pytest

from pcc_envs.models import quadrotor, unicycle
from safety_filter.config import MIN_EPSILON, FilterConfig


@pytest.mark.parametrize("changes, message", [
    ({"epsilon": 0.0}, "epsilon must be a probability"),
    ({"epsilon": 1.0}, "epsilon must be a probability"),
    ({"epsilon": 1e-17}, "epsilon must be a probability"),
    ({"epsilon": float("nan")}, "epsilon must be a finite number"),
    ({"epsilon": "0.1"}, "epsilon must be a finite number"),
    ({"method": "exact"}, "unknown method 'exact'"),
    ({"solver": "osqp"}, "unknown solver 'osqp'"),
    ({"risk_allocation": "foo"}, "unknown risk_allocation 'foo'"),
    ({"horizon": 0}, "horizon must be a positive integer"),
    ({"horizon": -3}, "horizon must be a positive integer"),
    ({"horizon": 2.7}, "horizon must be a positive integer"),
    ({"horizon": True}, "horizon must be a positive integer"),
    ({"margin": -1.0}, "margin must be finite and >= 0"),
    ({"margin": float("inf")}, "margin must be a finite number"),
    ({"slack_tolerance": -1e-3}, "slack_tolerance must be finite and >= 0"),
    ({"temperature": 3}, "unknown filter option"),
])
def test_bad_settings_fail_at_construction_naming_the_field(changes, message):
    with pytest.raises(ValueError, match=message):
        FilterConfig().replace(**changes)
    if "temperature" not in changes:
        with pytest.raises(ValueError, match=message):
            FilterConfig(**changes)


def test_config_round_trips_and_is_frozen():
    config = FilterConfig(epsilon=0.05, horizon=np.int64(12), margin=0.0)
    assert FilterConfig.from_dict(config.to_dict()) == config
    assert FilterConfig(epsilon=MIN_EPSILON).epsilon == MIN_EPSILON
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.epsilon = 0.2  # type: ignore[misc]


def test_filter_wrappers_and_mpc_only_take_one_config():
    import pcc_envs
    from agents.mpc_only import MPCOnly
    from safety_filter import SafetyFilter, SafetyFilterWrapper

    config = FilterConfig(epsilon=0.05, margin=0.0, horizon=7)
    assert SafetyFilter(unicycle(), config).horizon == 7
    overridden = SafetyFilter(unicycle(), config, epsilon=0.2)
    assert (overridden.epsilon, overridden.margin, overridden.horizon) == (0.2, 0.0, 7)
    assert SafetyFilter(quadrotor()).horizon == quadrotor().default_horizon == 20
    env = SafetyFilterWrapper(pcc_envs.parallel_env(n_agents=2), config)
    assert {f.config for f in env.filters.values()} == {config}
    assert MPCOnly(config, method="zhu2019").config == config.replace(method="zhu2019")
    with pytest.raises(ValueError, match="config must be a FilterConfig"):
        SafetyFilter(unicycle(), 0.1)


def test_package_exports_the_public_api():
    import safety_filter

    for name in safety_filter.__all__:
        assert getattr(safety_filter, name) is not None
    with pytest.raises(AttributeError):
        safety_filter.no_such_name  # noqa: B018


def test_for_env_takes_episode_steps_or_the_env_max_steps():
    import pcc_envs
    from safety_filter import SafetyFilter

    env = pcc_envs.parallel_env(n_agents=2, max_steps=37)
    assert SafetyFilter.for_env(env, risk_allocation="episode").episode_steps == 37
    assert SafetyFilter.for_env(env, risk_allocation="episode", episode_steps=12).episode_steps \
        == 12
