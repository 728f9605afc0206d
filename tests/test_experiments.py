"""``pcc swap``, ``pcc table2``, ``pcc epsilon-sweep`` and ``pcc report``: short runs, their JSON
schema and invariants (the safe configuration, ``pcc_bound`` at eps = 0.1, never collides and
keeps a positive true separation), and the Monte Carlo belief collision probability."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents.episode import EpisodeRecord, belief_collision_probability
from experiments.report import ReportPlan, build_report
from pcc.cli import main
from pcc_envs.history import EpisodeHistory
from safety_filter.probability import collision_probability

SWAP_KEYS = {"success_rate", "collisions", "min_separation", "mpc_ms_mean", "mpc_ms_p95",
             "mpc_ms_per_robot", "path_length_mean", "duration_mean", "per_run", "spec",
             "paper", "runs", "fallback_rate"}
RUN_KEYS = {"seed", "success", "collisions", "min_separation", "path_length", "duration",
            "mpc_ms_mean", "mpc_ms_p95", "mpc_ms_per_robot", "reached", "collided",
            "final_distance", "straight_distance"}


def cli_json(capsys, *args: str) -> dict:
    assert main([*args, "--json", "--no-progress"]) == 0
    return json.loads(capsys.readouterr().out)


def check_safe_swap(result: dict, agents: int, runs: int) -> None:
    assert SWAP_KEYS <= set(result)
    assert result["runs"] == runs and len(result["per_run"]) == runs
    for run in result["per_run"]:
        assert RUN_KEYS <= set(run)
        assert len(run["path_length"]) == len(run["duration"]) == agents
    assert result["collisions"] == 0
    assert result["min_separation"] > 0.0
    assert len(result["mpc_ms_per_robot"]) == agents
    assert 0.0 < result["mpc_ms_mean"] <= result["mpc_ms_p95"]
    assert 0.0 < result["mpc_cpu_ms_mean"] <= result["mpc_cpu_ms_p95"]


def test_unicycle_swap_is_safe_and_reaches_the_goals(capsys, tmp_path):
    plot = tmp_path / "swap.png"
    result = cli_json(capsys, "swap", "--model", "unicycle", "--agents", "2", "--runs", "1",
                      "--max-steps", "160", "--risk-samples", "4000", "--plot", str(plot))
    check_safe_swap(result, agents=2, runs=1)
    assert result["success_rate"] == 1.0
    assert result["paper"]["mpc_ms_mean"] == pytest.approx(9.50)
    assert result["spec"]["method"] == "pcc_bound" and result["spec"]["epsilon"] == 0.05
    assert result["spec"]["risk_allocation"] == "episode" and result["spec"]["margin"] == 0.0
    assert 0.0 <= result["step_collision_probability_max"] <= 1.0
    assert plot.stat().st_size > 10_000


def test_quadrotor_and_mpc_only_swaps_are_safe(capsys):
    result = cli_json(capsys, "swap", "--model", "quadrotor", "--agents", "4", "--runs", "1",
                      "--horizon", "10", "--max-steps", "40")
    check_safe_swap(result, agents=4, runs=1)
    result = cli_json(capsys, "swap", "--mode", "mpc-only", "--agents", "3", "--runs", "2",
                      "--max-steps", "60")
    check_safe_swap(result, agents=3, runs=2)
    assert [r["seed"] for r in result["per_run"]] == [0, 1]


def test_swap_prints_the_paper_beside_ours(capsys):
    assert main(["swap", "--mode", "nominal", "--agents", "2", "--runs", "1", "--max-steps",
                 "20", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "(paper 100%)" in text and "robot_1" in text


def test_table2_rows(capsys, tmp_path):
    plot = tmp_path / "table2.png"
    result = cli_json(capsys, "table2", "--runs", "1", "--methods", "bounding_volume",
                      "pcc_bound", "--noise-scales", "1", "16", "--max-steps", "120",
                      "--risk-samples", "4000", "--plot", str(plot))
    rows = result["rows"]
    assert [(r["method"], r["noise_scale"]) for r in rows] == [
        ("bounding_volume", 1.0), ("pcc_bound", 1.0), ("bounding_volume", 16.0),
        ("pcc_bound", 16.0)]
    for row in rows:
        assert {"method", "noise_scale", "d", "l", "T", "collisions", "paper"} <= set(row)
        assert row["collisions"] == 0
        assert row["d"] > 0.4  # true centre distance above robot + obstacle radius
        assert row["l"] > 0 and row["T"] > 0
    assert rows[0]["paper"] == {"d": 0.50, "l": 3.31, "T": 16.19}
    assert rows[1]["paper"] is None
    assert [o["noise_scale"] for o in result["ordering"]] == [1.0, 16.0]
    assert plot.exists()


def test_epsilon_sweep_rows(capsys, tmp_path):
    result = cli_json(capsys, "epsilon-sweep", "--agents", "2", "--runs", "1", "--epsilons",
                      "0.1", "0.3", "--max-steps", "100", "--risk-samples", "4000",
                      "--plot", str(tmp_path / "sweep.png"))
    rows = result["rows"]
    assert [(r["method"], r["epsilon"]) for r in rows] == [
        ("thomas2021", 0.1), ("thomas2021", 0.3), ("pcc_bound", 0.1), ("pcc_bound", 0.3)]
    for row in rows:
        assert 0.0 <= row["success_rate"] <= 1.0
        assert 0.0 <= row["peak_collision_probability_mean"] <= row[
            "step_collision_probability_max"] <= 1.0
    assert rows[2]["collisions"] == 0


def test_report_writes_markdown_json_and_figures(tmp_path, capsys):
    plan = ReportPlan(runs=1, scale_runs=1, table2_runs=1, sweep_runs=1,
                      swaps=(("unicycle", 2), ("quadrotor", 2)), scale=(("unicycle", 3),),
                      epsilons=(0.1,)).shortened(horizon=8, max_steps=15)
    path = build_report(tmp_path, plan, progress=False)
    text = path.read_text()
    results = json.loads((tmp_path / "results.json").read_text())
    assert {s["group"] for s in results["swaps"]} == {"paper", "baseline", "ablation", "scale"}
    for figure in ("scaling", "table2", "epsilon_sweep", "swap_unicycle_2_filter",
                   "swap_quadrotor_2_filter", "swap_unicycle_4_nominal",
                   "swap_unicycle_4_filter_per_step", "swap_unicycle_3_filter"):
        assert (tmp_path / "figures" / f"{figure}.png").exists(), figure
        assert f"figures/{figure}.png" in text
    assert "## Targets and whether they were met" in text and "nan" not in text
    (tmp_path / "results.md").unlink()
    assert main(["report", "--out", str(tmp_path), "--render-only"]) == 0
    assert (tmp_path / "results.md").read_text() == text


def _history(means: np.ndarray, covs: np.ndarray) -> EpisodeHistory:
    steps, n, d = means.shape
    return EpisodeHistory(
        model="unicycle", dt=0.1, robot_radius=0.2, names=tuple(f"robot_{i}" for i in range(n)),
        true_positions=means, belief_means=means, belief_covs=covs,
        goals=np.zeros((n, d)), obstacle_means=np.array([[5.0, 5.0]]),
        obstacle_covs=np.array([0.01 * np.eye(2)]), obstacle_radii=np.array([0.2]),
        obstacle_true=np.array([[5.0, 5.0]]), collided=np.zeros(n, bool),
        reached=np.ones(n, bool))


def test_belief_collision_probability_matches_the_exact_value():
    means = np.array([[[0.0, 0.0], [0.5, 0.0]], [[0.0, 0.0], [0.7, 0.1]],
                      [[0.0, 0.0], [4.0, 0.0]]])
    covs = np.broadcast_to(np.diag([0.02, 0.01]), (3, 2, 2, 2)).copy()
    samples = 200_000
    probability, names = belief_collision_probability(
        _history(means, covs), samples, np.random.default_rng(0))
    assert names == ["robot_0-robot_1", "robot_0-obstacle_0", "robot_1-obstacle_0"]
    exact = collision_probability(means[:2, 0], covs[:2, 0], means[:2, 1], covs[:2, 1], 0.2, 0.2)
    error = 4 * np.sqrt(exact * (1 - exact) / samples)
    assert np.all(np.abs(probability[:2, 0] - exact) <= error)
    assert exact[0] > 0.1  # the close pair is a real test of the estimate
    assert np.all(probability[2] == 0.0)  # 4 m apart: pruned, below 1e-9
    assert np.all(probability[:, 1:] == 0.0)  # the obstacle is far from both robots


def test_certified_steps_exclude_pairs_with_a_fallen_back_robot():
    means = np.zeros((3, 3, 2))
    covs = np.broadcast_to(0.01 * np.eye(2), (3, 3, 2, 2)).copy()
    fallback = np.zeros((3, 3), bool)
    fallback[1, 2] = True  # robot_2 fell back on the step leading to index 1
    empty = [[], [], []]
    episode = EpisodeRecord(0, _history(means, covs), {}, np.ones(3, int), 2, 6, empty, empty,
                            empty, fallback, pair_risk=np.full((3, 6), 0.5))
    names = ["0-1", "0-2", "1-2", "0-o", "1-o", "2-o"]
    certified = dict(zip(names, episode.certified().T.tolist(), strict=True))
    assert certified["0-1"] == [True, True, True] and certified["0-o"] == [True, True, True]
    for pair in ("0-2", "1-2", "2-o"):
        assert certified[pair] == [True, False, True]
