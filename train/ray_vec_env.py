""":class:`~train.vec_env.ParallelVecEnv` with its env copies in Ray actors (local or a cluster).

SB3 (the learning policy, PPO's updates) stays in this process; every env copy — safety filter
included, as the env factory builds it — lives in a Ray actor. A :class:`train.masked_ppo.MaskedPPO`
rollout is one call per copy (:meth:`ParallelVecEnv.copy_rollouts`): the actor runs the copy's
whole part of the rollout with a copy of the policy (:mod:`train.copy_rollout`). ``step_wait``
(other algorithms, scripts) sends each copy its rows of the actions, the actors step their
copies concurrently, and the results are gathered in copy order. Either way the VecEnv's
slots, padding, automatic resets, seeding and attribute access are those of
:class:`ParallelVecEnv` (the same :class:`~train.agent_slots.AgentSlots` code runs in the
actor). With the same seeds, a run gives the same transitions as the in-process VecEnv.

What is sent to the workers: the env factories once (pickled with cloudpickle: use a picklable
factory such as ``functools.partial(train.training.training_env, spec, ...)`` or an
``RunSpec``'s ``make_env``), then per rollout the pickled policy (per step the action rows,
with ``step``); back come the transitions: observations, rewards, dones, infos (the filter's
``info["filter"]`` included) and the live-agent mask. The
workers import ``pcc`` themselves, so on a cluster it must be installed on every node (or shipped
with ``runtime_env={"working_dir": ...}``).

Transport: Ray places, builds and kills the actors, but by default the per-step calls do not go
through Ray's task machinery, whose fixed CPU cost per actor call (in the actor's core-worker
threads and in this process) is a sizeable fraction of a filtered env step. Each actor serves
one authenticated TCP connection instead (:meth:`~train.agent_slots.SlotsHost.listen`; the key
is a random secret sent through Ray), carrying the same pickled requests and results.
``transport="ray"`` keeps Ray actor calls; ``"auto"`` falls back to them for an actor this
process cannot connect to (e.g. through Ray Client).

Ray: if it is already initialised in this process it is used as is; otherwise ``ray_address``
joins a running cluster (``ray start --head`` prints the address; ``"auto"`` finds one on this
machine) or, without it, a local instance with ``workers * cpus_per_worker`` CPUs (at least 1)
is started — and shut down again by :meth:`RayVecEnv.close`; its workers then run at normal
priority (``RAY_worker_niceness=0`` unless set; Ray's default is nice 15, which starves the
actors when other processes load the machine). Ray is optional: this module
imports it only when a :class:`RayVecEnv` is built.

A dead actor is not replaced (its copies' env state lived in it): the next call of one of its
copies raises :class:`ActorLost` (Ray's error as its cause), and :meth:`RayVecEnv.close`
still releases the other actors.
"""

from __future__ import annotations

import math
import os
import pickle
import secrets
import socket
import warnings
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection, answer_challenge, deliver_challenge
from typing import Any

import numpy as np

from experiments.parallel import init_ray
from train.agent_slots import CopyStep, SlotsHost, reply_value
from train.copy_rollout import CopyRollout
from train.vec_env import EnvCopy, EnvFactory, ParallelVecEnv, collect_results


class ActorLost(RuntimeError):
    """The Ray actor holding an env copy died (killed, out of memory, node lost): the
    copy's env state lived in it, so the run cannot go on. Ray's error is the ``__cause__``."""


def _lost(ray: Any, index: int, call: Callable[[], Any]) -> Any:
    """``call()``, with Ray's error for a dead actor raised as :class:`ActorLost`."""
    try:
        return call()
    except ray.exceptions.RayActorError as error:
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ActorLost(f"the Ray actor of env copy {index} died ({reason}); its env state is "
                        "lost: pcc train --resume continues from the last checkpoint") from error


class _RayCopy:
    """One env copy on a :class:`~train.agent_slots.SlotsHost` actor (a
    :class:`~train.vec_env.EnvCopy`).

    Calls of one caller on one actor run in submission order, so several copies can share an
    actor and a copy's requests are served in order.
    """

    def __init__(self, ray: Any, actor: Any, index: int) -> None:
        self._ray, self._actor, self._index = ray, actor, index
        self._pending: Any = None

    def request(self, method: str, *args: Any, host: bool = False) -> None:
        """Start ``method`` of the copy, or with ``host=True`` of its actor
        (:meth:`SlotsHost.call` with no index)."""
        self._pending = self._actor.call_pickled.remote(None if host else self._index, method,
                                                        *args)

    def result(self) -> Any:
        pending, self._pending = self._pending, None
        # an error of the call is re-raised as its own type, a dead actor as ActorLost
        return pickle.loads(_lost(self._ray, self._index, lambda: self._ray.get(pending)))

    def close(self) -> None:
        self.request("close")
        self.result()


