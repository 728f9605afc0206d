"""Seeded episodes in parallel: in-process, on a local Ray, or on a Ray cluster.

:func:`map_seeded` (or an open :class:`Executor`, to share one Ray start-up between several
maps) applies a picklable ``function`` to every item (a seed, or a ``(spec, seed)`` pair) and
returns the results in item order. Every episode is seeded by its item alone, so the results do
not depend on how many workers ran them or in which order they finished.

* ``workers=1`` and no ``ray_address``: a plain loop in this process; Ray is not imported.
* ``workers=N > 1``: a local Ray with ``N`` CPUs is started (and shut down afterwards) unless
  one is already running in this process; at most ``N`` Ray tasks run at a time, one per item
  (or per list of items, ``chunk``: episodes run in lockstep).
* ``ray_address``: ``ray.init(address=...)`` joins a running cluster (``ray start --head``);
  ``workers`` then caps the tasks in flight (default: the cluster's CPUs).

A task whose worker process dies (killed, out of memory, node lost) is retried ``max_retries``
times by Ray; an episode still failing then is *lost* (with the other items of its task) and
counted in :attr:`Mapped.lost`, never silently dropped. An exception raised by ``function``
itself is raised here. Ray is optional (``pip install -e '.[distributed]'``).

An interrupt (Ctrl-C, ``SIGINT``) while the local Ray starts is held back until ``ray.init``
returns, then Ray is shut down and the interrupt raised: interrupted half-way, ``ray.init``
would leave agent processes behind that nothing stops. An interrupt during :meth:`Executor.map`
raises at once and the executor's exit shuts Ray down.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from tqdm.auto import tqdm

MAX_RETRIES = 3
CONNECT_TIMEOUT_S = 5.0  # for an address given as host:port (Ray itself keeps retrying)


@dataclass
class Mapped:
    """Results of the completed items (in item order) and the items that were lost."""

    results: list[Any]
    items: list[Any]
    lost: list[Any] = field(default_factory=list)


class Executor:
    """Where :meth:`map` runs its items (see the module docstring); a context manager.

    Args:
        workers: tasks in flight at once (``1``: in-process unless ``ray_address`` is given).
        ray_address: address of a running Ray cluster (``"auto"``, ``"ray://host:10001"`` ...).
        progress: tqdm bar on stderr, advanced as items finish.
        max_retries: Ray retries of a task whose worker died.
        task_cpus: the Ray CPUs each task reserves. ``0`` lets tasks run beside actors that
            hold every CPU of the Ray instance but are idle meanwhile (``pcc train``'s DAgger
            collection beside its env actors); the tasks in flight are still capped at
            ``workers``.
    """

    def __init__(self, workers: int = 1, ray_address: str | None = None, progress: bool = True,
                 max_retries: int = MAX_RETRIES, task_cpus: float = 1.0) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers: must be an integer >= 1, got {workers!r}")
        if isinstance(task_cpus, bool) or not isinstance(task_cpus, (int, float)) \
                or not 0 <= task_cpus < float("inf"):
            raise ValueError(f"task_cpus: must be a finite number >= 0, got {task_cpus!r}")
        self.workers = workers
        self.ray_address = ray_address
        self.progress = progress
        self.max_retries = max_retries
        self.task_cpus = float(task_cpus)
        self._ray: Any = None
        self._started = False
        self._depth = 0

    @property
    def parallel(self) -> bool:
        return self.workers > 1 or self.ray_address is not None

    def __enter__(self) -> Executor:
        if self.parallel and self._ray is None:
            ray = _import_ray()
            if not ray.is_initialized():
                self._init(ray)
            self._ray = ray
        self._depth += 1
        return self

    def __exit__(self, *exc: Any) -> None:
        self._depth -= 1
        if self._depth == 0:
            if self._started:
                self._ray.shutdown()
                self._started = False
            self._ray = None

    def _init(self, ray: Any) -> None:
        init_ray(ray, self.workers, self.ray_address)
        self._started = True

    def map(self, function: Callable[[Any], Any], items: Sequence[Any],
            desc: str = "episodes", chunk: int = 1) -> Mapped:
        """``function(item)`` for every item, in item order (see the module docstring).

        With ``chunk > 1``, ``function`` takes a list of up to ``chunk`` consecutive items and
        returns their results in order (e.g. episodes run in lockstep,
        :func:`agents.episode.run_episodes_together`): one call, or one Ray task, per list,
        and a lost task loses all its items.
        """
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise ValueError(f"chunk: must be an integer >= 1, got {chunk!r}")
        items = list(items)
        bar = tqdm(total=len(items), desc=desc, unit="episode", disable=not self.progress,
                   dynamic_ncols=True, leave=False, file=sys.stderr)
        lists = chunk > 1
        try:
            if not self.parallel:
                units = _chunks(items, chunk) if lists else items
                results = []
                for unit in units:
                    results.append(function(unit))
                    bar.update(len(unit) if lists else 1)
                mapped = Mapped(results, units)
            else:
                with self:
                    # no fewer tasks than the workers can take at once
                    size = min(chunk, max(-(-len(items) // self._capacity()), 1))
                    mapped = self._map_ray(function, _chunks(items, size) if lists else items,
                                           bar, lists)
        finally:
            bar.close()
        if not lists:
            return mapped
        return Mapped([r for part in mapped.results for r in part],
                      [item for unit in mapped.items for item in unit],
                      [item for unit in mapped.lost for item in unit])

    def _capacity(self) -> int:
        """Ray tasks in flight at once: ``workers``, or with ``workers=1`` on a cluster its
        CPUs."""
        if self.workers > 1:
            return self.workers
        return max(int(self._ray.cluster_resources().get("CPU", 1)), 1)

    def _map_ray(self, function: Callable[[Any], Any], items: list[Any], bar: Any,
                 lists: bool) -> Mapped:
        ray = self._ray
        remote = ray.remote(max_retries=self.max_retries, num_cpus=self.task_cpus)(_call)
        capacity = self._capacity()
        done: dict[int, Any] = {}
        lost: set[int] = set()
        pending: dict[Any, int] = {}
        queue = iter(enumerate(items))
        function_ref = ray.put(function)
        while True:
            while len(pending) < capacity and (nxt := next(queue, None)) is not None:
                pending[remote.remote(function_ref, nxt[1])] = nxt[0]
            if not pending:
                break
            [ready], _ = ray.wait(list(pending), num_returns=1)
            index = pending.pop(ready)
            try:
                done[index] = ray.get(ready)
            except ray.exceptions.RayTaskError as error:  # raised by ``function`` itself
                raise error.as_instanceof_cause() from None
            except ray.exceptions.RayError:  # the worker died max_retries + 1 times
                lost.add(index)
            bar.update(len(items[index]) if lists else 1)
        kept = sorted(done)
        return Mapped([done[i] for i in kept], [items[i] for i in kept],
                      [items[i] for i in sorted(lost)])


def map_seeded(function: Callable[[Any], Any], seeds: Sequence[Any], workers: int = 1,
               ray_address: str | None = None, progress: bool = True,
               desc: str = "episodes") -> Mapped:
    """``function(seed)`` for every seed, in seed order, on an :class:`Executor` of its own."""
    with Executor(workers, ray_address, progress) as executor:
        return executor.map(function, seeds, desc)


def init_ray(ray: Any, num_cpus: int, address: str | None = None) -> None:
    """``ray.init`` for this package's commands: join the running cluster at ``address``, or
    start a local Ray with ``num_cpus`` CPUs (no dashboard, Ray's errors only). An interrupt
    during the start is held back until ``ray.init`` returns; Ray is then shut down and the
    interrupt raised (interrupted half-way, ``ray.init`` leaves agent processes behind that
    nothing stops). Also :class:`train.ray_vec_env.RayVecEnv`'s start of Ray."""
    os.environ.setdefault("RAY_raylet_start_wait_time_s", "180")  # a loaded machine
    if address is not None:
        check_reachable(address)
    with interrupt_deferred() as interrupted:
        if address is None:
            ray.init(num_cpus=num_cpus, include_dashboard=False, logging_level="ERROR",
                     configure_logging=True)
        else:
            try:
                ray.init(address=address, logging_level="ERROR")
            except ConnectionError as error:  # e.g. "auto" with no cluster on this machine
                raise ValueError(f"ray_address: cannot join a Ray cluster at {address!r}: "
                                 f"{error}") from None
        if interrupted:
            ray.shutdown()


def check_reachable(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """A ``ValueError`` unless something accepts a TCP connection at ``address``
    (``"host:port"``, or ``"ray://host:port"`` for Ray Client) within ``timeout`` seconds;
    ``"auto"`` and ``"local"`` (Ray looks the address up itself) pass. Without this check
    ``ray.init`` keeps retrying an unreachable address."""
    if not isinstance(address, str):
        raise ValueError(f"ray_address: expected a string, got {address!r}")
    if address in ("auto", "local"):
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"ray_address: expected 'auto', 'host:port' or 'ray://host:port', "
                         f"got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as error:
        raise ValueError(
            f"ray_address: nothing answers at {host}:{port} ({error.strerror or error}); start a "
            "cluster with 'ray start --head' and pass the address it prints, or 'auto' on one "
            "of its machines") from None


@contextlib.contextmanager
def interrupt_deferred() -> Iterator[list[int]]:
    """Hold back ``SIGINT`` while the body runs: the yielded list records the signals that
    arrived, and on exit (after the body, e.g. its clean-up of what an interrupt would have
    left half-started) the previous handler gets them, so Python's default raises
    ``KeyboardInterrupt`` there. Outside the main thread (where Python cannot set handlers),
    and where the handler was not set from Python (it could not be put back), nothing is held
    back."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is None):
        yield []
        return
    arrived: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: arrived.append(signum))
    try:
        yield arrived
    finally:
        signal.signal(signal.SIGINT, previous)
    if arrived:
        if callable(previous):
            previous(signal.SIGINT, None)
        elif previous == signal.SIG_DFL:
            raise KeyboardInterrupt


def _chunks(items: list[Any], size: int) -> list[list[Any]]:
    """``items`` in consecutive lists of ``size``."""
    return [items[i:i + size] for i in range(0, len(items), size)]


def _call(function: Callable[[Any], Any], item: Any) -> Any:
    return function(item)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as error:
        raise ValueError("workers: running episodes in parallel needs Ray; install it with "
                         "pip install -e '.[distributed]' (or run with --workers 1)") from error
    return ray
