"""``experiments.report.markdown``: the template filled in from a stored result dict."""

from __future__ import annotations

import json
from pathlib import Path

from agents.run import RunSpec
from experiments.calibration import NOMINAL, EpisodeRecord, summarise
from experiments.report import calibration_text, markdown
from safety_filter.config import FilterConfig

DATA = Path(__file__).parent / "data"


def test_markdown_matches_the_stored_report():
    # report_results.json: docs/results.json cut to five swaps of two runs, a fixed machine;
    # report_results.md: the text markdown() wrote for it (regenerate it when the prose changes)
    results = json.loads((DATA / "report_results.json").read_text())
    assert markdown(results) == (DATA / "report_results.md").read_text()


def test_markdown_leaves_no_field_unfilled():
    text = markdown(json.loads((DATA / "report_results.json").read_text()))
    assert "${" not in text and "nan" not in text


def test_calibration_results_are_rendered_with_their_command():
    spec = RunSpec(n_agents=4, scenario="random", env_options={"n_obstacles": 6},
                   filter=FilterConfig(margin=0.0, risk_allocation="episode"))
    hit = EpisodeRecord(collided=True, agents=4, collided_agents=1, goals=3, times_to_goal=[9.0])
    clean = EpisodeRecord(collided=False, agents=4, collided_agents=0, goals=4,
                          times_to_goal=[10.0] * 4)
    rows = [summarise(NOMINAL, None, [hit, hit]), summarise("pcc_bound", 0.05, [clean, hit])]
    text = calibration_text({"u4": {"spec": spec.to_dict(), "seed": 31000, "rows": rows}})
    assert text.startswith("### u4\n")
    assert ("`pcc calibrate --model unicycle --agents 4 --scenario random --methods pcc_bound "
            "--budgets 0.05 --episodes 2 --seed 31000 --env n_obstacles=6`") in text
    assert "| unfiltered | - | 2 | 2 / 2 " in text and "| pcc_bound | 0.05 | 2 | 1 / 2 " in text
    assert "| **no** |" in text  # 1 / 2 is above the budget
    assert "![u4](calibration/u4/reliability.png)" in text
    assert "No calibration results" in calibration_text({})


def test_the_per_step_ablation_is_named_apart_from_the_paper_swap():
    from experiments.report import _name

    spec = {"model": "unicycle", "n_agents": 4, "mode": "filter", "margin": 0.0,
            "risk_allocation": "episode"}
    assert _name({"spec": spec}) == "unicycle x4 swap (filter, margin 0 m)"
    ablation = {**spec, "risk_allocation": "step"}
    assert _name({"spec": ablation}) == (
        "unicycle x4 swap (filter, margin 0 m, the paper's per-step eps)")