class _SocketCopy:
    """One env copy on a :class:`~train.agent_slots.SlotsHost` actor, called over the actor's
    TCP connection (:meth:`SlotsHost.listen`) instead of by Ray actor calls; the copies of one
    actor share its connection, whose replies come back in request order."""

    def __init__(self, ray: Any, actor: Any, connection: Connection, index: int) -> None:
        self._ray, self._actor, self._connection, self._index = ray, actor, connection, index

    def request(self, method: str, *args: Any, host: bool = False) -> None:
        """Send ``method`` of the copy, or with ``host=True`` of its actor."""
        try:
            self._connection.send_bytes(pickle.dumps((None if host else self._index, method,
                                                      args), protocol=pickle.HIGHEST_PROTOCOL))
        except OSError:
            self._actor_error()
            raise

    def result(self) -> Any:
        try:
            reply = pickle.loads(self._connection.recv_bytes())
        except (EOFError, OSError):
            self._actor_error()
            raise
        return reply_value(reply)

    def close(self) -> None:
        self.request("close")
        self.result()

    def _actor_error(self) -> None:
        """Raise :class:`ActorLost` if the actor died; the connection's own error is raised
        otherwise."""
        _lost(self._ray, self._index, lambda: self._ray.get(self._actor.pid.remote()))


