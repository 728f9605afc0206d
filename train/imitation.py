"""Imitation of the MPC-only expert before PPO: DAgger data collection and behaviour cloning.

PPO alone learns to drive to the goal but not to give way (see ``docs/training.md``). The
chance-constrained MPC tracking the goal itself (:class:`agents.mpc_only.MPCOnly`) avoids
collisions far better, but costs a few ms per robot-step. ``pcc train`` with
``imitation_episodes > 0`` therefore starts PPO from a clone of it:

1. **Collection.** :func:`collect` runs seeded episodes of the training env (shaping included;
   its variants in turn, :attr:`train.config.TrainConfig.env_variants`)
   in which the expert labels every live robot at every step with the action it would take.
   Round 0 executes the expert's actions; DAgger round ``r >= 1`` executes the current
   clone's deterministic action instead with probability ``1 - beta ** r`` per robot-step, so
   the data covers the states the clone itself reaches (Ross et al., 2011). The expert plans
   every robot and publishes the plans, as in MPC-only, whichever action is executed.
2. **Cloning.** :func:`behaviour_clone` fits the actor's Gaussian mean to the expert actions
   (mean squared error, in ``[-1, 1]`` action units) on all data collected so far, and the
   critic to the discounted Monte-Carlo returns of the collected episodes (the training
   reward, ``gamma`` of the PPO configuration), so PPO's first advantages are not noise.
3. **Fine-tuning.** PPO then trains from the cloned network. With ``bc_coef > 0``
   :class:`train.masked_ppo.MaskedPPO` keeps a behaviour-cloning term on the demonstrations in
   its loss (see there), so the first noisy policy-gradient updates do not erase the clone.

Every round's clone is fitted afresh from the network's initial weights on the aggregate, as
in DAgger, which trains a new policy on all data of every round: continuing from the previous
round's clone gives the first round's states many more passes than the last round's and
fits the aggregate's earliest, expert-driven states best (``docs/training.md`` compares the two).

Everything is seeded: episode ``i`` of round ``r`` is reset with
``imitation_seed(seed, r, i)`` (far from evaluation's seeds 1000..) and flips its DAgger coins
with a ``numpy`` generator seeded ``[seed, r, i]``; the minibatch order comes from one seeded
with ``seed``. Collection runs episodes side by side (:func:`collect`'s ``together``), with
the data of one episode at a time.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

from agents.episode import LOCKSTEP_EPISODES, EpisodeJob, run_episodes_together
from agents.policy import act_together
from experiments.parallel import Executor

_SEED_BASE = 10_000_000


def imitation_seed(seed: int, round_index: int, episode: int) -> int:
    """Reset seed of demonstration episode ``episode`` of DAgger round ``round_index``."""
    return _SEED_BASE + 100_000 * seed + 10_000 * round_index + episode


@dataclass
class Demonstrations:
    """Expert-labelled robot-steps.

    Attributes:
        observations: ``(n, obs_dim)`` float32, the robot's observation.
        actions: ``(n, act_dim)`` float32, the expert's action there (clipped to ``[-1, 1]``).
        returns: ``(n,)`` float32, discounted return of the executed episode from that step.
        stats: per-round collection figures (steps, episodes, goal rate, wall time).
    """

    observations: np.ndarray
    actions: np.ndarray
    returns: np.ndarray
    stats: list[dict[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.observations)

    def extend(self, other: Demonstrations) -> Demonstrations:
        return Demonstrations(np.concatenate([self.observations, other.observations]),
                              np.concatenate([self.actions, other.actions]),
                              np.concatenate([self.returns, other.returns]),
                              [*self.stats, *other.stats])


Actor = Callable[[np.ndarray], np.ndarray]
"""Deterministic learner: observations ``(n, obs_dim)`` -> actions ``(n, act_dim)``."""


class _DAggerDriver:
    """The executed policy of one collection episode: the expert's clipped labels, each
    replaced by the learner's action with probability ``learner_probability`` (module
    docstring), the coin flipped with the episode's own ``rng``."""

    def __init__(self, expert: Any, learner: Actor | None, learner_probability: float,
                 rng: np.random.Generator) -> None:
        self.expert, self.learner, self.probability, self.rng = (
            expert, learner, learner_probability, rng)
        self.observations: dict[str, np.ndarray] = {}
        self.labels: dict[str, np.ndarray] = {}

    def reset(self, seed: int | None = None) -> None:
        self.expert.reset(seed=seed)

    def act(self, observations: dict[str, np.ndarray], env: Any) -> dict[str, np.ndarray]:
        return _DAggerDriver.act_together([self], [observations], [env])[0]

    @staticmethod
    def act_together(drivers: Sequence[_DAggerDriver],
                     observations: Sequence[dict[str, np.ndarray]],
                     envs: Sequence[Any]) -> list[dict[str, np.ndarray]]:
        """``act`` of the drivers of episodes run side by side: the experts label through
        :func:`agents.policy.act_together` (MPC-only experts plan the robots of all episodes
        together), then each episode's coins and learner, as alone."""
        live = [list(env.agents) for env in envs]  # observations also hold robots just done
        for driver, obs, agents in zip(drivers, observations, live, strict=True):
            driver.observations = {a: obs[a] for a in agents}
        labels = act_together([d.expert for d in drivers], [d.observations for d in drivers],
                              envs)
        return [driver._executed(agents, own)
                for driver, agents, own in zip(drivers, live, labels, strict=True)]

    def _executed(self, agents: list[str], labels: dict[str, Any]) -> dict[str, np.ndarray]:
        self.labels = {a: np.clip(np.asarray(labels[a], dtype=np.float32), -1.0, 1.0)
                       for a in agents}
        executed = dict(self.labels)
        if self.learner is not None and self.probability > 0:
            batch = np.stack([np.asarray(self.observations[a], dtype=np.float32)
                              for a in agents])
            own = self.learner(batch)
            for k, agent in enumerate(agents):
                if self.rng.random() < self.probability:
                    executed[agent] = np.clip(own[k], -1.0, 1.0).astype(np.float32)
        return executed


