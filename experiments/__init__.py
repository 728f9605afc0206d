"""The paper's experiments, rerunnable: swaps (Fig. 2/3), Table 2, the epsilon sweep, the report.

Every experiment runs seeded episodes through one loop, :func:`experiments.runner.run`,
and returns JSON-serialisable dictionaries; the published numbers it is compared with live in
:mod:`experiments.paper`. The CLI front-end is :mod:`pcc.commands.experiments`
(``pcc swap``, ``pcc table2``, ``pcc epsilon-sweep``, ``pcc report``).
"""

RISK_SAMPLES = 20_000
"""Default Monte Carlo draws per pair-step of the belief collision probability (standard error
at most 0.0035)."""
