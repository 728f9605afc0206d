"""experiments.calibration: intervals, rows, step bins, strict JSON, the diagram, a short run."""

import json
import shlex

import numpy as np
import pytest

from agents.run import RunSpec
from experiments.calibration import (
    NOMINAL,
    ROW_KEYS,
    EpisodeRecord,
    calibrate,
    clopper_pearson,
    command_of,
    make_episode_runner,
    markdown_table,
    plot_reliability,
    step_calibration,
    strict_json,
    summarise,
)
from safety_filter.config import FilterConfig


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [
        (0, 10, 0.0, 1 - 0.025 ** (1 / 10)),  # closed form for zero successes
        (10, 10, 0.025 ** (1 / 10), 1.0),
        (5, 10, 0.187086, 0.812914),
        (1, 300, 1 - 0.975 ** (1 / 300), 0.0184313),  # lower: 1 - (1 - p)^n = 0.025
        (0, 0, 0.0, 1.0),
    ],
)
def test_clopper_pearson_known_values(k, n, low, high):
    got = clopper_pearson(k, n)
    assert got == pytest.approx((low, high), rel=1e-4, abs=1e-9)


def test_clopper_pearson_rejects_bad_counts():
    with pytest.raises(ValueError):
        clopper_pearson(3, 2)


def _record(collided: bool, goals: int, fallbacks: int = 0) -> EpisodeRecord:
    return EpisodeRecord(collided=collided, agents=2, collided_agents=int(collided), goals=goals,
                         times_to_goal=[5.0] * goals, filtered_steps=10, interventions=4,
                         fallbacks=fallbacks, step_risk=np.array([0.0, 0.02]),
                         step_collided=np.array([False, collided]))


def test_summarise_row_keys_and_rates():
    records = [_record(True, 1, 2), _record(False, 2), _record(False, 2), _record(False, 0)]
    row = summarise("pcc_bound", 0.05, records)
    assert tuple(row)[: len(ROW_KEYS)] == ROW_KEYS
    assert row["episodes"] == 4 and row["collision_episodes"] == 1
    assert row["collision_episode_rate"] == 0.25
    assert (row["ci_low"], row["ci_high"]) == pytest.approx(clopper_pearson(1, 4))
    assert row["goal_rate"] == 5 / 8 and row["mean_time_to_goal"] == 5.0
    assert row["intervention_rate"] == 0.4 and row["fallback_rate"] == 2 / 40
    assert row["agent_collision_rate"] == 1 / 8
    records[0].max_excess, records[1].max_excess = 0.03, 0.01
    row = summarise("pcc_bound", 0.05, records)
    assert row["excess_episode_rate"] == 0.5 and row["mean_excess"] == pytest.approx(0.01)


def test_recorder_splits_the_excess_spent_at_the_start():
    from types import SimpleNamespace

    from experiments.calibration import START_STEPS, _Recorder

    env = SimpleNamespace(possible_agents=["robot_0"], unwrapped=SimpleNamespace(dt=0.1))
    recorder = _Recorder()
    excess = [0.01, 0.02, 0.02, 0.03, 0.03, 0.05, 0.06]  # cumulative, as SolveInfo reports it
    for value in excess:
        report = {"risk_excess": value, "step_risk": 0.0, "episode_risk": 0.0,
                  "fallback": False, "correction_norm": 0.0}
        recorder(env, None, None, None, {"robot_0": {"filter": report, "collided": False}})
    assert START_STEPS == 5
    assert recorder.record.max_start_excess == 0.03 and recorder.record.max_excess == 0.06
    row = summarise("pcc_bound", 0.05, [recorder.record, _record(False, 1)])
    assert row["mean_start_excess"] == pytest.approx(0.015)
    assert row["mean_excess"] == pytest.approx(0.03)


def test_calibrate_uses_the_same_seeds_for_every_budget():
    seen = []

    def run(method, budget, seed):
        seen.append((method, budget, seed))
        return _record(seed % 2 == 0, 1)

    rows, records = calibrate(run, ["a", "b"], [0.01, 0.1], episodes=3, seed=7)
    assert [(r["method"], r["budget"]) for r in rows] == [
        ("a", 0.01), ("a", 0.1), ("b", 0.01), ("b", 0.1)]
    assert {s for _, _, s in seen} == {7, 8, 9} and len(seen) == 12
    assert all(r["collision_episodes"] == 1 for r in rows)  # seed 8, in every row
    assert len(records[("a", 0.1)]) == 3
    seen.clear()
    rows, _ = calibrate(run, ["a"], [0.1], episodes=2, seed=7, nominal=True)
    assert [(r["method"], r["budget"]) for r in rows] == [(NOMINAL, None), ("a", 0.1)]
    assert seen == [(NOMINAL, None, 7), (NOMINAL, None, 8), ("a", 0.1, 7), ("a", 0.1, 8)]


