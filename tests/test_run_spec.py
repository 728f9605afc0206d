"""``agents.run.RunSpec`` and ``agents.episode.run_episode``: one spec (JSON, pickle, validation,
old training.json files) and one episode loop (seeded, timings from either info key)."""

from __future__ import annotations

import json
import pickle
from dataclasses import replace

import numpy as np
import pytest

from agents.episode import _solve_record, run_episode
from agents.run import RunSpec, dumps
from safety_filter.config import FilterConfig

SHORT = RunSpec(n_agents=2, env_options={"max_steps": 12},
                filter=FilterConfig(epsilon=0.05, horizon=8))


def test_json_and_pickle_round_trip():
    assert RunSpec.from_dict(json.loads(json.dumps(SHORT.to_dict()))) == SHORT
    assert pickle.loads(pickle.dumps(SHORT)) == SHORT
    plain = RunSpec(policy="mpc_only", keep_right=0.5)
    assert RunSpec.from_dict(plain.to_dict()) == plain


def test_reads_the_env_entry_of_old_training_json_files():
    old = {"model": "unicycle", "n_agents": 3, "scenario": "swap", "options": {"max_steps": 9},
           "filter": True, "epsilon": 0.2, "method": "thomas2021", "margin": None,
           "risk_allocation": "horizon"}
    spec = RunSpec.from_dict(old)
    assert spec.env_options == {"max_steps": 9} and spec.n_agents == 3
    assert spec.filter == FilterConfig(epsilon=0.2, method="thomas2021",
                                       risk_allocation="horizon")
    assert RunSpec.from_dict({**old, "filter": False}).filter is None


def test_replace_routes_filter_and_env_fields():
    spec = SHORT.replace(method="thomas2021", measurement_noise_scale=4.0, n_agents=3)
    assert spec.filter.method == "thomas2021" and spec.filter.horizon == 8
    assert spec.env_options == {"max_steps": 12, "measurement_noise_scale": 4.0}
    assert spec.n_agents == 3
    with pytest.raises(ValueError, match="no filter"):
        RunSpec().replace(epsilon=0.2)


@pytest.mark.parametrize("changes", [{"n_agents": 0}, {"scenario": "maze"},
                                     {"env_options": {"no_such_field": 1}},
                                     {"keep_right": -1.0}, {"risk_samples": -1}])
def test_invalid_specs_are_refused_at_construction(changes):
    with pytest.raises(ValueError):
        replace(SHORT, **changes)


def test_modes_and_what_is_filtered():
    assert SHORT.mode == "filter" and SHORT.filtered
    assert replace(SHORT, filter=None).mode == "nominal"
    mpc = replace(SHORT, policy="mpc_only")
    assert mpc.mode == "mpc-only" and not mpc.filtered
    assert mpc.describe()["epsilon"] == 0.05
    assert replace(SHORT, filter=None).describe()["epsilon"] is None


@pytest.mark.parametrize("policy", ["goal_seeking", "mpc_only"])
@pytest.mark.parametrize("route", [True, False])
def test_the_route_option_reaches_both_scripted_policies(policy, route):
    spec = replace(SHORT, policy=policy, route_around_obstacles=route)
    assert spec.make_policy().route_around_obstacles is route
    assert spec.describe()["route_around_obstacles"] is route


def test_run_episode_is_a_function_of_spec_and_seed():
    first = run_episode(SHORT, 4)
    env, policy = SHORT.make_env(), SHORT.make_policy()
    run_episode(SHORT, 9, env=env, policy=policy)  # a used env and policy ...
    again = run_episode(SHORT, 4, env=env, policy=policy)  # ... give the fresh result
    np.testing.assert_array_equal(first.history.true_positions, again.history.true_positions)
    assert first.outcome == again.outcome and first.corrections == again.corrections
    assert first.steps == 12 and first.filtered_agent_steps == first.agent_steps > 0
    assert all(len(times) == 12 for times in first.mpc_ms)


def test_timings_come_from_filter_timing_when_present():
    entry = {"fallback": True, "solve_time": 1.0, "solve_cpu_time": 1.0, "total_time": 1.0}
    timing = {"solve_time": 0.5, "solve_cpu_time": 0.25, "total_time": 0.75}
    assert _solve_record({"filter": entry, "filter_timing": timing}, None, "a") == {
        **timing, "fallback": True}
    assert _solve_record({"filter": entry}, None, "a") == entry
    assert _solve_record({}, None, "a") is None


def test_dumps_is_strict_json():
    text = dumps({"a": float("inf"), "b": [float("nan"), np.float64(2.0)], "c": (1, 2)})
    assert json.loads(text) == {"a": None, "b": [None, 2.0], "c": [1, 2]}
