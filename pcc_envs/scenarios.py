"""Scenarios: initial true states, goals and static obstacles (world frame, SI units).

* ``swap`` -- ``n`` robots evenly spaced on a circle of radius ``swap_radius`` around the origin,
  each going to the antipodal point (the paper's Fig. 2/3). Unicycles live in the plane;
  quadrotors alternate between two altitude layers, ``z = 1`` and ``z = 2`` m, and their goal is
  the point reflection through ``(0, 0, 1.5)`` (so a robot of the lower layer ends up high).
* ``crossing`` -- the Table 2 set-up: one robot from ``(0, 0)`` to ``(3, 0)`` (quadrotor at
  ``z = 1`` m) and one static obstacle of radius ``obstacle_radius`` whose centre mean is
  ``(1.5, 0)`` with isotropic variance ``obstacle_variance``.
* ``random`` -- seeded random starts, goals and ``n_obstacles`` obstacles in the square
  ``[-arena_size, arena_size]^2`` (quadrotors at ``z`` in ``[1, 2]`` m), rejection-sampled so that
  robots start and end at least ``2 robot_radius + 0.2`` m apart, each goal is at least 1 m from
  its start and obstacle means keep ``robot_radius + obstacle_radius + 3 sigma + 0.1`` m from
  every start and goal.

Robots start at rest facing their goal (unicycle heading; quadrotor yaw, level attitude). True
obstacle centres are drawn from their Gaussian at every reset, rejecting draws that overlap a
start, so no episode starts in collision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcc_envs.config import START_CLEARANCE, EnvConfig
from pcc_envs.models import kinematics

_LAYERS = (1.0, 2.0)  # m, quadrotor swap altitudes
_MAX_TRIES = 2000


@dataclass(frozen=True)
class Scenario:
    """Initial conditions of one episode.

    Attributes:
        starts: true initial states ``(n, nx)``.
        goals: goal positions ``(n, d)``.
        obstacle_means: believed obstacle centres ``(m, d)``.
        obstacle_covs: centre covariances ``(m, d, d)``.
        obstacle_radii: radii ``(m,)``.
    """

    starts: np.ndarray
    goals: np.ndarray
    obstacle_means: np.ndarray
    obstacle_covs: np.ndarray
    obstacle_radii: np.ndarray


def make_scenario(config: EnvConfig, rng: np.random.Generator) -> Scenario:
    """The scenario named by ``config.scenario`` (``rng`` is used by ``random`` only)."""
    geometry = kinematics(config.model)
    d = geometry.position_dim
    if config.scenario == "swap":
        starts, goals, obstacles = *_swap(config, d), np.zeros((0, d))
    elif config.scenario == "crossing":
        starts, goals, obstacles = (_line(x, d) for x in ([0.0, 0.0], [3.0, 0.0], [1.5, 0.0]))
    else:
        starts, goals, obstacles = _random(config, d, rng)
    m = len(obstacles)
    return Scenario(
        starts=geometry.initial_states(starts, goals),
        goals=goals,
        obstacle_means=obstacles,
        obstacle_covs=np.broadcast_to(config.obstacle_variance * np.eye(d), (m, d, d)).copy(),
        obstacle_radii=np.full(m, config.obstacle_radius),
    )


def swap_radius(config: EnvConfig) -> float:
    """The swap circle radius (m): the configured one or ``max(2, config.swap_spacing())``."""
    if config.swap_radius is None:
        return float(max(2.0, config.swap_spacing()))
    return float(config.swap_radius)


def sample_obstacle_truth(
    scenario: Scenario, robot_radius: float, rng: np.random.Generator
) -> np.ndarray:
    """True obstacle centres ``(m, d)`` from ``N(mean, cov)``, none overlapping a start."""
    m, d = scenario.obstacle_means.shape
    chol = np.linalg.cholesky(scenario.obstacle_covs + 1e-15 * np.eye(d))
    starts = scenario.starts[:, :d]
    truth = scenario.obstacle_means.copy()
    for j in range(m):
        for _ in range(_MAX_TRIES):
            truth[j] = scenario.obstacle_means[j] + chol[j] @ rng.standard_normal(d)
            gap = np.linalg.norm(starts - truth[j], axis=1) - robot_radius
            if np.all(gap > scenario.obstacle_radii[j]):
                break
        else:
            raise ValueError("obstacle_variance: obstacle centres keep overlapping the starts")
    return truth


def obstacle_keep_out(robot_radius: float, obstacle_radius: float,
                      obstacle_variance: float | np.ndarray) -> float | np.ndarray:
    """How far (m) ``random`` keeps starts and goals from an obstacle centre whose position has
    ``obstacle_variance`` (m^2, per axis): both radii, three standard deviations and 0.1 m."""
    return robot_radius + obstacle_radius + 3.0 * np.sqrt(obstacle_variance) + 0.1


def _line(point: list[float], d: int) -> np.ndarray:
    """One point ``(1, d)`` on the line ``y = 0`` (quadrotors at ``z = 1`` m)."""
    return np.array([point + [1.0] * (d - 2)])


def _swap(config: EnvConfig, d: int) -> tuple[np.ndarray, np.ndarray]:
    n = config.n_agents
    angles = 2 * np.pi * np.arange(n) / n
    circle = swap_radius(config) * np.column_stack([np.cos(angles), np.sin(angles)])
    if d == 2:
        return circle, -circle
    z = np.array(_LAYERS)[np.arange(n) % 2]
    return np.column_stack([circle, z]), np.column_stack([-circle, sum(_LAYERS) - z])


def _random(
    config: EnvConfig, d: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    low = np.array([-config.arena_size] * 2 + [_LAYERS[0]] * (d - 2))
    high = np.array([config.arena_size] * 2 + [_LAYERS[1]] * (d - 2))
    separation = 2 * config.robot_radius + START_CLEARANCE
    keep_out = obstacle_keep_out(config.robot_radius, config.obstacle_radius,
                                 config.obstacle_variance)
    starts, goals, obstacles = [], [], []
    for _ in range(config.n_agents):
        start = _draw(rng, low, high, [(starts, separation)])
        goal = _draw(rng, low, high, [(goals, separation), ([start], 1.0)])
        starts.append(start)
        goals.append(goal)
    for _ in range(config.n_obstacles):
        obstacles.append(
            _draw(
                rng,
                low,
                high,
                [(starts + goals, keep_out), (obstacles, 2 * config.obstacle_radius)],
            )
        )
    return np.array(starts), np.array(goals), np.array(obstacles).reshape(-1, d)


def _draw(
    rng: np.random.Generator,
    low: np.ndarray,
    high: np.ndarray,
    keep_away: list[tuple[list[np.ndarray], float]],
) -> np.ndarray:
    """A uniform point in ``[low, high]`` farther than each distance from each point set."""
    for _ in range(_MAX_TRIES):
        point = rng.uniform(low, high)
        if all(
            not points or np.min(np.linalg.norm(np.asarray(points) - point, axis=1)) > distance
            for points, distance in keep_away
        ):
            return point
    raise ValueError(
        "arena_size: the random scenario found no feasible start/goal/obstacle layout; "
        "enlarge arena_size or reduce n_agents / n_obstacles"
    )
