"""The paper's experiments, rerunnable: swaps (Fig. 2/3), Table 2, the epsilon sweep, the report.

Every experiment runs seeded episodes of an :class:`agents.run.RunSpec` through the one episode
loop, :func:`agents.episode.run_episode` (aggregated by :func:`experiments.runner.run`, in
parallel on Ray with an :class:`experiments.parallel.Executor`), and returns JSON-serialisable
dictionaries; the published numbers it is compared with live in
:mod:`experiments.paper`. The CLI front-end is :mod:`pcc.commands.experiments`
(``pcc swap``, ``pcc table2``, ``pcc epsilon-sweep``, ``pcc report``).
"""

RISK_SAMPLES = 20_000
"""Default Monte Carlo draws per pair-step of the belief collision probability (standard error
at most 0.0035)."""
