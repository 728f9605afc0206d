"""A stable-baselines3 ``VecEnv`` over copies of a PettingZoo ``ParallelEnv`` (parameter sharing).

Every agent of every env copy is one VecEnv index ("slot"): copy ``k``'s agent ``i`` (in
``possible_agents`` order) is index ``k * n_agents + i``, so one shared policy acts for all
robots. All agents must share one observation and one action space.

Dead slots
    PettingZoo removes an agent from ``env.agents`` once it terminates or truncates, while the
    others keep going. The slot of such an agent is *padded* until every agent of its copy is
    done: it returns a zero observation, zero reward, ``done=False`` and ``info["padded"] =
    True``, and the action SB3 sends for it is ignored. When the copy's last agent is done the
    copy is reset automatically (unseeded: its RNG continues) and every slot of the copy reports
    ``done=True`` on that step — a padded slot too, so that SB3 sees an episode start for the
    next observation.
    Padded transitions are not experience. :class:`train.masked_ppo.MaskedPPO` drops them from
    training using :attr:`ParallelVecEnv.acting_mask`; plain SB3 algorithms would train on them
    as an absorbing zero-reward state (SuperSuit's "black death" convention).

Episode ends
    An agent's last real step reports ``done=True`` with ``info["terminal_observation"]`` (its
    final observation), ``info["TimeLimit.truncated"]`` (True when the episode was truncated
    and not terminated, so SB3 bootstraps the value), and ``info["episode"] = {"r", "l", "t"}``
    (return, length, wall time — the keys of SB3's ``Monitor``). With ``success_key`` set, the
    agent's info entry of that name is also copied to ``info["is_success"]`` (SB3 logs it as
    ``rollout/success_rate``).

Seeding
    ``seed(s)`` (SB3's semantics: slot ``j`` gets ``s + j``) makes the next ``reset()`` reset
    copy ``k`` with the seed of its first slot, ``s + k * n_agents``; later automatic resets
    are unseeded, so one seed fixes the whole stream of episodes. It also restarts copy
    ``k``'s action-sampling stream of :meth:`ParallelVecEnv.copy_rollouts` from
    ``s + k * n_agents``.

Rollouts
    :meth:`ParallelVecEnv.copy_rollouts` lets every copy run a whole PPO rollout where it lives,
    with a copy of the policy and a sampling stream of its own (:mod:`train.copy_rollout`);
    :class:`train.masked_ppo.MaskedPPO` collects its rollouts that way, so worker processes and
    Ray actors exchange one message per copy per rollout and run the policy themselves.
    In-process copies step in lockstep, in ``step_wait`` and in rollouts alike: their robots'
    safety-filter certifications are one call per step (:mod:`safety_filter.lockstep`), and
    every copy's transitions are those it would collect alone.

Attributes (``get_attr``/``set_attr``/``env_method``/``env_is_wrapped``)
    address the ParallelEnv of a slot's copy; a call for several slots of one copy is made once
    and its result repeated for each of those slots.
"""

from __future__ import annotations

import multiprocessing
import pickle
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Protocol

import numpy as np
from pettingzoo import ParallelEnv
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import (
    CloudpickleWrapper,
    VecEnvIndices,
    VecEnvStepReturn,
)

from safety_filter.lockstep import drive_together
from train.agent_slots import AgentSlots, CopyStep, call_reply, reply_value
from train.copy_rollout import CopyRollout, collect_together

EnvFactory = Callable[[], ParallelEnv]
__all__ = ["AgentSlots", "CopyStep", "EnvCopy", "EnvFactory", "ParallelVecEnv"]


class EnvCopy(Protocol):
    """Where one copy's :class:`AgentSlots` lives: ``request`` starts a call of one of its
    methods, ``result`` waits for that call's value (re-raising its error); calls are served in
    order. Implemented in-process, by worker processes and by Ray actors
    (:mod:`train.ray_vec_env`)."""

    def request(self, method: str, *args: Any) -> None: ...

    def result(self) -> Any: ...

    def close(self) -> None: ...


class _LocalCopy:
    """An in-process :class:`AgentSlots` behind the request/result interface of a worker."""

    def __init__(self, factory: EnvFactory, success_key: str | None) -> None:
        self.slots = AgentSlots(factory(), success_key)
        self._result: Any = None
        self._error: Exception | None = None

    def request(self, method: str, *args: Any) -> None:
        try:
            self._result, self._error = getattr(self.slots, method)(*args), None
        except Exception as error:  # raised by result(), like a worker's
            self._result, self._error = None, error

    def result(self) -> Any:
        if self._error is not None:
            raise self._error
        return self._result

    def close(self) -> None:
        self.slots.close()


