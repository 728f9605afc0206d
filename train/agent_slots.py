"""One PettingZoo ``ParallelEnv`` copy as a fixed array of agent slots (the per-copy logic of
:class:`train.vec_env.ParallelVecEnv`, documented there).

A copy also runs its share of every PPO rollout itself (:meth:`AgentSlots.rollout`,
:mod:`train.copy_rollout`), so the processes that hold copies (worker processes, the Ray actors
of :mod:`train.ray_vec_env`) import torch and stable-baselines3 with this module, when they
start, not during the first rollout.
"""

from __future__ import annotations

import os
import pickle
import socket
import threading
import time
import traceback
from multiprocessing.connection import Listener
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from safety_filter import lockstep
from train import copy_rollout

CopyStep = tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]], np.ndarray]


class AgentSlots:
    """One ParallelEnv copy seen as a fixed array of agent slots (padding and auto-reset).

    This is the per-copy logic of :class:`ParallelVecEnv`; it runs in-process or in a worker.

    Attributes:
        sampling_state: the copy's torch random stream for :meth:`rollout` (``None`` until
            its first rollout).
    """

    sampling_state: Any = None

    def __init__(self, env: ParallelEnv, success_key: str | None = None) -> None:
        self.env = env
        self.success_key = success_key
        self.agents: list[str] = list(env.possible_agents)
        self.observation_space = env.observation_space(self.agents[0])
        self.action_space = env.action_space(self.agents[0])
        for agent in self.agents[1:]:
            if (env.observation_space(agent) != self.observation_space
                    or env.action_space(agent) != self.action_space):
                raise ValueError(f"agent {agent!r} has different spaces from {self.agents[0]!r}; "
                                 "parameter sharing needs identical spaces")
        n = len(self.agents)
        self.alive = np.zeros(n, dtype=bool)
        self._returns = np.zeros(n)
        self._lengths = np.zeros(n, dtype=np.int64)
        self._start_time = time.perf_counter()

    def spaces(self) -> tuple[int, spaces.Space, spaces.Space]:
        """``(n_agents, observation_space, action_space)``."""
        return len(self.agents), self.observation_space, self.action_space

    def reset(self, seed: int | None, options: dict[str, Any]) -> tuple[np.ndarray, list[dict]]:
        """Reset the copy; returns observations ``(n_agents, *obs_shape)`` and reset infos."""
        observations, infos = self.env.reset(seed=seed, options=options or None)
        self.alive[:] = [agent in self.env.agents for agent in self.agents]
        self._returns[:] = 0.0
        self._lengths[:] = 0
        self._start_time = time.perf_counter()
        return self._stack(observations), [dict(infos.get(a, {})) for a in self.agents]

    def step(self, actions: np.ndarray) -> CopyStep:
        """Step the live agents with their rows of ``actions`` ``(n_agents, *action_shape)``.

        Returns ``(observations, rewards, dones, infos, acted)`` per slot; ``acted`` marks the
        slots whose agent was alive, i.e. whose transition is real (not padding).
        """
        return lockstep.run(self.stepping(actions))

    def stepping(self, actions: np.ndarray) -> lockstep.Stepping:
        """:meth:`step` as a generator of the env's certification requests, for
        :func:`safety_filter.lockstep.drive_together` (the copies of one process step
        together, :func:`train.copy_rollout.collect_together`)."""
        acted = self.alive.copy()
        index = {agent: i for i, agent in enumerate(self.agents)}
        observations, rewards, terminations, truncations, infos = yield from lockstep.stepping(
            self.env, {agent: actions[index[agent]] for agent in self.env.agents})
        n = len(self.agents)
        obs = np.zeros((n, *self.observation_space.shape), dtype=self.observation_space.dtype)
        reward = np.zeros(n, dtype=np.float32)
        done = np.zeros(n, dtype=bool)
        slot_infos: list[dict[str, Any]] = [{"padded": True} for _ in range(n)]
        for i in np.flatnonzero(acted):
            agent = self.agents[i]
            info = dict(infos.get(agent, {}))
            reward[i] = rewards[agent]
            self._returns[i] += rewards[agent]
            self._lengths[i] += 1
            terminated = bool(terminations[agent])
            ended = terminated or bool(truncations[agent]) or agent not in self.env.agents
            if ended:
                done[i] = True
                self.alive[i] = False
                info["terminal_observation"] = np.asarray(observations[agent])
                info["TimeLimit.truncated"] = not terminated and bool(truncations[agent])
                info["episode"] = {"r": float(self._returns[i]), "l": int(self._lengths[i]),
                                   "t": round(time.perf_counter() - self._start_time, 6)}
                if self.success_key is not None and self.success_key in info:
                    info["is_success"] = bool(info[self.success_key])
            else:
                obs[i] = observations[agent]
            slot_infos[i] = info
        if not self.env.agents:
            obs, reset_infos = self.reset(seed=None, options={})
            done[:] = True
            for info, reset_info in zip(slot_infos, reset_infos, strict=True):
                info["reset_info"] = reset_info
        return obs, reward, done, slot_infos, acted

    def rollout(self, policy: bytes, n_steps: int, observation: np.ndarray, gamma: float,
                seed: int | None) -> copy_rollout.CopyRollout:
        """``n_steps`` transitions with actions sampled from the pickled SB3 ``policy`` in this
        process (:func:`train.copy_rollout.collect`)."""
        return copy_rollout.collect_together([self], pickle.loads(policy), n_steps, [observation],
                                             gamma, [seed])[0]

    def get_attr(self, name: str) -> Any:
        return getattr(self.env, name)

    def set_attr(self, name: str, value: Any) -> None:
        setattr(self.env, name, value)

    def env_method(self, name: str, args: tuple, kwargs: dict[str, Any]) -> Any:
        return getattr(self.env, name)(*args, **kwargs)

    def is_wrapped(self, wrapper_class: type) -> bool:
        """Whether ``wrapper_class`` occurs in the copy's chain of ``.env`` wrappers."""
        env = self.env
        while env is not None:
            if isinstance(env, wrapper_class):
                return True
            env = getattr(env, "env", None)
        return False

    def render(self) -> Any:
        return self.env.render()

    def close(self) -> None:
        self.env.close()

    def _stack(self, observations: dict[str, np.ndarray]) -> np.ndarray:
        obs = np.zeros((len(self.agents), *self.observation_space.shape),
                       dtype=self.observation_space.dtype)
        for i, agent in enumerate(self.agents):
            if agent in observations:
                obs[i] = observations[agent]
        return obs


