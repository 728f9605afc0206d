"""The one episode loop: :func:`run_episode` and the per-episode record it returns.

Evaluation, the paper's experiments, the DAgger collection of imitation learning and the MPC
benchmark all run their episodes through :func:`run_episode`. It resets env and policy with the
episode's seed, steps until every robot is done and records, per episode (ground truth unless
said otherwise):

* every robot's outcome (``"goal"``, ``"collided"`` or ``"timeout"``) and the step at which it
  was done; env steps and agent-steps; the env's :class:`pcc_envs.history.EpisodeHistory`;
* per robot-step that ran the chance-constrained MPC (the safety filter inside the env, or an
  MPC-only policy): its solve wall and CPU time and the whole filter call time (ms), and
  whether the fallback action was used;
* per filtered robot-step (the safety filter's ``info["filter"]``): interventions, the
  correction norms and the fallbacks (:func:`filter_readout`);
* with ``spec.risk_samples > 0``, the collision probability under the beliefs of every pair
  at every step (:func:`belief_collision_probability`).

Wall-clock timings are read from ``info["filter_timing"]`` when the wrapper provides it, else
from ``info["filter"]``. An ``observer`` sees every transition (``observer(env, observations,
actions, rewards, infos)``) for records of its own (DAgger labels, solver comparisons).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from agents.run import RunSpec

INTERVENTION_TOLERANCE = 1e-3
"""A filtered step without an ``intervened`` flag counts as an intervention when the correction
``|a_safe - a_nominal|`` exceeds this (normalised action units, the ``[-1, 1]^m`` Box)."""
LOCKSTEP_EPISODES = 4
"""Episodes the experiment maps run side by side per call or Ray task
(:func:`run_episodes_together`, ``experiments.parallel.Executor.map(..., chunk=...)``): the
safety filter then certifies their robots in one call per step."""

_TIMING_KEYS = ("solve_time", "solve_cpu_time", "total_time")
_FAR_SIGMAS = 6.0  # pairs farther than this many std devs outside contact get probability 0

Observer = Callable[[Any, Mapping[str, Any], Mapping[str, Any], Mapping[str, float],
                     Mapping[str, Mapping[str, Any]]], None]


@dataclass(frozen=True)
class FilterReadout:
    """One filtered agent-step: whether the filter changed the action, and by how much."""

    intervened: bool
    correction_norm: float
    fallback: bool


def filter_readout(info: Mapping[str, Any]) -> FilterReadout | None:
    """The filter entry of one agent's info, or ``None`` when the step was not filtered."""
    entry = info.get("filter")
    if entry is None:
        return None
    correction = float(entry.get("correction_norm", 0.0))
    intervened = entry.get("intervened")
    if intervened is None:
        intervened = correction > INTERVENTION_TOLERANCE
    return FilterReadout(bool(intervened), correction, bool(entry.get("fallback", False)))


@dataclass
class EpisodeRecord:
    """What :func:`run_episode` measured (``n`` robots, see the module docstring)."""

    seed: int
    history: Any  # pcc_envs.history.EpisodeHistory
    outcome: dict[str, str]
    done_step: np.ndarray  # (n,) step at which each robot was done
    steps: int
    agent_steps: int
    mpc_ms: list[list[float]]  # per robot, per MPC robot-step
    mpc_cpu_ms: list[list[float]]
    total_ms: list[list[float]]
    fallback: np.ndarray  # (steps + 1, n) bool: the action leading to that step was a fallback
    filtered_agent_steps: int = 0
    interventions: int = 0
    filter_fallbacks: int = 0
    corrections: list[float] = field(default_factory=list)  # per filtered agent-step
    pair_risk: np.ndarray | None = None  # (steps + 1, pairs) belief collision probability
    pair_names: list[str] = field(default_factory=list)
    wall_time_s: float = 0.0  # the episode's wall-clock time
    cpu_time_s: float = 0.0  # the process CPU time it took (insensitive to other processes)

    def certified(self) -> np.ndarray:
        """``(steps + 1, pairs)``: no robot of the pair had fallen back on the step leading
        there, i.e. the chance constraint was in force for the pair."""
        n, m = len(self.history.names), len(self.history.obstacle_radii)
        first, second = pair_members(n, m)
        fell = self.fallback[:, first] | np.where(second >= 0, self.fallback[:, second], False)
        return ~fell


