"""Shared fixtures: one local Ray instance for every test marked ``ray``; no background C
compilation of MPC functions (``PCC_CODEGEN=0``) unless a test asks for it
(``tests/test_codegen.py`` does): the interpreted and compiled functions give the same numbers,
and compilation is a benchmark concern, not a test's.

Tests marked ``ray`` are put in one pytest-xdist group (``--dist loadgroup`` in pyproject), so
under ``pytest -n 2`` they all run in the same worker process and share the instance that
:func:`ray_session` starts once (8 CPUs, so the 8-worker test can run on any machine).
"""

from __future__ import annotations

import os

import pytest

RAY_CPUS = 8
os.environ.setdefault("PCC_CODEGEN", "0")
# before anything imports ray: Ray reads it at import, and client and cluster must agree
os.environ.setdefault("RAY_AUTH_MODE", "disabled")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("ray") is not None:
            item.add_marker(pytest.mark.xdist_group("ray"))


@pytest.fixture(scope="session")
def ray_session():
    """The session's local Ray (``RAY_CPUS`` CPUs); skipped when Ray is not installed."""
    ray = pytest.importorskip("ray")
    os.environ.setdefault("RAY_raylet_start_wait_time_s", "180")  # loaded CI machines
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=RAY_CPUS, include_dashboard=False, logging_level="ERROR")
    yield ray
    if started:
        ray.shutdown()