class SlotsHost:
    """Several copies' :class:`AgentSlots` in one worker, addressed by copy index: the body of
    a Ray actor of :class:`train.ray_vec_env.RayVecEnv`.

    Calls arrive either as Ray actor calls (:meth:`call_pickled`) or, after :meth:`listen`,
    over one authenticated TCP connection served by a thread of the worker (the ``socket``
    transport of ``RayVecEnv``): requests ``(index, method, args)``, replies ``("ok", value)``
    or ``("error", exception)``, in order, each one pickled message.
    """

    def __init__(self) -> None:
        self._slots: dict[int, AgentSlots] = {}
        self._server: threading.Thread | None = None

    def add(self, index: int, factory: Any, success_key: str | None) -> None:
        """Build copy ``index`` with ``factory()``."""
        self._slots[index] = AgentSlots(factory(), success_key)

    def call(self, index: int | None, method: str, *args: Any) -> Any:
        """``AgentSlots.<method>(*args)`` of copy ``index``; ``index=None``: this host's own
        :meth:`rollouts` or :meth:`steps` (several of its copies in lockstep)."""
        if index is None:
            if method not in ("rollouts", "steps"):
                raise ValueError(f"SlotsHost: no host method {method!r}")
            return getattr(self, method)(*args)
        return getattr(self._slots[index], method)(*args)

    def rollouts(self, indices: list[int], policy: bytes, n_steps: int,
                 observations: list[np.ndarray], gamma: float,
                 seeds: list[int | None]) -> list[copy_rollout.CopyRollout]:
        """:meth:`AgentSlots.rollout` of the copies ``indices``, in lockstep
        (:func:`train.copy_rollout.collect_together`, one copy of the policy for all)."""
        return copy_rollout.collect_together([self._slots[i] for i in indices],
                                             pickle.loads(policy), n_steps, observations, gamma,
                                             seeds)

    def steps(self, indices: list[int], actions: list[np.ndarray]) -> list[CopyStep]:
        """:meth:`AgentSlots.step` of the copies ``indices``, in lockstep."""
        return lockstep.drive_together([self._slots[i].stepping(a)
                                        for i, a in zip(indices, actions, strict=True)])

    def call_pickled(self, index: int, method: str, *args: Any) -> bytes:
        """:meth:`call`, its value pickled here: one bytes object crosses to the caller, which
        is cheaper for Ray than its own serialisation of the many small arrays of an info."""
        return pickle.dumps(self.call(index, method, *args), protocol=pickle.HIGHEST_PROTOCOL)

    def listen(self, authkey: bytes) -> tuple[str, int]:
        """Serve :meth:`call` over TCP for the first client that proves it knows ``authkey``
        (``multiprocessing.connection``'s HMAC challenge); returns ``(host, port)``, the host
        being this node's address as Ray sees it. The connection is served by a daemon thread
        until the client closes it."""
        if self._server is not None:
            raise RuntimeError("listen: already serving a connection")
        listener = Listener(("0.0.0.0", 0), family="AF_INET", authkey=authkey)
        port = listener.address[1]
        self._server = threading.Thread(target=self._serve, args=(listener,), daemon=True,
                                        name="SlotsHost-server")
        self._server.start()
        return _node_address(), port

    def _serve(self, listener: Listener) -> None:
        with listener:
            while True:
                try:
                    connection = listener.accept()
                    break
                except OSError:  # AuthenticationError included: wait for the right client
                    continue
        # small replies go out at once (no Nagle delay waiting for the caller's ACK)
        with socket.socket(fileno=os.dup(connection.fileno())) as sock:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with connection:
            while True:
                try:
                    index, method, args = pickle.loads(connection.recv_bytes())
                except (EOFError, OSError):
                    return
                reply = call_reply("RayVecEnv actor", self, "call", index, method, *args)
                try:
                    connection.send_bytes(_pickled(reply))
                except OSError:
                    return

    def pid(self) -> int:
        return os.getpid()

    def cpu_time(self) -> float:
        """CPU seconds this worker process has used (user + system)."""
        return time.process_time()