class _Trajectories:
    """One collection episode's observer: every live robot's (observation, label, reward)."""

    def __init__(self, driver: _DAggerDriver) -> None:
        self.driver = driver
        self.steps: dict[str, list[tuple[np.ndarray, np.ndarray, float]]] = {}
        self.agent_episodes = self.goals = 0

    def __call__(self, env: Any, _next: Any, _actions: Any, rewards: Any, infos: Any) -> None:
        for agent, obs in self.driver.observations.items():
            self.steps.setdefault(agent, []).append(
                (np.asarray(obs, dtype=np.float32), self.driver.labels[agent],
                 float(rewards[agent])))
            if agent not in env.agents:
                self.agent_episodes += 1
                self.goals += bool(infos[agent].get("goal_reached"))


class _Labelled(NamedTuple):
    """One collection episode's rows (robot by robot) and outcome counts."""

    observations: np.ndarray
    actions: np.ndarray
    returns: np.ndarray
    agent_episodes: int
    goals: int


Source = Callable[[], tuple[Any, Any]]
"""Makes an ``(env, expert)`` pair: a ``pcc_envs`` ParallelEnv (or wrapper) and the
:class:`agents.policy.Policy` that labels its robot-steps (it gets the env for ``act``).
:func:`collect` makes one pair per episode it runs at a time and closes their envs (on a Ray
worker, the source and the learner are pickled there)."""