def test_step_calibration_bins():
    risk = np.array([1e-8, 5e-4, 6e-4, 0.05, 0.2, 1.0])
    hit = np.array([False, False, True, False, True, True])
    bins = step_calibration(risk, hit, edges=(0.0, 1e-3, 0.1, 1.0))
    assert [b["steps"] for b in bins] == [3, 1, 2]
    assert bins[0]["collisions"] == 1 and bins[0]["frequency"] == pytest.approx(1 / 3)
    assert bins[2]["mean_believed"] == pytest.approx(0.6)
    assert bins[0]["ci_low"] < 1 / 3 < bins[0]["ci_high"]


def test_strict_json_has_no_nan_or_inf():
    value = strict_json({"a": np.float64("nan"), "b": [np.inf, np.int64(3)], "c": np.bool_(True),
                         "d": np.array([1.5, -np.inf])})
    text = json.dumps(value, allow_nan=False)
    assert json.loads(text) == {"a": None, "b": [None, 3], "c": True, "d": [1.5, None]}


def test_reliability_diagram_is_written(tmp_path):
    rows = [summarise(m, b, [_record(b > 0.05, 1), _record(False, 1)])
            for m in ("pcc_bound", "thomas2021") for b in (0.01, 0.1)]
    rows.append(summarise(NOMINAL, None, [_record(True, 1), _record(False, 1)]))
    path = tmp_path / "reliability.png"
    plot_reliability(rows, path)
    assert path.stat().st_size > 1000 and path.read_bytes()[:4] == b"\x89PNG"


def test_short_calibration_run_on_the_crossing():
    run = make_episode_runner(RunSpec(
        model="unicycle", n_agents=1, scenario="crossing", env_options={"max_steps": 25},
        filter=FilterConfig(margin=0.0, risk_allocation="episode")))
    rows, records = calibrate(run, ["pcc_bound"], [0.05], episodes=2, seed=0)
    row = rows[0]
    assert row["episodes"] == 2 and row["collision_episodes"] == 0
    record = records[("pcc_bound", 0.05)][0]
    assert record.filtered_steps == 25 and len(record.step_risk) == 25
    assert record.max_episode_risk <= 0.05 + record.max_excess
    nominal = run(NOMINAL, None, 0)  # the same episode without the filter
    assert nominal.filtered_steps == 0 and len(nominal.step_risk) == 0
    json.dumps(strict_json(rows), allow_nan=False)


def test_pcc_calibrate_writes_rows_and_the_diagram(tmp_path, capsys):
    from pcc.cli import main

    argv = ["calibrate", "--model", "unicycle", "--agents", "1", "--scenario", "crossing",
            "--budgets", "0.05", "0.1", "--methods", "pcc_bound", "--episodes", "2",
            "--env", "max_steps=15", "--margin", "0", "--json", "--no-progress",
            "--out", str(tmp_path)]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    assert [row["budget"] for row in result["rows"]] == [None, 0.05, 0.1]
    nominal = result["rows"][0]
    assert nominal["method"] == NOMINAL and nominal["intervention_rate"] == 0.0
    assert list(result["step_calibration"]) == ["pcc_bound@0.05", "pcc_bound@0.1"]
    for row in result["rows"]:
        assert list(row)[: len(ROW_KEYS)] == list(ROW_KEYS)
        assert row["episodes"] == 2 and row["lost_episodes"] == 0
        assert 0.0 <= row["ci_low"] <= row["collision_episode_rate"] <= row["ci_high"] <= 1.0
    assert result["spec"]["filter"]["risk_allocation"] == "episode"
    assert result["machine"]["commit"] and result["machine"]["cpus"] >= 1  # provenance
    assert (tmp_path / "reliability.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((tmp_path / "calibration.json").read_text())["rows"] == result["rows"]
    # the command recorded for the docs reproduces the result, and its table has every row
    command = command_of(result)
    assert "--margin" not in command and "--env max_steps=15" in command  # margin: default
    assert main(shlex.split(command)[1:] + ["--json", "--no-progress"]) == 0
    # an option whose JSON value has spaces and braces stays one shell word
    nested = {**result, "spec": {**result["spec"],
                                 "env_options": {"model_options": {"v_min": -0.25}}}}
    words = shlex.split(command_of(nested))
    assert words[words.index("--env") + 1] == 'model_options={"v_min": -0.25}'
    assert json.loads(capsys.readouterr().out)["rows"] == result["rows"]
    table = markdown_table(result).splitlines()
    assert len(table) == 2 + 3 and table[2].startswith("| unfiltered | - | 2 |")


@pytest.mark.parametrize("argv, message", [
    (["--budgets", "0"], "epsilon must be a probability"),
    (["--methods", "exact"], "unknown method 'exact'"),
    (["--episodes", "0"], "--episodes must be a positive integer"),
])
def test_pcc_calibrate_bad_arguments_exit_2(argv, message, capsys):
    from pcc.cli import main

    assert main(["calibrate", *argv]) == 2
    assert message in capsys.readouterr().err