def _worker(remote: Any, parent_remote: Any, factory: CloudpickleWrapper,
            success_key: str | None) -> None:
    """Serve ``(method, args)`` requests on one :class:`AgentSlots` until ``close``.

    The worker runs torch with one thread: its forward passes (:meth:`AgentSlots.rollout`) are
    small, and every worker using all cores would oversubscribe them many times over.
    """
    import torch

    torch.set_num_threads(1)
    parent_remote.close()
    slots = AgentSlots(factory.var(), success_key)
    while True:
        method, args = remote.recv()
        # an error is forwarded to the parent, which re-raises it
        remote.send(call_reply("ParallelVecEnv worker", slots, method, *args))
        if method == "close":
            remote.close()
            return


class _RemoteCopy:
    """An :class:`AgentSlots` in a worker process (requests are sent, results awaited)."""

    def __init__(self, factory: EnvFactory, success_key: str | None,
                 context: multiprocessing.context.BaseContext) -> None:
        self._remote, work_remote = context.Pipe()
        self._process = context.Process(
            target=_worker, args=(work_remote, self._remote, CloudpickleWrapper(factory),
                                  success_key), daemon=True)
        self._process.start()
        work_remote.close()

    def request(self, method: str, *args: Any) -> None:
        self._remote.send((method, args))

    def result(self) -> Any:
        return reply_value(self._remote.recv())

    def close(self) -> None:
        self.request("close")
        self.result()
        self._process.join()


