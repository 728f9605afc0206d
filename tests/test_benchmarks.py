"""The benchmark commands run and report consistent rows (not their speed: that is measured by
running them, not in tests)."""

import pytest

from pcc.cli import main


def test_bench_filter_row_is_consistent():
    from benchmarks.filter_bench import bench_setup

    row = bench_setup("unicycle", 2, seed=0, max_steps=6)
    assert row["setup"] == "unicycle-2-swap" and row["robot_steps"] == 2 * 6
    assert 0 < row["qp_median_ms"] <= row["whole_median_ms"] <= row["whole_p95_ms"]
    assert 0.0 < row["outside_qp_share"] < 1.0
    assert row["filter_over_env"] > 0
    assert row["refined_share"] == 0.0 and row["fallback_share"] == 0.0  # a clear 2-robot start
    assert row["whole_p95_ms_plain"] == row["whole_p95_ms"]


def test_bench_mpc_row_has_ipopt_and_the_paper_beside_ours():
    from benchmarks.mpc_bench import _bench
    from safety_filter import FilterConfig, blasfeo

    row = _bench("unicycle", 2, FilterConfig(), seed=0, episodes=1, progress=False)
    assert 0 < row["solves"] <= 2 * row["steps"] and row["goals_reached"] == 2
    assert row["speedup_vs_ipopt"] == pytest.approx(row["ipopt_median_ms"] / row["median_ms"])
    assert row["paper_mpc_ms_mean"] == 9.50  # the paper's mobile-robot mean (its Sec. V)
    assert row["blasfeo"] == blasfeo.in_use()


def test_bench_filter_risk_row_matches_its_baseline():
    """The risk accounting and its baseline charge the same numbers on the recorded steps."""
    from benchmarks.filter_bench import risk_accounting

    row = risk_accounting("unicycle", 3, seed=0, max_steps=8, repeats=1)
    assert row["setup"] == "unicycle-3-swap" and row["calls"] == 3 * 8
    assert row["max_abs_diff"] == 0.0 and row["ours_cpu_us"] > 0 and row["baseline_cpu_us"] > 0


@pytest.mark.parametrize("model", ["unicycle", "quadrotor"])
def test_bench_filter_propagation_row_matches_its_numpy_baseline(model):
    """The compiled covariance recursion and the numpy one agree to rounding on every solve
    of a short swap (one per robot-step at least)."""
    from benchmarks.filter_bench import propagation

    row = propagation(model, 2, seed=0, max_steps=5, repeats=1)
    assert row["setup"] == f"{model}-2-swap" and row["calls"] >= 2 * 5
    assert row["max_rel_diff"] < 1e-12 and row["ours_cpu_us"] > 0 and row["baseline_cpu_us"] > 0


@pytest.mark.parametrize("model", ["unicycle", "quadrotor"])
def test_bench_filter_lockstep_row_times_the_same_swaps_alone_and_together(model):
    from benchmarks.filter_bench import lockstep_setup

    row = lockstep_setup(model, 2, swaps=2, seed=0, max_steps=5)
    assert row["setup"] == f"{model}-2-swap" and row["robot_steps"] == 2 * 2 * 5
    for kind in ("alone", "together"):
        assert 0 < row[f"{kind}_qp_median_ms"] <= row[f"{kind}_whole_median_ms"]
        assert 0.0 < row[f"{kind}_outside_qp_share"] < 1.0
    assert row["together_over_alone"] == pytest.approx(
        row["together_whole_median_ms"] / row["alone_whole_median_ms"])


def test_bench_ppo_repeats_report_medians_and_each_rounds_share(capsys):
    import json
    import statistics

    assert main(["bench", "ppo", "--agents", "2", "--timesteps", "64", "--repeats", "3",
                 "--env", "max_steps=10", "--json", "--no-progress"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows["repeats"] == 3 and len(rows["filtered_share_rounds"]) == 3
    assert rows["filtered_share"] == statistics.median(rows["filtered_share_rounds"])
    assert rows["slowdown"] == pytest.approx(1 / rows["filtered_share"])
    assert isinstance(rows["filter"]["timesteps"], int) and rows["filter"]["timesteps"] >= 64


@pytest.mark.parametrize("argv, message", [
    (["bench", "filter", "--max-steps", "0"], "--max-steps must be a positive integer"),
    (["bench", "filter", "--lockstep", "1"], "--lockstep must be 0"),
    (["bench", "constraints", "--repeats", "0"], "--repeats must be a positive integer"),
    (["bench", "ppo", "--repeats", "0"], "--repeats must be a positive integer"),
    (["bench", "constraints", "--methods", "exact"], "unknown method 'exact'"),
])
def test_bench_bad_arguments_exit_2(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_bench_cores_measures_alone_and_together():
    """One episode per worker and phase: the ratios are those of the measured CPU times."""
    from benchmarks.cores_bench import measure

    result = measure(1)
    assert result["episodes"] == 1 and len(result["together_cpu_s"]) == 2
    assert result["alone_cpu_s"] > 0 and all(t > 0 for t in result["together_cpu_s"])
    assert result["slowdown"] == pytest.approx(
        sum(result["together_cpu_s"]) / 2 / result["alone_cpu_s"])
    assert result["ceiling_speedup"] == pytest.approx(2 / result["slowdown"])