def run_episode(spec: RunSpec | None, seed: int, *, env: Any = None, policy: Any = None,
                observer: Observer | None = None) -> EpisodeRecord:
    """One episode of ``spec`` from ``reset(seed=seed)`` until every robot is done.

    ``env`` and ``policy`` default to fresh ``spec.make_env()`` / ``spec.make_policy()`` (closed
    afterwards); pass them to reuse or replace them (a given env is not closed; ``spec`` may
    then be ``None``, recording no belief risk).
    """
    if spec is None and (env is None or policy is None):
        raise ValueError("run_episode: without a spec, pass both env and policy")
    return _run([EpisodeJob(spec, seed, observer)],
                None if env is None else [env], None if policy is None else [policy])[0]


class EpisodeJob(NamedTuple):
    """One episode of :func:`run_episodes_together`: the run (``None`` with given envs and
    policies), its seed and an observer."""

    spec: RunSpec | None
    seed: int
    observer: Observer | None = None


def run_episodes_together(jobs: Sequence[EpisodeJob], *, envs: Sequence[Any] | None = None,
                          policies: Sequence[Any] | None = None) -> list[EpisodeRecord]:
    """``[run_episode(j.spec, j.seed, env=e, policy=p, observer=j.observer) for ...]``, the
    same records, with the episodes run side by side in lockstep: at every step each episode's
    policy acts (:func:`agents.policy.act_together`), then all envs step together
    (:func:`safety_filter.lockstep.step_together`), so the safety filter certifies the robots
    of all of them in one call per step. A record's wall and CPU time is its share (by
    agent-steps) of the whole run's.

    ``envs`` / ``policies``: one distinct env / policy per job to use instead of the specs'
    fresh ones (given envs are not closed; a job's spec may then be ``None``, as in
    :func:`run_episode`)."""
    for name, given in (("envs", envs), ("policies", policies)):
        if given is not None and len(given) != len(jobs):
            raise ValueError(f"run_episodes_together: {len(jobs)} jobs but {len(given)} {name}")
        if given is not None and len({id(item) for item in given}) != len(given):
            raise ValueError(f"run_episodes_together: {name} must be distinct objects")
    if any(job.spec is None for job in jobs) and (envs is None or policies is None):
        raise ValueError("run_episodes_together: a job without a spec needs given envs and "
                         "policies")
    return _run(jobs, envs, policies)


def _run(jobs: Sequence[EpisodeJob], given_envs: Sequence[Any] | None = None,
         given_policies: Sequence[Any] | None = None) -> list[EpisodeRecord]:
    """The episodes of ``jobs`` in lockstep (given envs are not closed)."""
    from agents.policy import act_together
    from safety_filter.lockstep import step_together

    envs = [job.spec.make_env() for job in jobs] if given_envs is None else list(given_envs)
    try:
        policies = ([job.spec.make_policy() for job in jobs] if given_policies is None
                    else list(given_policies))
        wall, cpu = time.perf_counter(), time.process_time()
        episodes = [_Episode(e, p, job.seed, job.observer)
                    for e, p, job in zip(envs, policies, jobs, strict=True)]
        while running := [e for e in episodes if e.env.agents]:
            actions = act_together([e.policy for e in running],
                                   [e.observations for e in running], [e.env for e in running])
            results = step_together([e.env for e in running], actions)
            for episode, a, result in zip(running, actions, results, strict=True):
                episode.add(a, result)
        records = [e.finish() for e in episodes]
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        if given_envs is None:
            for e in envs:
                e.close()
    total = max(sum(r.agent_steps for r in records), 1)
    for record, job in zip(records, jobs, strict=True):
        share = record.agent_steps / total if len(records) > 1 else 1.0
        record.wall_time_s, record.cpu_time_s = wall * share, cpu * share
        if job.spec is not None and job.spec.risk_samples:
            record.pair_risk, record.pair_names = belief_collision_probability(
                record.history, job.spec.risk_samples, np.random.default_rng(job.seed))
    return records