@dataclass(frozen=True)
class _Round:
    """The episodes of one collection round, as :meth:`experiments.parallel.Executor.map`
    runs them: a list of episode indices at a time, side by side."""

    sources: Sequence[Source]
    seed: int
    round_index: int
    learner: Actor | None
    learner_probability: float
    gamma: float

    def __call__(self, episodes: list[int]) -> list[_Labelled]:
        pairs: list[tuple[Any, Any]] = []  # (env, expert) of every episode
        try:
            for episode in episodes:
                pairs.append(self.sources[episode % len(self.sources)]())
            drivers = [_DAggerDriver(expert, self.learner, self.learner_probability,
                                     np.random.default_rng([self.seed, self.round_index, i]))
                       for (_, expert), i in zip(pairs, episodes, strict=True)]
            labelled = [_Trajectories(driver) for driver in drivers]
            run_episodes_together(
                [EpisodeJob(None, imitation_seed(self.seed, self.round_index, i), observer)
                 for i, observer in zip(episodes, labelled, strict=True)],
                envs=[env for env, _ in pairs], policies=drivers)
        finally:
            for env, _ in pairs:
                env.close()
        return [self._rows(trajectories) for trajectories in labelled]

    def one(self, episode: int) -> _Labelled:
        """One episode alone (``Executor.map`` without lists)."""
        return self([episode])[0]

    def _rows(self, trajectories: _Trajectories) -> _Labelled:
        steps = [step for robot in trajectories.steps.values() for step in robot]
        returns = [r for robot in trajectories.steps.values()
                   for r in _discounted([step[2] for step in robot], self.gamma)]
        return _Labelled(np.array([s[0] for s in steps], dtype=np.float32).reshape(len(steps), -1),
                         np.array([s[1] for s in steps], dtype=np.float32).reshape(len(steps), -1),
                         np.array(returns, dtype=np.float32), trajectories.agent_episodes,
                         trajectories.goals)


def collect(sources: Sequence[Source], episodes: int, seed: int, round_index: int = 0,
            learner: Actor | None = None, learner_probability: float = 0.0,
            gamma: float = 0.99, together: int = LOCKSTEP_EPISODES,
            executor: Executor | None = None) -> Demonstrations:
    """Expert labels of every live robot-step of ``episodes`` seeded episodes.

    Args:
        sources: episode ``i`` runs on a pair made by ``sources[i % len(sources)]`` (one
            source per env variant, :attr:`train.config.TrainConfig.env_variants`).
        episodes, seed, round_index: episode ``i`` is reset with
            ``imitation_seed(seed, round_index, i)`` and flips its DAgger coins with a
            generator seeded ``[seed, round_index, i]``.
        learner: the current clone, or ``None`` (execute the expert).
        learner_probability: chance per robot-step that the learner's action is executed.
        gamma: discount of the recorded returns.
        together: episodes run side by side (:func:`agents.episode.run_episodes_together`;
            MPC-only experts then plan the robots of all of them in one call per step).
        executor: where the episodes run (:class:`experiments.parallel.Executor`: Ray
            workers; default in this process). The data is the same for every ``together``
            and executor: each episode's own rows, in episode order. Episodes whose Ray task
            was lost are left out and counted in the round's ``lost_episodes``.
    """
    if not sources:
        raise ValueError("sources: need at least one (env, expert) source")
    if isinstance(together, bool) or not isinstance(together, int) or together < 1:
        raise ValueError(f"together: must be a positive integer, got {together!r}")
    start = time.perf_counter()
    executor = executor if executor is not None else Executor(progress=False)
    labelling = _Round(tuple(sources), seed, round_index, learner, learner_probability, gamma)
    mapped = executor.map(labelling if together > 1 else labelling.one, range(episodes),
                          desc=f"pcc train: DAgger round {round_index}", chunk=together)
    rows: list[_Labelled] = mapped.results
    observations = [r.observations for r in rows]
    samples = sum(len(o) for o in observations)
    agent_episodes = sum(r.agent_episodes for r in rows)
    stats = {"round": round_index, "episodes": episodes, "lost_episodes": len(mapped.lost),
             "samples": samples, "learner_probability": learner_probability,
             "goal_rate": sum(r.goals for r in rows) / max(agent_episodes, 1),
             "wall_time_s": time.perf_counter() - start}
    if not rows:
        raise ValueError(f"workers: every episode of DAgger round {round_index} was lost (the "
                         "workers running them died)")
    return Demonstrations(np.concatenate(observations), np.concatenate([r.actions for r in rows]),
                          np.concatenate([r.returns for r in rows]), [stats])


def _discounted(rewards: list[float], gamma: float) -> list[float]:
    """The discounted return from every step of one robot's episode."""
    ret, backwards = 0.0, []
    for reward in reversed(rewards):
        ret = reward + gamma * ret
        backwards.append(ret)
    return backwards[::-1]


