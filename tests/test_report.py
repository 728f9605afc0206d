"""``experiments.report.markdown``: the template filled in from a stored result dict."""

from __future__ import annotations

import json
from pathlib import Path

from experiments.report import markdown

DATA = Path(__file__).parent / "data"


def test_markdown_matches_the_stored_report():
    # report_results.json: docs/results.json cut to five swaps of two runs, a fixed machine;
    # report_results.md: the text markdown() wrote for it when the prose moved to the template
    results = json.loads((DATA / "report_results.json").read_text())
    assert markdown(results) == (DATA / "report_results.md").read_text()


def test_markdown_leaves_no_field_unfilled():
    text = markdown(json.loads((DATA / "report_results.json").read_text()))
    assert "${" not in text and "nan" not in text
