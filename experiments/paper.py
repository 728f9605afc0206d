"""The numbers Thomas et al. publish for their experiments, as data (source: the paper and
``/work/shared/paper/NOTES.md``), so every table prints them beside ours.

The paper's own constraint ("our method" in its Table 2) is our ``thomas2021``; the paper ran
ACADO-generated MPC on an Intel i7-6500U in Gazebo.
"""

from __future__ import annotations

from typing import Any

HARDWARE = "ACADO-generated MPC, Intel Core i7-6500U (Gazebo)"

TABLE2_NOISE_SCALES = (1.0, 4.0, 16.0)
"""Measurement noise of Table 2: Sigma, 4 Sigma, 16 Sigma."""

TABLE2: dict[tuple[str, float], dict[str, float]] = {
    ("bounding_volume", 1.0): {"d": 0.50, "l": 3.31, "T": 16.19},
    ("bounding_volume", 4.0): {"d": 0.70, "l": 3.90, "T": 16.34},
    ("bounding_volume", 16.0): {"d": 0.81, "l": 4.26, "T": 16.54},
    ("thomas2021", 1.0): {"d": 0.49, "l": 3.28, "T": 16.01},
    ("thomas2021", 4.0): {"d": 0.58, "l": 3.59, "T": 16.13},
    ("thomas2021", 16.0): {"d": 0.61, "l": 3.71, "T": 16.29},
}
"""Table 2 (10 runs per cell): ``d`` minimum robot-obstacle distance (m), ``l`` path length
(m), ``T`` duration (s), keyed by ``(method, noise scale)``. ``pcc_bound`` is not in the paper."""

SWAP: dict[tuple[str, int], dict[str, Any]] = {
    ("unicycle", 2): {"runs": 10, "epsilon": 0.1, "success_rate": 1.0, "collisions": 0,
                      "min_separation": 0.2, "mpc_ms_mean": 9.50},
    ("unicycle", 4): {"runs": 10, "epsilon": 0.1, "success_rate": 1.0, "collisions": 0,
                      "min_separation": 0.2, "mpc_ms_mean": 9.50},
    ("quadrotor", 4): {"runs": None, "epsilon": 0.1, "success_rate": 1.0, "collisions": None,
                       "min_separation": None, "mpc_ms_mean": 3.05},
    ("quadrotor", 6): {"runs": None, "epsilon": 0.1, "success_rate": 1.0, "collisions": None,
                       "min_separation": None, "mpc_ms_mean": 3.05},
}
"""The swaps (Fig. 2/3), keyed by ``(model, robots)``. The paper gives one mean MPC time per
robot type (9.50 ms mobile robots, 3.05 ms quadrotors), "a minimum separation of 0.2 m" for the
mobile robots and, for quadrotors, "100% success for eps below 0.1" without a run count."""

EPSILON_SWEEP = {
    "unicycle": "success rate below 100% for collision probability thresholds above 0.2",
    "quadrotor": "100% success for collision probability thresholds below 0.1",
}
"""What the paper says about the threshold (no numbers beyond these)."""


def table2(method: str, noise_scale: float) -> dict[str, float] | None:
    """The paper's ``d``, ``l``, ``T`` for a Table 2 cell, or ``None`` if it has none."""
    return TABLE2.get((method, float(noise_scale)))


def swap(model: str, n_agents: int) -> dict[str, Any] | None:
    """The paper's swap figures for ``(model, robots)``, or ``None`` beyond the paper."""
    return SWAP.get((model, int(n_agents)))
