"""``pcc evaluate``: JSON schema, seeding, metric bounds, the filtered and compared runs."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from agents.run import RunSpec
from experiments.evaluation import run_episodes
from pcc.cli import main
from safety_filter.config import FilterConfig

METRIC_KEYS = {"goal_rate", "collision_rate", "agent_collision_rate", "collisions",
               "timeout_rate", "mean_episode_length", "intervention_rate",
               "mean_correction_norm", "fallback_rate", "filtered_agent_steps", "episodes",
               "agent_episodes", "agent_steps_per_s"}
RATES = ("goal_rate", "collision_rate", "agent_collision_rate", "timeout_rate",
         "intervention_rate", "fallback_rate")
SHORT = RunSpec(env_options={"max_steps": 30})


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A tiny trained model whose training.json records ``max_steps`` 30."""
    out = tmp_path_factory.mktemp("run")
    config = out / "tiny.json"
    config.write_text(json.dumps({"n_copies": 1, "n_steps": 64, "batch_size": 128,
                                  "n_epochs": 1, "net_arch": [16], "env": {"max_steps": 30}}))
    main(["train", "--timesteps", "256", "--out", str(out), "--config", str(config),
          "--no-progress"])
    return out


def evaluate_cli(capsys, *args: str) -> dict:
    assert main(["evaluate", *args, "--json", "--no-progress"]) == 0
    return json.loads(capsys.readouterr().out)


def check_metrics(result: dict, episodes: int) -> None:
    assert METRIC_KEYS <= set(result)
    assert result["episodes"] == episodes and result["agent_episodes"] == 4 * episodes
    for key in RATES:
        assert 0.0 <= result[key] <= 1.0, key
    outcomes = result["goal_rate"] + result["agent_collision_rate"] + result["timeout_rate"]
    assert outcomes == pytest.approx(1.0)
    assert 1 <= result["mean_episode_length"] <= 30


def test_evaluate_json_schema_for_a_run_directory(run_dir, capsys):
    result = evaluate_cli(capsys, "--policy", str(run_dir), "--episodes", "3")
    check_metrics(result, episodes=3)
    assert result["filter"] is False and result["intervention_rate"] == 0.0
    assert result["env"]["env_options"] == {"max_steps": 30}  # taken from training.json
    assert result["policy"] == str(run_dir)


def test_evaluation_is_seeded(run_dir):
    def metrics(seed: int) -> dict:
        result = run_episodes(replace(SHORT, policy=str(run_dir)), episodes=2, seed=seed,
                              progress=False)
        for key in ("agent_steps_per_s", "wall_time_s", "episode_cpu_time_s"):
            result.pop(key)
        return result

    assert metrics(5) == metrics(5)


def test_filtered_evaluation_reports_interventions(run_dir, capsys, tmp_path):
    pytest.importorskip("safety_filter.wrappers")
    out = tmp_path / "eval.json"
    result = evaluate_cli(capsys, "--policy", str(run_dir / "model.zip"), "--filter",
                          "--episodes", "1", "--out", str(out))
    check_metrics(result, episodes=1)
    assert result["filter"] is True and result["epsilon"] == FilterConfig().epsilon
    assert result["filtered_agent_steps"] > 0
    assert json.loads(out.read_text()) == result


def test_compare_runs_the_four_configurations(run_dir, capsys, tmp_path):
    pytest.importorskip("agents.mpc_only")
    pytest.importorskip("agents.goal_seeking")
    out = tmp_path / "compare.json"
    result = evaluate_cli(capsys, "--policy", str(run_dir), "--episodes", "1", "--compare",
                          "--out", str(out))
    labels = [row["label"] for row in result["comparison"]]
    assert labels == ["ppo", "ppo+filter", "goal_seeking+filter", "mpc_only"]
    for row in result["comparison"]:
        check_metrics(row, episodes=1)
    assert out.with_suffix(".png").is_file()


def test_a_run_trained_with_the_filter_is_evaluated_with_its_filter(run_dir, capsys, tmp_path):
    import shutil

    trained = tmp_path / "filtered"
    shutil.copytree(run_dir, trained)
    record = json.loads((trained / "training.json").read_text())
    record["env"]["filter"] = {"epsilon": 0.05, "method": "thomas2021"}
    (trained / "training.json").write_text(json.dumps(record))
    result = evaluate_cli(capsys, "--policy", str(trained), "--episodes", "1")
    assert result["filter"] is True and result["epsilon"] == 0.05
    assert result["method"] == "thomas2021"
    assert result["filter_from"] == str(trained / "training.json")
    result = evaluate_cli(capsys, "--policy", str(trained), "--episodes", "1", "--no-filter")
    assert result["filter"] is False and result["filter_from"] is None