class ParallelVecEnv(VecEnv):
    """SB3 ``VecEnv`` with one index per agent of ``len(env_fns)`` ParallelEnv copies.

    Args:
        env_fns: one factory per env copy, each returning a fresh ``ParallelEnv``.
        subprocess: run each copy in its own worker process (worth it when stepping is
            expensive, e.g. with the safety filter; the policy runs in the main process). For
            Ray actors (local cores or a cluster) use :class:`train.ray_vec_env.RayVecEnv`.
        start_method: ``multiprocessing`` start method for the workers (default: ``forkserver``
            where available, else ``spawn``; ``fork`` is unsafe with torch threads).
        success_key: per-agent info entry copied to ``info["is_success"]`` at episode end.

    Attributes:
        acting_mask: bool ``(num_envs,)``, True for the slots whose last transition came from a
            live agent (False for padding); :class:`train.masked_ppo.MaskedPPO` trains on these.
        env_steps: ``ParallelEnv.step`` calls so far, summed over copies.
        agent_steps: real (non-padded) agent transitions so far.
        n_agents: agents (slots) per copy.
    """

    def __init__(self, env_fns: Sequence[EnvFactory], subprocess: bool = False,
                 start_method: str | None = None, success_key: str | None = None) -> None:
        if not env_fns:
            raise ValueError("env_fns: need at least one env factory")
        self._closed = True  # until the copies exist: close() has nothing to close
        self._copies: list[EnvCopy] = self._start_copies(env_fns, success_key, subprocess,
                                                         start_method)
        self._closed = False
        shapes = self._call_all("spaces")
        n_agents, observation_space, action_space = shapes[0]
        if any(shape != shapes[0] for shape in shapes[1:]):
            self.close()
            raise ValueError("env_fns: all env copies must have the same agents and spaces")
        self.n_agents: int = n_agents
        self.acting_mask = np.ones(len(env_fns) * n_agents, dtype=bool)
        self.env_steps = 0
        self.agent_steps = 0
        self._actions: np.ndarray | None = None
        self._sampling_seeds: list[int | None] = [None] * len(env_fns)
        super().__init__(len(env_fns) * n_agents, observation_space, action_space)

    def _start_copies(self, env_fns: Sequence[EnvFactory], success_key: str | None,
                      subprocess: bool, start_method: str | None) -> list[EnvCopy]:
        """One :class:`EnvCopy` per factory, in-process or in worker processes.

        The backend hook: :class:`train.ray_vec_env.RayVecEnv` overrides it with Ray actors.
        """
        if not subprocess:
            return [_LocalCopy(fn, success_key) for fn in env_fns]
        if start_method is None:
            methods = multiprocessing.get_all_start_methods()
            start_method = "forkserver" if "forkserver" in methods else "spawn"
        context = multiprocessing.get_context(start_method)
        return [_RemoteCopy(fn, success_key, context) for fn in env_fns]

    def reset(self) -> np.ndarray:
        """Reset every copy (with the seeds/options set by ``seed``/``set_options``)."""
        n = self.n_agents
        results = self._call_all(
            "reset", per_copy=[(self._seeds[k * n], self._options[k * n])
                               for k in range(len(self._copies))])
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [info for _, infos in results for info in infos]
        self.acting_mask[:] = True
        return np.concatenate([obs for obs, _ in results])

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """SB3's ``seed`` (for the next ``reset``), and the restart of every copy's sampling
        stream at its next :meth:`copy_rollouts` (module docstring, *Seeding*)."""
        seeds = super().seed(seed)
        self._sampling_seeds = [seeds[k * self.n_agents] for k in range(len(self._copies))]
        return seeds

    def copy_rollouts(self, policy: Any, n_steps: int, observations: np.ndarray,
                      gamma: float) -> list[CopyRollout]:
        """Every copy's next ``n_steps`` transitions from ``observations`` (the last ones this
        VecEnv returned), actions sampled from ``policy`` where the copy lives (in-process, in
        its worker process or its Ray actor), in copy order. The copies act with a copy of
        ``policy`` unpickled from one ``pickle.dumps`` of it (one for all in-process copies,
        which step in lockstep: :func:`train.copy_rollout.collect_together`).

        Counts the steps in :attr:`env_steps`/:attr:`agent_steps` and leaves :attr:`acting_mask`
        at the last step's, as that many ``step`` calls would.
        """
        n = self.n_agents
        observations = np.asarray(observations)
        # plain pickle for every backend: the copies act with a copy of the policy
        policy_bytes = pickle.dumps(policy, protocol=pickle.HIGHEST_PROTOCOL)
        per_copy = [observations[k * n:(k + 1) * n] for k in range(len(self._copies))]
        parts = self._rollouts(policy_bytes, n_steps, per_copy, gamma, self._sampling_seeds)
        self._sampling_seeds = [None] * len(self._copies)
        acted = np.concatenate([part.acted for part in parts], axis=1)
        self.acting_mask = acted[-1].copy()
        self.env_steps += n_steps * len(self._copies)
        self.agent_steps += int(acted.sum())
        return parts

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs, *self.action_space.shape)

    def step_wait(self) -> VecEnvStepReturn:
        assert self._actions is not None, "step_async must be called before step_wait"
        n = self.n_agents
        results = self._steps([self._actions[k * n:(k + 1) * n]
                               for k in range(len(self._copies))])
        self._actions = None
        obs, rewards, dones, infos, acted = zip(*results, strict=True)
        self.acting_mask = np.concatenate(acted)
        self.env_steps += len(self._copies)
        self.agent_steps += int(self.acting_mask.sum())
        return (np.concatenate(obs), np.concatenate(rewards), np.concatenate(dones),
                [info for copy_infos in infos for info in copy_infos])

    def close(self) -> None:
        if self._closed:
            return
        for copy in self._copies:
            copy.close()
        self._closed = True

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._per_slot(indices, "get_attr", attr_name)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._per_slot(indices, "set_attr", attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        return self._per_slot(indices, "env_method", method_name, method_args, method_kwargs)

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return self._per_slot(indices, "is_wrapped", wrapper_class)

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One rendered frame per env copy (not per slot)."""
        return self._call_all("render")

    def _rollouts(self, policy: bytes, n_steps: int, observations: list[np.ndarray],
                  gamma: float, seeds: list[int | None]) -> list[CopyRollout]:
        """Every copy's rollout part, in copy order (the backend hook of
        :meth:`copy_rollouts`): in-process copies in lockstep, worker processes each their
        own."""
        local = self._local_slots()
        if local is not None:
            return collect_together(local, pickle.loads(policy), n_steps, observations, gamma,
                                    seeds)
        return self._call_all("rollout", per_copy=[
            (policy, n_steps, observation, gamma, seed)
            for observation, seed in zip(observations, seeds, strict=True)])

    def _steps(self, actions: list[np.ndarray]) -> list[CopyStep]:
        """Every copy's step with its action rows, in copy order (the backend hook of
        ``step_wait``): in-process copies in lockstep."""
        local = self._local_slots()
        if local is not None:
            return drive_together([slots.stepping(a)
                                   for slots, a in zip(local, actions, strict=True)])
        return self._call_all("step", per_copy=[(a,) for a in actions])

    def _local_slots(self) -> list[AgentSlots] | None:
        """Every copy's :class:`AgentSlots` if all of them are in this process, else
        ``None``."""
        if not all(isinstance(copy, _LocalCopy) for copy in self._copies):
            return None
        return [copy.slots for copy in self._copies if isinstance(copy, _LocalCopy)]

    def _call_all(self, method: str, per_copy: Sequence[tuple] | None = None) -> list[Any]:
        """Call ``method`` on every copy (concurrently for workers) and collect the results."""
        for k, copy in enumerate(self._copies):
            copy.request(method, *(per_copy[k] if per_copy is not None else ()))
        return collect_results(self._copies)

    def _per_slot(self, indices: VecEnvIndices, method: str, *args: Any) -> list[Any]:
        slots: Iterable[int] = self._get_indices(indices)
        slot_copies = [slot // self.n_agents for slot in slots]
        distinct = sorted(set(slot_copies))
        for k in distinct:
            self._copies[k].request(method, *args)
        values = dict(zip(distinct, collect_results([self._copies[k] for k in distinct]),
                          strict=True))
        return [values[k] for k in slot_copies]


def collect_results(copies: Sequence[EnvCopy]) -> list[Any]:
    """Every copy's pending result; the first error is raised after all are read (the pipes
    stay in step)."""
    results, first_error = [], None
    for copy in copies:
        try:
            results.append(copy.result())
        except Exception as error:
            first_error = first_error or error
    if first_error is not None:
        raise first_error
    return results
