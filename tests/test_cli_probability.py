"""``pcc table1``, ``pcc validity`` and ``pcc bench probability``: output schema and content."""

import json

import pytest

from pcc.cli import main
from safety_filter.probability import METHODS

TABLE1_KEYS = {"method", "probability", "paper", "valid_upper_bound", "time_ms_mean",
               "time_ms_std"}


def run(capsys, *argv):
    assert main(list(argv)) == 0
    return capsys.readouterr().out


def test_table1_json(capsys):
    rows = json.loads(run(capsys, "table1", "--json", "--repeats", "2"))
    assert [row["method"] for row in rows] == list(METHODS)
    assert all(set(row) == TABLE1_KEYS for row in rows)
    by_name = {row["method"]: row for row in rows}
    for method, ours, paper in [("exact", 0.4325, 0.1728), ("thomas2021", 0.1772, 0.1772),
                                ("zhu2019", 0.5398, 0.5398), ("bounding_volume", 1.0, 1.0),
                                ("park2018", 1.0, 1.0), ("hardy2013", 0.5152, 0.1601)]:
        assert round(by_name[method]["probability"], 4) == ours
        assert by_name[method]["paper"] == paper
    assert by_name["pcc_bound"]["paper"] is None and by_name["pcc_bound"]["valid_upper_bound"]
    assert not by_name["thomas2021"]["valid_upper_bound"]
    assert all(row["time_ms_mean"] > 0 and row["time_ms_std"] >= 0 for row in rows)


def test_table1_text_makes_the_papers_errors_visible(capsys):
    out = run(capsys, "table1", "--repeats", "1")
    assert "0.1728 is wrong" in out and "truth is 0.4325" in out
    assert "under-estimates" in out and "NOT an upper bound" in out
    thomas = next(line for line in out.splitlines() if line.startswith("thomas2021"))
    assert "0.1772" in thomas and "NO" in thomas and "yes" in thomas  # invalid, below truth


def test_table1_with_an_uncertain_obstacle(capsys):
    rows = json.loads(run(capsys, "table1", "--json", "--repeats", "1", "--obstacle-cov", "0.01"))
    by_name = {row["method"]: row for row in rows}
    assert all(row["paper"] is None for row in rows)
    # S = 0.05 I: isotropic, so the ncx2 bound is exact
    assert by_name["exact"]["probability"] == pytest.approx(
        by_name["ncx2_bound"]["probability"], abs=1e-8)
    assert by_name["exact"]["probability"] != pytest.approx(0.4325, abs=1e-3)


def test_validity_json_and_plot(capsys, tmp_path):
    plot = tmp_path / "validity.png"
    rows = json.loads(run(capsys, "validity", "--json", "--plot", str(plot)))
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    by_name = {row["method"]: row for row in rows}
    assert set(by_name) == set(METHODS) - {"exact"}
    for row in rows:
        assert set(row) == {"method", "valid_upper_bound", "cases", "underestimate_fraction",
                            "underestimate_fraction_2d", "underestimate_fraction_3d",
                            "median_ratio_2d", "median_ratio_3d"}
        if row["valid_upper_bound"]:
            assert row["underestimate_fraction"] == 0.0, row["method"]
            assert row["median_ratio_2d"] >= 1.0 and row["median_ratio_3d"] >= 1.0
    assert by_name["thomas2021"]["underestimate_fraction"] > 0.4
    assert by_name["pcc_bound"]["median_ratio_2d"] < by_name["zhu2019"]["median_ratio_2d"]


def test_validity_text(capsys):
    out = run(capsys, "validity")
    assert "against exact" in out and "pcc_bound" in out


def test_bench_probability_json(capsys):
    result = json.loads(run(capsys, "bench", "probability", "--json", "--pairs", "300",
                            "--mc-samples", "20000"))
    rows = result["methods"]
    assert {(row["method"], row["dim"]) for row in rows} == {(m, d) for m in METHODS
                                                             for d in (2, 3)}
    for row in rows:
        assert row["single_us"] > 0 and row["batched_us_per_pair"] > 0
        assert row["batch_pairs"] == (3 if row["method"] in ("monte_carlo", "lambert2008")
                                      else 300)
    for row in result["exact_vs_monte_carlo"]:
        assert row["n_samples"] == 20000 and row["speed_ratio"] > 0
        assert row["abs_error"] <= 5 * row["monte_carlo_stderr"] + 1e-4


@pytest.mark.parametrize("argv, message", [
    (["table1", "--repeats", "0"], "--repeats must be a positive integer"),
    (["table1", "--obstacle-cov", "-1"], "--obstacle-cov must be >= 0"),
    (["bench", "probability", "--pairs", "0"], "--pairs must be a positive integer"),
])
def test_bad_arguments_exit_2_with_a_one_line_message(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("pcc: ") and message in err and err.count("\n") == 1
