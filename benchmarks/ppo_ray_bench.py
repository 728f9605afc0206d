"""``pcc bench ppo-ray [--json]``: PPO env-steps/s with the filter in the loop, Ray vs one process.

The same seeded :class:`train.masked_ppo.MaskedPPO` run (``--copies`` env copies of
``--agents`` filtered unicycles, ``random`` scenario, the default PPO configuration with
``--n-steps`` steps per rollout) is trained in turn with the in-process
:class:`train.vec_env.ParallelVecEnv` and with :class:`train.ray_vec_env.RayVecEnv` on
``--workers`` Ray actors (a local Ray with that many CPUs, or ``--ray-address``), repeatedly and
interleaved so that machine load affects both alike. Construction (Ray start-up, the actors'
imports, the filters' set-up) and ``WARMUP_STEPS`` steps (first solves) are not timed: the
figures are over ``learn`` only, which starts from a seeded reset.

Per run:

* ``env_steps_per_s`` -- ``ParallelEnv.step`` calls (all copies) per second of the whole
  ``learn``, PPO updates included (what ``training.json`` reports);
* ``rollout_env_steps_per_s`` -- the same over the rollout phases only (SB3's
  ``collect_rollouts``), where the workers run in parallel;
* ``cpu_ms_per_env_step`` -- CPU time of this process plus the Ray actors' processes per env
  step (``driver_cpu_ms_per_env_step`` + ``workers_cpu_ms_per_env_step``): it stays put when
  other processes load the machine, while wall-clock rates drop (and, with the kernel's
  per-session CPU sharing (autogroup), a loaded machine gives the run about the same CPU share
  whether it has one busy process or three).

``cpu_bound_speedup`` turns the CPU times into the speed-up on otherwise idle cores with at
least ``--workers`` of them: the in-process CPU per env step over this process's CPU plus the
actors' CPU divided by ``--workers`` (the actors run their copies' rollouts, policy included,
in parallel while this process waits; this process fills the buffer and updates the policy
while they wait). It assumes the copies split evenly over the actors.

The ``speedup`` is the ratio of the medians, Ray over in-process. Both runs must produce the same
final policy parameters (``same_parameters``), as they are seeded alike.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any

WARMUP_STEPS = 5


def register(subparsers: argparse._SubParsersAction, bench_subparsers) -> None:
    """Add ``ppo-ray`` to ``pcc bench``."""
    parser = bench_subparsers.add_parser(
        "ppo-ray", help="PPO env-steps/s with the filter: Ray rollout workers vs one process",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=2, help="Ray actors (default 2)")
    parser.add_argument("--ray-address", help="join this Ray cluster instead of a local one")
    parser.add_argument("--copies", type=int, default=4, help="env copies (default 4)")
    parser.add_argument("--agents", type=int, default=4, help="unicycles per copy (default 4)")
    parser.add_argument("--n-steps", type=int, default=64,
                        help="PPO steps per slot per rollout (default 64)")
    parser.add_argument("--rollouts", type=int, default=2, help="rollouts per run (default 2)")
    parser.add_argument("--repeats", type=int, default=2, help="runs per backend (default 2)")
    parser.add_argument("--no-filter", action="store_true", help="without the safety filter")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    report = measure(workers=args.workers, ray_address=args.ray_address, copies=args.copies,
                     agents=args.agents, n_steps=args.n_steps, rollouts=args.rollouts,
                     repeats=args.repeats, filtered=not args.no_filter)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{'backend':<14}{'env-steps/s':>13}{'rollout env-steps/s':>21}"
          f"{'CPU ms/env-step':>17}")
    for name in ("in_process", "ray"):
        row = report[name]
        print(f"{name:<14}{row['env_steps_per_s']:>13.1f}{row['rollout_env_steps_per_s']:>21.1f}"
              f"{row['cpu_ms_per_env_step']:>17.2f}")
    ray_row = report["ray"]
    print(f"Ray CPU ms/env-step: {ray_row['driver_cpu_ms_per_env_step']:.2f} in this process, "
          f"{ray_row['workers_cpu_ms_per_env_step']:.2f} in the actors")
    print(f"speed-up (Ray {args.workers} workers over one process): {report['speedup']:.2f}x "
          f"whole learn, {report['rollout_speedup']:.2f}x rollouts, "
          f"{report['cpu_bound_speedup']:.2f}x from CPU times; medians of {args.repeats}; "
          f"same parameters: {report['same_parameters']}")
    return 0


def measure(workers: int = 2, ray_address: str | None = None, copies: int = 4, agents: int = 4,
            n_steps: int = 64, rollouts: int = 2, repeats: int = 2,
            filtered: bool = True) -> dict[str, Any]:
    """The figures of the module docstring as a dict (``in_process``, ``ray`` rows and ratios)."""
    import functools

    import ray

    from agents.run import RunSpec
    from safety_filter.config import FilterConfig
    from train.config import load_config
    from train.ray_vec_env import RayVecEnv
    from train.training import training_env
    from train.vec_env import ParallelVecEnv

    config = load_config(None)
    spec = RunSpec(model="unicycle", n_agents=agents, scenario="random",
                   filter=FilterConfig() if filtered else None, env_options=dict(config.env))
    factory = functools.partial(training_env, spec, config.proximity_weight,
                                config.proximity_distance)
    started = not ray.is_initialized()
    if started:  # one Ray instance for all repeats, workers at normal priority (RayVecEnv)
        import os

        from experiments.parallel import init_ray

        os.environ.setdefault("RAY_worker_niceness", "0")
        init_ray(ray, workers, ray_address)
    samples: dict[str, list[dict[str, float]]] = {"in_process": [], "ray": []}
    parameters: dict[str, Any] = {}
    try:
        for _ in range(repeats):
            for name in samples:
                venv = (ParallelVecEnv([factory] * copies, success_key="goal_reached")
                        if name == "in_process" else
                        RayVecEnv([factory] * copies, workers=workers,
                                  success_key="goal_reached"))
                row, parameters[name] = _timed_learn(venv, config, n_steps, rollouts)
                samples[name].append(row)
    finally:
        if started:
            ray.shutdown()
    report: dict[str, Any] = {
        "workers": workers, "copies": copies, "agents": agents, "n_steps": n_steps,
        "rollouts": rollouts, "repeats": repeats, "filter": filtered,
        "env_steps_per_run": samples["ray"][0]["env_steps"],
    }
    for name, rows in samples.items():
        report[name] = {key: statistics.median(row[key] for row in rows) for key in rows[0]}
        report[name]["samples"] = rows
    report["speedup"] = report["ray"]["env_steps_per_s"] / report["in_process"]["env_steps_per_s"]
    report["rollout_speedup"] = (report["ray"]["rollout_env_steps_per_s"]
                                 / report["in_process"]["rollout_env_steps_per_s"])
    ray_row = report["ray"]
    report["cpu_bound_speedup"] = report["in_process"]["cpu_ms_per_env_step"] / (
        ray_row["driver_cpu_ms_per_env_step"] + ray_row["workers_cpu_ms_per_env_step"] / workers)
    report["same_parameters"] = bool((parameters["ray"] == parameters["in_process"]).all())
    return report


def _timed_learn(venv: Any, config: Any, n_steps: int,
                 rollouts: int) -> tuple[dict[str, float], Any]:
    import numpy as np
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from train.masked_ppo import MaskedPPO

    class RolloutClock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.rollout_time = 0.0
            self._start = 0.0

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            self._start = time.perf_counter()

        def _on_rollout_end(self) -> None:
            self.rollout_time += time.perf_counter() - self._start

    torch.set_num_threads(config.torch_threads)
    kwargs = {**config.ppo_kwargs(), "n_steps": n_steps,
              "batch_size": min(config.batch_size, n_steps * venv.num_envs)}
    clock = RolloutClock()
    try:
        venv.reset()  # warm-up (first solves, caches) on both backends alike, not timed
        for _ in range(WARMUP_STEPS):
            venv.step(np.zeros((venv.num_envs, *venv.action_space.shape)))
        model = MaskedPPO("MlpPolicy", venv, seed=0, device="cpu", verbose=0, **kwargs)
        workers_cpu = getattr(venv, "worker_cpu_times", lambda: [])
        cpu0, actors0 = time.process_time(), sum(workers_cpu())
        steps_before, start = venv.env_steps, time.perf_counter()
        model.learn(rollouts * n_steps * venv.num_envs, callback=clock)
        wall = time.perf_counter() - start
        driver_cpu = time.process_time() - cpu0
        actors_cpu = sum(workers_cpu()) - actors0
        steps = venv.env_steps - steps_before
    finally:
        venv.close()
    parameters = np.concatenate([p.detach().numpy().ravel() for p in model.policy.parameters()])
    return {"env_steps": steps, "wall_time_s": wall, "rollout_time_s": clock.rollout_time,
            "env_steps_per_s": steps / wall,
            "rollout_env_steps_per_s": steps / clock.rollout_time,
            "cpu_ms_per_env_step": 1000 * (driver_cpu + actors_cpu) / steps,
            "driver_cpu_ms_per_env_step": 1000 * driver_cpu / steps,
            "workers_cpu_ms_per_env_step": 1000 * actors_cpu / steps}, parameters
