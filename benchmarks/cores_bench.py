"""``pcc bench cores [--json]``: how much two busy cores of this machine slow each other down.

Every speed-up that ``--workers`` can give is capped by the machine: on a VM whose virtual
cores share a physical host, two processes running at once each get less done per CPU second
than one alone (shared caches, memory bandwidth, clock, the host's other guests). This
measures it on the work the workers do: the same seeded filtered episodes
(:func:`agents.episode.run_episode` of the ``pcc evaluate`` defaults, goal-seeking + filter)
run in one worker process alone, then in two worker processes at once (started together at a
barrier), then alone again, each timing its own episodes in process CPU time. Workers are
spawned processes, so none shares the parent's state; their imports and set-up are not timed.

* ``alone_cpu_s`` -- CPU seconds per episode of one worker alone (the mean of the run before and
  the run after the pair, whose difference ``alone_drift`` shows how steady the hour is);
* ``together_cpu_s`` -- the same for each of the two workers running at once;
* ``slowdown`` -- ``together / alone`` (1 where the cores do not interfere);
* ``ceiling_speedup`` -- ``2 / slowdown``: the most two workers can gain over one on this
  machine in this hour, before any start-up or transport cost.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time
from typing import Any

from pcc.options import positive, print_json, progress


def register(subparsers: argparse._SubParsersAction, bench_subparsers) -> None:
    """Add ``cores`` to ``pcc bench``."""
    parser = bench_subparsers.add_parser(
        "cores", help="how much two busy cores slow each other down (the workers' ceiling)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=6,
                        help="filtered episodes per worker and phase (default 6)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    result = measure(positive("--episodes", args.episodes))
    if args.json:
        print_json(result)
    else:
        print(f"CPU s per episode: alone {result['alone_cpu_s']:.3f} (drift "
              f"{100 * result['alone_drift']:.0f} %), two at once "
              f"{', '.join(f'{t:.3f}' for t in result['together_cpu_s'])}")
        print(f"two busy cores run {result['slowdown']:.2f}x slower each: two workers gain at "
              f"most {result['ceiling_speedup']:.2f}x")
    return 0


def measure(episodes: int, seed: int = 1000) -> dict[str, Any]:
    """The module docstring's figures over ``episodes`` episodes (seeds ``seed ...``)."""
    context = multiprocessing.get_context("spawn")
    phases = progress((1, 2, 1), 3, "bench cores")  # alone, two at once, alone again
    before, together, after = (_phase(context, workers, episodes, seed) for workers in phases)
    before, after = before[0], after[0]
    alone = (before + after) / 2
    slowdown = sum(together) / len(together) / alone
    return {"episodes": episodes, "alone_cpu_s": alone,
            "alone_drift": abs(after - before) / alone, "together_cpu_s": together,
            "slowdown": slowdown, "ceiling_speedup": 2.0 / slowdown}


def _phase(context: Any, workers: int, episodes: int, seed: int) -> list[float]:
    """CPU seconds per episode of each of ``workers`` processes running the episodes at once."""
    barrier = context.Barrier(workers)
    results = context.Queue()
    processes = [context.Process(target=_worker, args=(barrier, results, k, episodes, seed))
                 for k in range(workers)]
    for process in processes:
        process.start()
    times = dict(results.get() for _ in processes)
    for process in processes:
        process.join()
    return [times[k] for k in range(workers)]


def _worker(barrier: Any, results: Any, index: int, episodes: int, seed: int) -> None:
    from agents.episode import run_episode
    from agents.run import RunSpec
    from safety_filter.config import FilterConfig

    spec = RunSpec(filter=FilterConfig())
    run_episode(spec, seed)  # set-up: imports, the built MPC, compiled functions
    barrier.wait()
    start = time.process_time()
    for k in range(episodes):
        run_episode(spec, seed + k)
    results.put((index, (time.process_time() - start) / episodes))
