"""The one episode loop every experiment uses, and the metrics it measures.

An :class:`ExperimentSpec` names an environment (model, robots, scenario, noise, episode length)
and who drives the robots (``mode``):

* ``"filter"`` -- the library's use: a goal-seeking nominal controller
  (:class:`agents.goal_seeking.GoalSeeking`, aim point ``keep_right`` m to the right) whose every
  action passes through :class:`safety_filter.wrappers.SafetyFilterWrapper`;
* ``"mpc-only"`` -- the paper's set-up: every robot runs the chance-constrained MPC towards its
  goal itself (:class:`agents.mpc_only.MPCOnly`);
* ``"nominal"`` -- the goal-seeking controller unfiltered (the baseline the filter fixes).

Episode ``i`` of :func:`run` is reset with ``seed + i``. Metrics per episode (ground truth
unless said otherwise; metres, seconds):

* ``success`` -- every robot reached its goal and none collided (true spheres overlapping);
  ``collisions`` -- robots that collided;
* ``min_separation`` -- least true surface gap between two robots, or a robot and an obstacle
  (centre distance minus both radii; < 0 is a collision); ``min_distance`` -- least true
  centre distance (Table 2's ``d``);
* ``path_length`` / ``duration`` per robot -- length of its true trail and time until it was
  done (goal, collision or the step limit; Table 2's ``l`` and ``T``); ``straight_distance``
  and ``final_distance`` -- true distance from its goal at the start and at the end (below
  ``goal_tolerance`` = 0.1 m if it reached it);
* ``mpc_ms`` -- wall time of each MPC solve (``SolveInfo.solve_time``: QP data and QP) per
  robot-step, in milliseconds; ``mpc_cpu_ms`` -- its process CPU time (``solve_cpu_time``,
  insensitive to other processes on a shared machine); ``total_ms`` -- the whole filter call
  (covariance propagation and constraint coefficients too); ``fallbacks`` -- robot-steps that
  used the fallback action;
* with ``risk_samples > 0``, the *per-step collision probability under the beliefs*: for every
  recorded step and every pair (robot-robot, robot-obstacle), ``P(spheres overlap)`` for the
  robots' EKF position beliefs, estimated by Monte Carlo with ``risk_samples`` draws
  (:func:`belief_collision_probability`). That is the quantity the chance constraint promises
  to keep below ``epsilon`` (per neighbour and step), so its peak over an encounter is the
  empirical check of a constraint method.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from experiments import RISK_SAMPLES
from pcc_envs.history import EpisodeHistory

MODES = ("filter", "mpc-only", "nominal")
_FAR_SIGMAS = 6.0  # pairs farther than this many std devs outside contact get probability 0


@dataclass(frozen=True)
class ExperimentSpec:
    """What one experiment runs (see the module docstring).

    Attributes:
        model: ``"unicycle"`` or ``"quadrotor"``.
        n_agents: robots (the ``crossing`` scenario has exactly 1).
        scenario: ``"swap"``, ``"crossing"`` or ``"random"`` (:mod:`pcc_envs.scenarios`).
        mode: one of :data:`MODES`.
        epsilon: collision-probability bound per neighbour and planned step.
        method: constraint method (``safety_filter.constraints.CONSTRAINT_METHODS``).
        horizon: MPC steps (``None``: the filter's default, unicycle 10, quadrotor 20).
        max_steps: episode length limit (steps of ``dt`` = 0.1 s).
        noise_scale: factor on the measurement covariance (Table 2: 1, 4, 16).
        keep_right: lateral aim offset of the goal-seeking nominal (m), so that robots meeting
            head-on pass on the same side like traffic in a roundabout (``filter`` and
            ``nominal`` modes); unfiltered, the 0.8 m nominal still collides in most swaps
            (``--mode nominal``).
        margin: the filter's soft robustness margin (m, extra clearance asked of every
            collision row; ``None``: the filter's default, also 0.2 m). With 0.03 m, robots
            that brake at the boundary of the safe set in a jam are pushed into each other by
            process noise (the report's margin ablation, ``docs/results.md``).
        risk_samples: Monte Carlo draws per pair-step of the belief collision probability
            (0: not measured).
        env_options: further :class:`pcc_envs.config.EnvConfig` fields.
    """

    model: str = "unicycle"
    n_agents: int = 4
    scenario: str = "swap"
    mode: str = "filter"
    epsilon: float = 0.1
    method: str = "pcc_bound"
    horizon: int | None = None
    max_steps: int = 400
    noise_scale: float = 1.0
    keep_right: float = 0.8
    margin: float | None = 0.2
    risk_samples: int = RISK_SAMPLES
    env_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: unknown value {self.mode!r}; valid: {MODES}")
        if not 0.0 < self.epsilon < 1.0:
            raise ValueError(f"epsilon: must be in (0, 1), got {self.epsilon}")
        if self.risk_samples < 0:
            raise ValueError(f"risk_samples: must be >= 0, got {self.risk_samples}")

    def describe(self) -> dict[str, Any]:
        """The spec as a JSON-serialisable dictionary (filter fields ``None`` when unused)."""
        values = asdict(self)
        values["env_options"] = dict(self.env_options)
        if self.mode == "nominal":
            values.update(epsilon=None, method=None, horizon=None, margin=None)
        return values

    def make_env(self) -> Any:
        """The PettingZoo env, wrapped in the safety filter in ``filter`` mode."""
        import pcc_envs

        env = pcc_envs.parallel_env(
            model=self.model,
            n_agents=self.n_agents,
            scenario=self.scenario,
            max_steps=self.max_steps,
            measurement_noise_scale=self.noise_scale,
            **self.env_options,
        )
        if self.mode == "filter":
            from safety_filter.wrappers import SafetyFilterWrapper

            env = SafetyFilterWrapper(env, **self._filter_options())
        return env

    def make_policy(self) -> Any:
        """The :class:`agents.policy.Policy` that drives the robots."""
        if self.mode == "mpc-only":
            from agents.mpc_only import MPCOnly

            return MPCOnly(**self._filter_options())
        from agents.goal_seeking import GoalSeeking

        return GoalSeeking(keep_right=self.keep_right)

    def _filter_options(self) -> dict[str, Any]:
        options: dict[str, Any] = {"epsilon": self.epsilon, "method": self.method,
                                   "horizon": self.horizon}
        if self.margin is not None:
            options["margin"] = self.margin
        return options


@dataclass
class Episode:
    """Raw record of one episode (``n`` robots)."""

    seed: int
    history: EpisodeHistory
    done_step: np.ndarray  # (n,) step at which each robot was done
    mpc_ms: list[list[float]]  # per robot, per filtered step
    mpc_cpu_ms: list[list[float]]
    total_ms: list[list[float]]
    fallback: np.ndarray  # (steps + 1, n) bool: the action leading to that step was a fallback
    pair_risk: np.ndarray | None  # (steps + 1, pairs) belief collision probability
    pair_names: list[str]

    def certified(self) -> np.ndarray:
        """``(steps + 1, pairs)``: no robot of the pair had fallen back on the step leading
        there, i.e. the chance constraint was in force for the pair."""
        n, m = len(self.history.names), len(self.history.obstacle_radii)
        first, second = pair_members(n, m)
        fell = self.fallback[:, first] | np.where(second >= 0, self.fallback[:, second], False)
        return ~fell

    def metrics(self, epsilon: float | None) -> dict[str, Any]:
        """The per-episode metrics of the module docstring (JSON-serialisable)."""
        h = self.history
        distance, gap = _true_distances(h)
        trail = np.linalg.norm(np.diff(h.true_positions, axis=0), axis=2).sum(axis=0)
        collided, reached = h.collided.astype(bool), h.reached.astype(bool)
        solves = [t for robot in self.mpc_ms for t in robot]
        row: dict[str, Any] = {
            "seed": self.seed,
            "success": bool(reached.all() and not collided.any()),
            "collisions": int(collided.sum()),
            "reached": reached.tolist(),
            "collided": collided.tolist(),
            "steps": int(h.steps),
            "min_separation": float(gap.min()),
            "min_distance": float(distance.min()),
            "path_length": trail.tolist(),
            "straight_distance": np.linalg.norm(h.true_positions[0] - h.goals, axis=1).tolist(),
            "final_distance": np.linalg.norm(h.true_positions[-1] - h.goals, axis=1).tolist(),
            "duration": (self.done_step * h.dt).tolist(),
            "mpc_ms_per_robot": [_mean(t) for t in self.mpc_ms],
            "mpc_ms_mean": _mean(solves),
            "mpc_ms_p95": _p95(solves),
            "mpc_cpu_ms_mean": _mean([t for robot in self.mpc_cpu_ms for t in robot]),
            "total_ms_mean": _mean([t for robot in self.total_ms for t in robot]),
            "fallbacks": int(self.fallback.sum()),
        }
        if self.pair_risk is not None:
            peak = self.pair_risk.max(axis=0)
            certified = np.where(self.certified(), self.pair_risk, 0.0).max(axis=0)
            row["pair_peak_collision_probability"] = dict(
                zip(self.pair_names, peak.tolist(), strict=True)
            )
            row["pair_peak_certified_collision_probability"] = dict(
                zip(self.pair_names, certified.tolist(), strict=True)
            )
            row["step_collision_probability_max"] = float(peak.max(initial=0.0))
            row["certified_step_collision_probability_max"] = float(certified.max(initial=0.0))
            if epsilon is not None:
                row["pairs_above_epsilon"] = int((peak > epsilon).sum())
        return row


@dataclass
class ExperimentResult:
    """Aggregated metrics (``summary``, JSON) and the raw :class:`Episode` records."""

    summary: dict[str, Any]
    episodes: list[Episode]


def run(
    spec: ExperimentSpec,
    runs: int,
    seed: int = 0,
    progress: bool = True,
    label: str | None = None,
) -> ExperimentResult:
    """Run ``runs`` seeded episodes (``seed + i``) of ``spec`` and aggregate their metrics.

    The summary holds the spec, the per-run metrics (``per_run``) and their aggregates:
    ``success_rate``, ``collisions`` (robots that collided, summed over runs),
    ``collision_rate`` (runs with a collision / runs), ``goal_rate`` (robots that reached /
    robot-runs), ``min_separation`` (least over runs) and ``min_separation_mean``,
    ``min_distance_mean``, ``path_length_mean``, ``duration_mean`` (over robots and runs),
    ``mpc_ms_mean`` and ``mpc_ms_p95`` (over every solve; ``mpc_cpu_ms_mean`` and
    ``mpc_cpu_ms_p95`` the same in CPU time), ``mpc_ms_per_robot`` and
    ``mpc_ms_p95_per_robot`` (per robot over all runs), ``fallback_rate`` (per filtered
    robot-step) and, with ``risk_samples``,
    ``step_collision_probability_max`` (largest over runs, pairs and steps),
    ``peak_collision_probability_mean`` (mean over runs and pairs of each pair's peak) and
    ``pairs_above_epsilon_fraction``.
    """
    if runs < 1:
        raise ValueError(f"runs: must be >= 1, got {runs}")
    env = spec.make_env()
    policy = spec.make_policy()
    start = time.perf_counter()
    episodes = []
    try:
        for i in tqdm(range(runs), desc=label or _label(spec), unit="run", disable=not progress,
                      dynamic_ncols=True, leave=False):
            episodes.append(run_episode(env, policy, seed + i, spec.risk_samples))
    finally:
        env.close()
    summary = aggregate(spec, [e.metrics(_epsilon(spec)) for e in episodes], episodes)
    summary["wall_time_s"] = time.perf_counter() - start
    return ExperimentResult(summary, episodes)


def run_grid(
    base: ExperimentSpec,
    cells: list[dict[str, Any]],
    runs: int,
    seed: int = 0,
    progress: bool = True,
    desc: str = "grid",
) -> list[dict[str, Any]]:
    """:func:`run` summaries of ``base`` with each cell's fields replaced, in order.

    Every cell runs the same seeds (``seed .. seed + runs - 1``); one progress bar over cells.
    """
    summaries = []
    for changes in tqdm(cells, desc=desc, unit="cell", disable=not progress,
                        dynamic_ncols=True):
        label = " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{v}"
                         for k, v in changes.items())
        summaries.append(run(replace(base, **changes), runs, seed, progress, label).summary)
    return summaries


def run_episode(env: Any, policy: Any, seed: int, risk_samples: int = 0) -> Episode:
    """One episode of ``policy`` in ``env`` from ``reset(seed=seed)`` until every robot is done."""
    observations, _ = env.reset(seed=seed)
    policy.reset(seed=seed)
    agents = list(env.possible_agents)
    index = {a: i for i, a in enumerate(agents)}
    done_step = np.zeros(len(agents), dtype=int)
    mpc_ms: list[list[float]] = [[] for _ in agents]
    mpc_cpu_ms: list[list[float]] = [[] for _ in agents]
    total_ms: list[list[float]] = [[] for _ in agents]
    fallback = [np.zeros(len(agents), dtype=bool)]
    step = 0
    while env.agents:
        actions = policy.act(observations, env)
        observations, _, terminations, truncations, infos = env.step(actions)
        step += 1
        fallback.append(np.zeros(len(agents), dtype=bool))
        for agent, info in infos.items():
            i = index[agent]
            record = _solve_record(info, policy, agent)
            if record is not None:
                mpc_ms[i].append(1e3 * record["solve_time"])
                mpc_cpu_ms[i].append(1e3 * record["solve_cpu_time"])
                total_ms[i].append(1e3 * record["total_time"])
                fallback[-1][i] = bool(record["fallback"])
            if terminations[agent] or truncations[agent]:
                done_step[i] = step
    history = env.unwrapped.history()
    pair_risk, names = None, []
    if risk_samples:
        pair_risk, names = belief_collision_probability(
            history, risk_samples, np.random.default_rng(seed)
        )
    return Episode(seed, history, done_step, mpc_ms, mpc_cpu_ms, total_ms, np.array(fallback),
                   pair_risk, names)


def belief_collision_probability(
    history: EpisodeHistory, samples: int, rng: np.random.Generator
) -> tuple[np.ndarray, list[str]]:
    """Monte Carlo collision probability of every pair's beliefs at every recorded step.

    Pairs are every two robots ``(i, j)``, ``i < j``, and every robot with every obstacle
    (believed centre and covariance of the scenario). For a pair with relative belief
    ``w ~ N(mu, S)`` and combined radius ``r`` the estimate is the fraction of ``samples`` draws
    of ``w`` with ``||w|| <= r`` (:func:`safety_filter.probability.collision_probability`,
    ``method="monte_carlo"``, vectorised over pairs and steps). Pairs with
    ``||mu|| - r >= 6 sqrt(lambda_max(S))`` are set to 0 without sampling: the half-space bound
    ``Phi((r - ||mu||) / sqrt(a^T S a))`` puts their probability below ``1e-9``.

    Returns:
        probabilities ``(steps + 1, pairs)`` and the pair names (``"robot_0-robot_1"``, ...).
    """
    from safety_filter.probability import collision_probability

    n, m = len(history.names), len(history.obstacle_radii)
    first, second = pair_members(n, m)
    robots = second >= 0
    means, covs = history.belief_means, history.belief_covs
    steps = len(means)
    obstacle = np.tile(np.arange(m), n)  # robot-major, as pair_members
    mu_b = np.empty(means[:, first].shape)
    cov_b = np.empty(covs[:, first].shape)
    mu_b[:, robots], cov_b[:, robots] = means[:, second[robots]], covs[:, second[robots]]
    mu_b[:, ~robots] = history.obstacle_means[obstacle]
    cov_b[:, ~robots] = history.obstacle_covs[obstacle]
    mu_a, cov_a = means[:, first], covs[:, first]
    radius_b = np.full(len(first), history.robot_radius)
    radius_b[~robots] = history.obstacle_radii[obstacle]
    names = [f"{history.names[i]}-{history.names[j]}"
             for i, j in zip(first[robots], second[robots], strict=True)]
    names += [f"{history.names[i]}-obstacle_{k}"
              for i, k in zip(first[~robots], obstacle, strict=True)]

    relative = np.linalg.norm(mu_a - mu_b, axis=-1)
    spread = np.sqrt(np.linalg.eigvalsh(cov_a + cov_b)[..., -1])
    near = relative - (history.robot_radius + radius_b) < _FAR_SIGMAS * spread
    probability = np.zeros((steps, len(first)))
    if near.any():
        probability[near] = collision_probability(
            mu_a[near], cov_a[near], mu_b[near], cov_b[near], history.robot_radius,
            np.broadcast_to(radius_b, relative.shape)[near], method="monte_carlo",
            n_samples=samples, rng=rng,
        )
    return probability, names


def pair_members(n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The pairs of :func:`belief_collision_probability`: first robot ``(P,)`` and second robot
    ``(P,)`` (``-1`` for an obstacle); robot pairs ``i < j`` first, then every robot with every
    obstacle (robot-major)."""
    first, second = np.triu_indices(n, k=1)
    return (np.concatenate([first, np.repeat(np.arange(n), m)]),
            np.concatenate([second, np.full(n * m, -1)]))


def aggregate(
    spec: ExperimentSpec, rows: list[dict[str, Any]], episodes: list[Episode]
) -> dict[str, Any]:
    """The aggregates documented in :func:`run`, plus ``spec`` and ``per_run``."""
    n = spec.n_agents
    solves = [t for e in episodes for robot in e.mpc_ms for t in robot]
    cpu = [t for e in episodes for robot in e.mpc_cpu_ms for t in robot]
    per_robot = [[t for e in episodes for t in e.mpc_ms[i]] for i in range(n)]
    filtered_steps = len(solves)
    summary: dict[str, Any] = {
        "spec": spec.describe(),
        "runs": len(rows),
        "success_rate": _mean([r["success"] for r in rows]),
        "collisions": int(sum(r["collisions"] for r in rows)),
        "collision_rate": _mean([r["collisions"] > 0 for r in rows]),
        "goal_rate": _mean([g for r in rows for g in r["reached"]]),
        "min_separation": float(min(r["min_separation"] for r in rows)),
        "min_separation_mean": _mean([r["min_separation"] for r in rows]),
        "min_distance_mean": _mean([r["min_distance"] for r in rows]),
        "path_length_mean": _mean([x for r in rows for x in r["path_length"]]),
        "duration_mean": _mean([x for r in rows for x in r["duration"]]),
        "mpc_ms_mean": _mean(solves),
        "mpc_ms_p95": _p95(solves),
        "mpc_cpu_ms_mean": _mean(cpu),
        "mpc_cpu_ms_p95": _p95(cpu),
        "mpc_ms_per_robot": [_mean(t) for t in per_robot],
        "mpc_ms_p95_per_robot": [_p95(t) for t in per_robot],
        "total_ms_mean": _mean([t for e in episodes for robot in e.total_ms for t in robot]),
        "fallback_rate": (sum(r["fallbacks"] for r in rows) / filtered_steps
                          if filtered_steps else None),
    }
    if spec.risk_samples:
        peaks = [p for r in rows for p in r["pair_peak_collision_probability"].values()]
        certified = [p for r in rows
                     for p in r["pair_peak_certified_collision_probability"].values()]
        summary["step_collision_probability_max"] = float(max(peaks, default=0.0))
        summary["peak_collision_probability_mean"] = _mean(peaks)
        summary["certified_step_collision_probability_max"] = float(max(certified, default=0.0))
        summary["certified_peak_collision_probability_mean"] = _mean(certified)
        epsilon = _epsilon(spec)
        if epsilon is not None:
            summary["pairs_above_epsilon_fraction"] = _mean([p > epsilon for p in peaks])
    summary["per_run"] = rows
    return summary


def _solve_record(info: Mapping[str, Any], policy: Any, agent: str) -> dict[str, Any] | None:
    """Solve wall and CPU time, total time (s) and fallback flag of this robot-step, if it was
    solved.

    Filter mode: the wrapper's ``info["filter"]``; MPC-only: the policy's last solve report.
    """
    entry = info.get("filter")
    if entry is None:
        last = getattr(policy, "last_infos", None)
        solve = None if last is None else last.get(agent)
        if solve is None:
            return None
        entry = {"solve_time": solve.solve_time, "solve_cpu_time": solve.solve_cpu_time,
                 "total_time": solve.total_time, "fallback": solve.fallback}
    return entry


def _true_distances(history: EpisodeHistory) -> tuple[np.ndarray, np.ndarray]:
    """True centre distances and surface gaps ``(steps + 1, pairs)`` of all robot-robot and
    robot-obstacle pairs (``inf`` columns if there are none)."""
    true = history.true_positions
    n = true.shape[1]
    first, second = np.triu_indices(n, k=1)
    centre = [np.linalg.norm(true[:, first] - true[:, second], axis=-1)]
    radii = [np.full(len(first), 2 * history.robot_radius)]
    if len(history.obstacle_radii):
        centre.append(np.linalg.norm(
            true[:, :, None] - history.obstacle_true[None, None], axis=-1).reshape(len(true), -1))
        radii.append(np.tile(history.robot_radius + history.obstacle_radii, n))
    distance = np.concatenate(centre, axis=1)
    if distance.shape[1] == 0:
        distance = np.full((len(true), 1), np.inf)
        return distance, distance
    return distance, distance - np.concatenate(radii)


def _epsilon(spec: ExperimentSpec) -> float | None:
    return None if spec.mode == "nominal" else spec.epsilon


def _label(spec: ExperimentSpec) -> str:
    what = "nominal" if spec.mode == "nominal" else f"{spec.method} eps={spec.epsilon:g}"
    return f"{spec.scenario} {spec.model} x{spec.n_agents} {what}"


def _mean(values: list[Any]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _p95(values: list[float]) -> float | None:
    return float(np.percentile(values, 95)) if len(values) else None