class _Episode:
    """One episode's env, policy and record, advanced step by step."""

    def __init__(self, env: Any, policy: Any, seed: int, observer: Observer | None) -> None:
        self.env, self.policy, self.observer = env, policy, observer
        self.observations, _ = env.reset(seed=seed)
        policy.reset(seed=seed)
        self.agents = list(env.possible_agents)
        self.index = {a: i for i, a in enumerate(self.agents)}
        n = len(self.agents)
        self.record = EpisodeRecord(seed, None, {}, np.zeros(n, dtype=int), 0, 0,
                                    [[] for _ in range(n)], [[] for _ in range(n)],
                                    [[] for _ in range(n)], np.zeros(0))
        self.fallback = [np.zeros(n, dtype=bool)]

    def add(self, actions: Mapping[str, Any], result: tuple) -> None:
        """Record the step ``env.step(actions)`` returned ``result``."""
        observations, rewards, terminations, truncations, infos = result
        self.observations = observations
        if self.observer is not None:
            self.observer(self.env, observations, actions, rewards, infos)
        record = self.record
        record.steps += 1
        self.fallback.append(np.zeros(len(self.agents), dtype=bool))
        for agent, info in infos.items():
            i = self.index[agent]
            record.agent_steps += 1
            solve = _solve_record(info, self.policy, agent)
            if solve is not None:
                record.mpc_ms[i].append(1e3 * solve["solve_time"])
                record.mpc_cpu_ms[i].append(1e3 * solve["solve_cpu_time"])
                record.total_ms[i].append(1e3 * solve["total_time"])
                self.fallback[-1][i] = bool(solve["fallback"])
            _count_filter(record, filter_readout(info))
            if info.get("collided"):
                record.outcome[agent] = "collided"
            elif info.get("goal_reached"):
                record.outcome[agent] = "goal"
            elif terminations.get(agent) or truncations.get(agent):
                record.outcome.setdefault(agent, "timeout")
            if terminations.get(agent) or truncations.get(agent):
                record.done_step[i] = record.steps

    def finish(self) -> EpisodeRecord:
        self.record.fallback = np.array(self.fallback)
        self.record.history = self.env.unwrapped.history()
        return self.record


def _count_filter(record: EpisodeRecord, readout: FilterReadout | None) -> None:
    if readout is not None:
        record.filtered_agent_steps += 1
        record.interventions += readout.intervened
        record.filter_fallbacks += readout.fallback
        record.corrections.append(readout.correction_norm)


def _solve_record(info: Mapping[str, Any], policy: Any, agent: str) -> dict[str, Any] | None:
    """Solve wall and CPU time, total time (s) and fallback flag of this robot-step, if the MPC
    ran: the safety filter's ``info`` entries, else an MPC-only policy's last solve report."""
    entry = info.get("filter")
    if entry is None:
        last = getattr(policy, "last_infos", None)
        solve = None if last is None else last.get(agent)
        if solve is None:
            return None
        return {"solve_time": solve.solve_time, "solve_cpu_time": solve.solve_cpu_time,
                "total_time": solve.total_time, "fallback": solve.fallback}
    timing = info.get("filter_timing") or entry
    return {**{k: timing[k] for k in _TIMING_KEYS}, "fallback": entry["fallback"]}


def belief_collision_probability(
    history: Any, samples: int, rng: np.random.Generator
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
    probability = np.zeros((len(means), len(first)))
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
