"""Markdown tables: the one text format of every experiment, printed by the CLI and written by
``pcc report`` (markdown pipes read fine in a terminal)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def cell(value: Any, digits: int = 2) -> str:
    """``value`` as table text: ``-`` for ``None``, ``yes``/``no`` for booleans, ``digits``
    decimals for reals (rates go through :func:`percent`)."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def percent(value: float | None) -> str:
    """A fraction in [0, 1] as a percentage (``-`` for ``None``)."""
    return "-" if value is None else f"{100 * value:.0f}%"


def versus(ours: str, paper: str) -> str:
    """``ours (paper: x)``, or ``ours`` when the paper has no number."""
    return ours if paper == "-" else f"{ours} (paper {paper})"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub-flavoured markdown table with columns padded to equal width."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    lines = [headers, ["-" * w for w in widths], *rows]
    return "\n".join(
        "| " + " | ".join(text.ljust(w) for text, w in zip(line, widths, strict=True)) + " |"
        for line in lines
    )