def behaviour_clone(policy: Any, data: Demonstrations, epochs: int, batch_size: int,
                    learning_rate: float, seed: int, value: bool = True) -> list[float]:
    """Fit an SB3 ``ActorCriticPolicy``'s action mean to ``data.actions`` (and its value to
    ``data.returns`` when ``value``); returns the actor's mean squared error after each epoch.

    Only the actor (``mlp_extractor.policy_net``, ``action_net``) and, with ``value``, the
    critic (``mlp_extractor.value_net``, ``value_net``) are trained, each with its own Adam;
    the Gaussian's ``log_std`` is left alone.
    """
    rng = np.random.default_rng(seed)
    x = torch.as_tensor(data.observations)
    y = torch.as_tensor(data.actions)
    g = torch.as_tensor(data.returns).unsqueeze(1)
    actor = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
    critic = [*policy.mlp_extractor.value_net.parameters(), *policy.value_net.parameters()]
    actor_opt = torch.optim.Adam(actor, lr=learning_rate)
    critic_opt = torch.optim.Adam(critic, lr=learning_rate)
    policy.set_training_mode(True)
    history = []
    for _ in range(epochs):
        order = torch.as_tensor(rng.permutation(len(x)))
        total = 0.0
        for start in range(0, len(x), batch_size):
            idx = order[start:start + batch_size]
            features = policy.extract_features(x[idx])
            pi_latent, vf_latent = policy.mlp_extractor(features)
            loss = torch.mean((policy.action_net(pi_latent) - y[idx]) ** 2)
            actor_opt.zero_grad()
            loss.backward(retain_graph=value)
            actor_opt.step()
            total += loss.item() * len(idx)
            if value:
                value_loss = torch.mean((policy.value_net(vf_latent) - g[idx]) ** 2)
                critic_opt.zero_grad()
                value_loss.backward()
                critic_opt.step()
        history.append(total / len(x))
    policy.set_training_mode(False)
    return history


def action_error(policy: Any, data: Demonstrations) -> float:
    """Mean squared error of the deterministic (clipped) action against the expert's."""
    with torch.no_grad():
        mean = policy.get_distribution(torch.as_tensor(data.observations)).distribution.mean
    return float(np.mean((np.clip(mean.numpy(), -1, 1) - data.actions) ** 2))


def deterministic_actor(policy: Any) -> Actor:
    """The policy's clipped Gaussian mean as a numpy function (the DAgger learner)."""

    def act(observations: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            mean = policy.get_distribution(torch.as_tensor(observations)).distribution.mean
        return np.clip(mean.numpy(), -1.0, 1.0)

    return act


def imitate(policy: Any, sources: Sequence[Source], rounds: int, episodes: int, beta: float,
            epochs: int, batch_size: int, learning_rate: float, gamma: float,
            seed: int, progress: bool = False, executor: Executor | None = None
            ) -> tuple[Demonstrations, dict[str, Any]]:
    """``rounds`` DAgger rounds (collection from ``sources``, :func:`collect`, then cloning;
    module docstring) into ``policy``; each round's clone starts from ``policy``'s weights at
    the call. The episodes run on ``executor`` (default: in this process, with a tqdm bar per
    round on stderr when ``progress``).

    Returns all demonstrations and a JSON-ready record: per round the collection figures,
    the cloning loss after the first and last epoch, and the wall time.
    """
    executor = executor if executor is not None else Executor(progress=progress)
    data: Demonstrations | None = None
    record: dict[str, Any] = {"rounds": []}
    initial = copy.deepcopy(policy.state_dict())
    start = time.perf_counter()
    for r in range(rounds):
        learner = deterministic_actor(policy) if r > 0 else None
        new = collect(sources, episodes, seed, r, learner,
                      1.0 - beta ** r if r > 0 else 0.0, gamma, executor=executor)
        data = new if data is None else data.extend(new)
        policy.load_state_dict(initial)
        losses = behaviour_clone(policy, data, epochs, batch_size, learning_rate,
                                 seed=seed * 1000 + r)
        record["rounds"].append({**new.stats[0], "total_samples": len(data),
                                 "bc_loss_first_epoch": losses[0],
                                 "bc_loss_last_epoch": losses[-1]})
    assert data is not None
    record["samples"] = len(data)
    record["wall_time_s"] = time.perf_counter() - start
    return data, record