def call_reply(where: str, target: Any, method: str, *args: Any) -> tuple[str, Any]:
    """The reply to a served request: ``("ok", target.method(*args))``, or ``("error",
    exception)`` (an unknown method included) with the serving side's traceback in a note
    naming ``where``; :func:`reply_value` re-raises it on the caller's side as its own type."""
    try:
        return "ok", getattr(target, method)(*args)
    except Exception as error:
        error.add_note(f"in {where}:\n{traceback.format_exc()}")
        return "error", error


def reply_value(reply: tuple[str, Any]) -> Any:
    """The value of a :func:`call_reply` reply, or its error raised."""
    status, value = reply
    if status == "error":
        raise value
    return value


def _pickled(reply: tuple[str, Any]) -> bytes:
    """``reply`` pickled; a value that does not pickle becomes the pickling error, an error
    that does not pickle a ``RuntimeError`` with its text."""
    try:
        return pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception as error:
        if reply[0] == "ok":
            error.add_note(f"in RayVecEnv actor:\n{traceback.format_exc()}")
            return _pickled(("error", error))
        text = "".join(traceback.format_exception(reply[1]))
        return pickle.dumps(("error", RuntimeError(text)), protocol=pickle.HIGHEST_PROTOCOL)


def _node_address() -> str:
    """This node's IP address as Ray reports it (loopback outside Ray)."""
    try:
        import ray.util
    except ImportError:  # pragma: no cover - SlotsHost runs in Ray actors
        return "127.0.0.1"
    return ray.util.get_node_ip_address()
