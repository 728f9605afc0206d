""":class:`~train.vec_env.ParallelVecEnv` with its env copies in Ray actors (local or a cluster).

SB3 (the policy, PPO's updates) stays in this process; every env copy — safety filter included,
as the env factory builds it — lives in a Ray actor. ``step_wait`` sends each copy its rows of
the actions, the actors step their copies concurrently, and the results are gathered in copy
order, so the VecEnv's slots, padding, automatic resets, seeding and attribute access are those
of :class:`ParallelVecEnv` (the same :class:`~train.agent_slots.AgentSlots` code runs in the
actor, which imports neither torch nor stable-baselines3).
With the same seeds, a run gives the same transitions as the in-process VecEnv.

What is sent to the workers: the env factories once (pickled with cloudpickle: use a picklable
factory such as ``functools.partial(train.training.training_env, spec, ...)`` or an
``RunSpec``'s ``make_env``), then per step each copy's action rows; back come observations,
rewards, dones, infos (the filter's ``info["filter"]`` included) and the live-agent mask. The
workers import ``pcc`` themselves, so on a cluster it must be installed on every node (or shipped
with ``runtime_env={"working_dir": ...}``).

Ray: if it is already initialised in this process it is used as is; otherwise ``ray_address``
joins a running cluster (``ray start --head`` prints the address; ``"auto"`` finds one on this
machine) or, without it, a local instance with ``workers * cpus_per_worker`` CPUs (at least 1)
is started — and shut down again by :meth:`RayVecEnv.close`; its workers then run at normal
priority (``RAY_worker_niceness=0`` unless set; Ray's default is nice 15, which starves the
actors when other processes load the machine). Ray is optional: this module
imports it only when a :class:`RayVecEnv` is built.
"""

from __future__ import annotations

import math
import os
import pickle
from collections.abc import Sequence
from typing import Any

from train.agent_slots import SlotsHost
from train.vec_env import EnvCopy, EnvFactory, ParallelVecEnv


class _RayCopy:
    """One env copy on a :class:`~train.agent_slots.SlotsHost` actor (a
    :class:`~train.vec_env.EnvCopy`).

    Calls of one caller on one actor run in submission order, so several copies can share an
    actor and a copy's requests are served in order.
    """

    def __init__(self, ray: Any, actor: Any, index: int) -> None:
        self._ray, self._actor, self._index = ray, actor, index
        self._pending: Any = None

    def request(self, method: str, *args: Any) -> None:
        self._pending = self._actor.call_pickled.remote(self._index, method, *args)

    def result(self) -> Any:
        pending, self._pending = self._pending, None
        # an error of the call is re-raised as its own type
        return pickle.loads(self._ray.get(pending))

    def close(self) -> None:
        self.request("close")
        self.result()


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

    Attributes (besides those of ``ParallelVecEnv``):
        workers: the number of actors.
        started_ray: whether this object started Ray (then :meth:`close` shuts it down).
    """

    def __init__(self, env_fns: Sequence[EnvFactory], workers: int | None = None,
                 ray_address: str | None = None, success_key: str | None = None,
                 cpus_per_worker: float = 1.0,
                 runtime_env: dict[str, Any] | None = None) -> None:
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
        self._actors: list[Any] = []
        self.started_ray = False
        self._ray = _import_ray()
        if not self._ray.is_initialized():
            # Ray lowers its workers' priority (nice 15) by default; here the actors do the bulk
            # of the work while this process waits, so they run at normal priority
            os.environ.setdefault("RAY_worker_niceness", "0")
            if ray_address is None:
                self._ray.init(num_cpus=max(math.ceil(self.workers * self._cpus_per_worker), 1),
                               include_dashboard=False, logging_level="ERROR",
                               configure_logging=True)
            else:
                self._ray.init(address=ray_address, logging_level="ERROR")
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
        return [_RayCopy(ray, self._actors[k % self.workers], k) for k in range(len(env_fns))]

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
        finally:
            self._stop()

    def _stop(self) -> None:
        """Kill the actors, and shut Ray down if this object started it."""
        self._closed = True
        for actor in self._actors:
            self._ray.kill(actor)
        self._actors = []
        if self.started_ray:
            self._ray.shutdown()
            self.started_ray = False


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as error:  # pragma: no cover - depends on the installation
        raise ImportError("RayVecEnv needs Ray: pip install -e '.[distributed]' "
                          "(or pip install 'ray>=2.9')") from error
    return ray