class RayVecEnv(ParallelVecEnv):
    """A :class:`~train.vec_env.ParallelVecEnv` whose env copies are stepped by Ray actors.

    Args:
        env_fns: one picklable factory per env copy (built inside the actors).
        workers: Ray actors; copy ``k`` lives on actor ``k % workers`` (default: one actor per
            copy, at most ``len(env_fns)``).
        ray_address: a running Ray cluster to join when Ray is not initialised yet (``"auto"``,
            ``"host:6379"``, ``"ray://host:10001"``); ``None`` starts a local instance.
        success_key: per-agent info entry copied to ``info["is_success"]`` at episode end.
        cpus_per_worker: CPUs each actor reserves (a fraction lets more actors than CPUs run).
        runtime_env: Ray ``runtime_env`` of the actors (e.g. ``{"working_dir": "."}`` to ship
            the code to a cluster).
        transport: how the per-step calls reach the actors. ``"socket"``: over one
            authenticated TCP connection per actor (:meth:`SlotsHost.listen`), which costs far
            less CPU per call than a Ray actor call; ``"ray"``: Ray actor calls;
            ``"auto"`` (default): the socket where this process can connect to the actor
            (within ``CONNECT_TIMEOUT`` seconds), else Ray calls, with a warning. Ray still
            places, builds and kills the actors either way; the results are the same.

    Attributes (besides those of ``ParallelVecEnv``):
        workers: the number of actors.
        started_ray: whether this object started Ray (then :meth:`close` shuts it down).
        transports: per actor, ``"socket"`` or ``"ray"`` (what ``transport`` gave).
    """

    CONNECT_TIMEOUT = 10.0  # s to connect to an actor's socket and authenticate

    def __init__(self, env_fns: Sequence[EnvFactory], workers: int | None = None,
                 ray_address: str | None = None, success_key: str | None = None,
                 cpus_per_worker: float = 1.0,
                 runtime_env: dict[str, Any] | None = None, transport: str = "auto") -> None:
        if transport not in ("auto", "socket", "ray"):
            raise ValueError(f"transport: must be 'auto', 'socket' or 'ray', got {transport!r}")
        if not env_fns:
            raise ValueError("env_fns: need at least one env factory")
        if workers is None:
            workers = len(env_fns)
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers: must be an integer >= 1, got {workers!r}")
        if not cpus_per_worker >= 0:
            raise ValueError(f"cpus_per_worker: must be >= 0, got {cpus_per_worker!r}")
        self.workers = min(workers, len(env_fns))
        self._cpus_per_worker = float(cpus_per_worker)
        self._runtime_env = runtime_env
        self._transport = transport
        self.transports: list[str] = []
        self._connections: list[Connection] = []
        self._actors: list[Any] = []
        self.started_ray = False
        self._ray = _import_ray()
        if not self._ray.is_initialized():
            # Ray lowers its workers' priority (nice 15) by default; here the actors do the bulk
            # of the work while this process waits, so they run at normal priority
            os.environ.setdefault("RAY_worker_niceness", "0")
            init_ray(self._ray, max(math.ceil(self.workers * self._cpus_per_worker), 1),
                     ray_address)
            self.started_ray = True
        try:
            cpus = self._ray.cluster_resources().get("CPU", 0.0)
            if self.workers * self._cpus_per_worker > cpus:
                raise ValueError(
                    f"workers: {self.workers} actors x {self._cpus_per_worker:g} CPUs exceed the "
                    f"Ray cluster's {cpus:g} CPUs (the actors would never start); lower "
                    "workers or cpus_per_worker")
            super().__init__(env_fns, success_key=success_key)
        except BaseException:
            self._stop()
            raise

    def _start_copies(self, env_fns: Sequence[EnvFactory], success_key: str | None,
                      subprocess: bool, start_method: str | None) -> list[EnvCopy]:
        ray = self._ray
        options: dict[str, Any] = {"num_cpus": self._cpus_per_worker}
        if self._runtime_env is not None:
            options["runtime_env"] = self._runtime_env
        host = ray.remote(SlotsHost).options(**options)
        self._actors = [host.remote() for _ in range(self.workers)]
        added = [self._actors[k % self.workers].add.remote(k, fn, success_key)
                 for k, fn in enumerate(env_fns)]
        ray.get(added)  # builds the envs concurrently; a factory's error is raised here
        connections = self._connect() if self._transport != "ray" else [None] * self.workers
        self.transports = ["ray" if c is None else "socket" for c in connections]
        copies: list[EnvCopy] = []
        for k in range(len(env_fns)):
            actor, connection = self._actors[k % self.workers], connections[k % self.workers]
            copies.append(_RayCopy(ray, actor, k) if connection is None
                          else _SocketCopy(ray, actor, connection, k))
        return copies

    def _connect(self) -> list[Connection | None]:
        """One authenticated connection per actor (``None`` where ``transport="auto"`` could
        not connect; ``transport="socket"`` raises instead)."""
        authkey = secrets.token_bytes(32)
        addresses = self._ray.get([actor.listen.remote(authkey) for actor in self._actors])
        connections: list[Connection | None] = []
        for host, port in addresses:
            try:
                connection = _connect(host, port, authkey, self.CONNECT_TIMEOUT)
            except OSError as error:  # AuthenticationError included
                if self._transport == "socket":
                    raise ConnectionError(f"transport='socket': cannot connect to the actor at "
                                          f"{host}:{port}: {error}") from error
                warnings.warn(f"RayVecEnv: cannot connect to the actor at {host}:{port} "
                              f"({error}); using Ray actor calls for it", stacklevel=4)
                connection = None
            else:
                self._connections.append(connection)
            connections.append(connection)
        return connections

    def _rollouts(self, policy: bytes, n_steps: int, observations: list[np.ndarray],
                  gamma: float, seeds: list[int | None]) -> list[CopyRollout]:
        """One call per actor: its copies' rollouts in lockstep (:meth:`SlotsHost.rollouts`)."""
        return self._per_actor("rollouts", lambda copies: (
            copies, policy, n_steps, [observations[k] for k in copies], gamma,
            [seeds[k] for k in copies]))

    def _steps(self, actions: list[np.ndarray]) -> list[CopyStep]:
        """One call per actor: its copies' steps in lockstep (:meth:`SlotsHost.steps`)."""
        return self._per_actor("steps", lambda copies: (copies, [actions[k] for k in copies]))

    def _per_actor(self, method: str, arguments: Callable[[list[int]], tuple]) -> list[Any]:
        """The :class:`SlotsHost` ``method`` of every actor with ``arguments(its copies)``,
        all actors at once; the per-copy values, in copy order."""
        groups = [list(range(a, len(self._copies), self.workers)) for a in range(self.workers)]
        for copies in groups:  # copy k lives on actor k % workers
            self._copies[copies[0]].request(method, *arguments(copies), host=True)
        ordered: list[Any] = [None] * len(self._copies)
        for copies, part in zip(groups, collect_results([self._copies[c[0]] for c in groups]),
                                strict=True):
            for k, value in zip(copies, part, strict=True):
                ordered[k] = value
        return ordered

    def worker_pids(self) -> list[int]:
        """The process id of every actor (e.g. to check that the copies are spread out)."""
        return self._ray.get([actor.pid.remote() for actor in self._actors])

    def worker_cpu_times(self) -> list[float]:
        """CPU seconds used so far by every actor's process (for throughput accounting)."""
        return self._ray.get([actor.cpu_time.remote() for actor in self._actors])

    def close(self) -> None:
        if self._closed:
            return
        try:
            super().close()
        except ActorLost:  # a dead actor's copies are gone already; the others are closed
            pass
        finally:
            self._stop()

    def _stop(self) -> None:
        """Kill the actors, and shut Ray down if this object started it."""
        self._closed = True
        for connection in self._connections:
            connection.close()
        self._connections = []
        for actor in self._actors:
            self._ray.kill(actor)
        self._actors = []
        if self.started_ray:
            self._ray.shutdown()
            self.started_ray = False


def _connect(host: str, port: int, authkey: bytes, timeout: float) -> Connection:
    """A ``multiprocessing.connection`` client of ``SlotsHost.listen``, connecting and
    authenticating within ``timeout`` seconds."""
    sock = socket.create_connection((host, port), timeout=timeout)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.settimeout(None)  # blocking again: Connection reads the file descriptor itself
    connection = Connection(sock.detach())
    try:
        answer_challenge(connection, authkey)
        deliver_challenge(connection, authkey)
    except BaseException:
        connection.close()
        raise
    return connection


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as error:  # pragma: no cover - depends on the installation
        raise ImportError("RayVecEnv needs Ray: pip install -e '.[distributed]' "
                          "(or pip install 'ray>=2.9')") from error
    return ray
