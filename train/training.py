"""``pcc train``: PPO with parameter sharing over the multi-robot env, optionally filtered.

One shared policy acts for every robot of ``n_copies`` env copies through
:class:`train.vec_env.ParallelVecEnv`; :class:`train.masked_ppo.MaskedPPO` ignores the padding
of robots that are already done. With ``filter=True`` the safety filter sits *inside* the
training env, so PPO's action is the nominal command and the robot executes the certified one:
the policy learns through the filter.

A run directory ``out`` receives:

* ``model.zip`` — the final model (a plain SB3 PPO zip; what ``pcc evaluate --policy`` reads);
* ``checkpoints/ppo_<timesteps>_steps.zip`` — every ``checkpoint_freq`` timesteps and on Ctrl-C;
* ``tb/`` — TensorBoard logs (SB3's ``train/``, ``rollout/`` and our ``pcc/`` scalars);
* ``history.json`` and ``learning_curve.png`` — one row per rollout (:class:`RolloutStats`);
* ``training.json`` — the env spec, configuration, seed, timing and throughput of the run.

Throughput is reported as ``env_steps_per_s`` (``ParallelEnv.step`` calls per wall-clock
second, all copies summed) and ``agent_steps_per_s`` (robot transitions per second), both over
the whole session including PPO updates.
"""

from __future__ import annotations

import functools
import json
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.run import RunSpec, dumps
from train.config import TrainConfig

_CHECKPOINT = re.compile(r"ppo_(\d+)_steps\.zip$")


@dataclass(frozen=True)
class TrainOptions:
    """One ``pcc train`` invocation.

    Attributes:
        env: the training environment (:class:`agents.run.RunSpec`; its ``filter``, if any,
            sits inside the env; its ``policy`` is not used).
        timesteps: total SB3 timesteps to reach (slot-steps, padding of finished robots
            included; a resumed run continues up to this total).
        seed: seeds the env copies (copy ``k``: ``seed + k * n_agents``), torch and numpy.
        out: the run directory.
        config: hyper-parameters.
        resume: a checkpoint zip, or a run directory (its latest checkpoint), to continue from.
        progress: show the progress bar.
        force: overwrite an existing ``out/model.zip`` (without it, and without ``resume``,
            training into a run directory that holds a model is refused).
        workers: Ray actors stepping the env copies (:class:`train.ray_vec_env.RayVecEnv`,
            ``docs/scaling.md``); ``1`` (and no ``ray_address``): the env copies run in this
            process (or in worker processes with the config's ``subprocess``).
        ray_address: a running Ray cluster for the actors (``"auto"``, ``"ray://host:10001"``).
    """

    env: RunSpec
    timesteps: int
    seed: int
    out: Path
    config: TrainConfig
    resume: Path | None = None
    progress: bool = True
    force: bool = False
    workers: int = 1
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.timesteps, bool) or not isinstance(self.timesteps, int) \
                or self.timesteps < 1:
            raise ValueError(f"timesteps: must be an integer >= 1, got {self.timesteps!r}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) \
                or self.workers < 1:
            raise ValueError(f"workers: must be an integer >= 1, got {self.workers!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) \
                or not 0 <= self.seed < 2**32:  # SB3 seeds numpy's legacy generator with it
            raise ValueError(f"seed: must be an integer in [0, 2**32), got {self.seed!r}")
        if self.env.policy == "mpc_only":
            raise ValueError("env: the training spec's policy must not be mpc_only")
        varied = {key for variant in self.config.env_variants for key in variant}
        clash = sorted(varied & set(self.env.env_options))
        if clash:
            raise ValueError(f"env: {clash} set here are also set by the configuration's "
                             "env_variants, which would override them; set them in one place")
        variant_specs(self.env, self.config)  # validates every variant's EnvConfig
        model = Path(self.out) / "model.zip"
        if model.exists() and not self.force and self.resume is None:
            raise ValueError(f"out: {model} exists; pass --force to overwrite it or choose a "
                             "fresh --out")


def train(options: TrainOptions) -> dict[str, Any]:
    """Train, write the run directory (see the module docstring) and return ``training.json``."""
    import torch

    from train.callbacks import RolloutStats

    config, out = options.config, Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(config.torch_threads)
    spec = options.env.replace(env_options={**config.env, **options.env.env_options})
    venv = _vec_env(options, spec)
    checkpoint = find_checkpoint(options.resume) if options.resume is not None else None
    try:
        model, history, imitation = _start(options, spec, venv, checkpoint)
        start_timesteps = model.num_timesteps
        stats = RolloutStats(out / "history.json", history)
        wall = _learn(options, model, venv, stats, fresh=checkpoint is None)
        model.save(out / "model.zip")
    finally:
        venv.close()
    plot_learning_curve(stats.history, out / "learning_curve.png", spec)
    summary = _summary(options, spec, model, venv, stats.history, start_timesteps=start_timesteps,
                       checkpoint=checkpoint, wall=wall, imitation=imitation)
    (out / "training.json").write_text(dumps(summary, indent=2))
    return summary


def variant_specs(spec: RunSpec, config: TrainConfig) -> list[RunSpec]:
    """``spec`` with each of ``config.env_variants`` on top of its env options (validated), or
    ``[spec]`` without variants: env copy ``k`` runs ``variant_specs(...)[k % len]``."""
    return [spec.replace(env_options={**spec.env_options, **variant})
            for variant in config.env_variants] or [spec]


def _vec_env(options: TrainOptions, spec: RunSpec) -> Any:
    """The ``config.n_copies`` env copies (copy ``k`` with variant ``k``, cyclically): in Ray
    actors (``workers > 1`` or a Ray address), else a :class:`train.vec_env.ParallelVecEnv`."""
    config = options.config
    variants = variant_specs(spec, config)
    factories = [functools.partial(training_env, variants[k % len(variants)],
                                   config.proximity_weight, config.proximity_distance,
                                   config.route_observations)
                 for k in range(config.n_copies)]
    if options.workers > 1 or options.ray_address is not None:
        from train.ray_vec_env import RayVecEnv

        return RayVecEnv(factories, workers=options.workers,
                         ray_address=options.ray_address, success_key="goal_reached")
    from train.vec_env import ParallelVecEnv

    return ParallelVecEnv(factories, subprocess=config.subprocess,
                          success_key="goal_reached")


def _start(options: TrainOptions, spec: RunSpec, venv: Any, checkpoint: Path | None
           ) -> tuple[Any, list[dict[str, Any]], dict[str, Any] | None]:
    """``(model, history rows so far, imitation record)``: a new model (after the imitation
    phase, if configured) or the ``checkpoint``'s, with the run's earlier history."""
    from train.masked_ppo import MaskedPPO

    config, out = options.config, Path(options.out)
    if checkpoint is None:
        model = MaskedPPO("MlpPolicy", venv, seed=options.seed, device="cpu", verbose=0,
                          tensorboard_log=str(out / "tb"), **config.ppo_kwargs())
        model.route_observations = config.route_observations  # saved with the model
        return model, [], _imitate(model, spec, options)
    model = MaskedPPO.load(checkpoint, env=venv, device="cpu", tensorboard_log=str(out / "tb"))
    if bool(getattr(model, "route_observations", False)) != config.route_observations:
        raise ValueError(f"route_observations: the checkpoint {checkpoint} was trained with "
                         f"{not config.route_observations}; resume with the same value")
    venv.seed(options.seed + model.num_timesteps)  # a fresh episode stream
    history = [row for row in _read_history(out / "history.json")
               if row["timesteps"] <= model.num_timesteps]
    return model, history, _previous_imitation(model, config, options.seed, out)


def _learn(options: TrainOptions, model: Any, venv: Any, stats: Any, fresh: bool) -> float:
    """PPO up to ``options.timesteps`` with checkpoints, rollout statistics and the progress
    bar; saves a checkpoint on Ctrl-C. Returns the wall-clock seconds of ``learn``."""
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback

    from train.callbacks import ProgressBar

    config, out = options.config, Path(options.out)
    start_timesteps = model.num_timesteps
    callbacks = CallbackList([
        CheckpointCallback(max(config.checkpoint_freq // venv.num_envs, 1),
                           str(out / "checkpoints"), name_prefix="ppo"),
        stats,
        ProgressBar(start_timesteps + _whole_rollouts(options.timesteps - start_timesteps,
                                                      config.n_steps * venv.num_envs),
                    disable=not options.progress),
    ])
    start = time.perf_counter()
    try:
        model.learn(max(options.timesteps - start_timesteps, 0), callback=callbacks,
                    tb_log_name="ppo", reset_num_timesteps=fresh)
    except KeyboardInterrupt:
        model.save(out / "checkpoints" / f"ppo_{model.num_timesteps}_steps.zip")
        raise
    return time.perf_counter() - start


def _summary(options: TrainOptions, spec: RunSpec, model: Any, venv: Any,
             history: list[dict[str, Any]], *, start_timesteps: int, checkpoint: Path | None,
             wall: float, imitation: dict[str, Any] | None) -> dict[str, Any]:
    """The ``training.json`` record of a finished session."""
    import stable_baselines3
    import torch

    last = next((row for row in reversed(history) if row["goal_rate"] is not None), {})
    return {
        "env": spec.to_dict(),
        "config": options.config.to_dict(),
        "seed": options.seed,
        "timesteps": model.num_timesteps,
        "session_timesteps": model.num_timesteps - start_timesteps,
        "resumed_from": str(checkpoint) if checkpoint else None,
        "wall_time_s": wall,
        "imitation": imitation,
        "total_wall_time_s": wall + (imitation["wall_time_s"] if imitation else 0.0),
        "env_steps": venv.env_steps,
        "agent_steps": venv.agent_steps,
        "env_steps_per_s": venv.env_steps / wall,
        "agent_steps_per_s": venv.agent_steps / wall,
        "final_rollout": last,
        "versions": {"stable_baselines3": stable_baselines3.__version__,
                     "torch": torch.__version__},
    }


def training_env(spec: RunSpec, proximity_weight: float, proximity_distance: float,
                 route_observations: bool = False) -> Any:
    """``spec``'s env, with the proximity shaping of :mod:`train.shaping` when the weight > 0
    and the routed goal observations of :mod:`agents.routed_goals` when asked for."""
    env = spec.make_env()
    if proximity_weight > 0:
        from train.shaping import ProximityPenalty

        env = ProximityPenalty(env, proximity_weight, proximity_distance)
    if route_observations:
        from agents.routed_goals import RoutedGoals

        env = RoutedGoals(env)
    return env


def _imitate(model: Any, spec: RunSpec, options: TrainOptions) -> dict[str, Any] | None:
    """DAgger of MPC-only into ``model`` (:mod:`train.imitation`) when
    ``config.imitation_rounds > 0``; saves ``imitation.zip`` (the clone) and
    ``demonstrations.npz``, and sets up the cloning steps of ``config.bc_coef``.

    With ``workers > 1`` or a ``ray_address`` the episodes run as Ray tasks, at most
    ``workers`` at a time, reserving no CPU: the env copies' actors hold the CPUs but wait
    while the demonstrations are collected."""
    config, seed, out = options.config, options.seed, Path(options.out)
    if config.imitation_rounds == 0:
        return None
    import numpy as np

    from experiments.parallel import Executor
    from train import imitation

    def source(variant: RunSpec) -> imitation.Source:
        # an env and its expert: an expert's MPCs are built for its env
        return lambda: (training_env(variant.replace(filter=None), config.proximity_weight,
                                     config.proximity_distance, config.route_observations),
                        variant.replace(policy="mpc_only").make_policy())

    data, record = imitation.imitate(
        model.policy, [source(variant) for variant in variant_specs(spec, config)],
        config.imitation_rounds, config.imitation_episodes, config.imitation_beta,
        config.bc_epochs, config.bc_batch_size, config.bc_learning_rate, config.gamma, seed,
        executor=Executor(options.workers, options.ray_address, options.progress, task_cpus=0))
    model.save(out / "imitation.zip")
    np.savez_compressed(out / "demonstrations.npz", observations=data.observations,
                        actions=data.actions, returns=data.returns)
    model.set_demonstrations(data.observations, data.actions, config.bc_coef,
                             config.bc_aux_batches, config.bc_batch_size, seed)
    return record


def _previous_imitation(model: Any, config: TrainConfig, seed: int,
                        out: Path) -> dict[str, Any] | None:
    """On resume: the run's earlier imitation record, and its demonstrations for bc_coef."""
    previous = out / "training.json"
    record = json.loads(previous.read_text()).get("imitation") if previous.exists() else None
    demos = out / "demonstrations.npz"
    if demos.exists():
        import numpy as np

        with np.load(demos) as data:
            model.set_demonstrations(data["observations"], data["actions"], config.bc_coef,
                                     config.bc_aux_batches, config.bc_batch_size, seed)
    return record


def find_checkpoint(path: Path) -> Path:
    """``path`` if it is a zip, else the checkpoint with most timesteps in a run directory."""
    path = Path(path)
    if path.is_file():
        return path
    found = sorted(((int(m.group(1)), p) for p in (path / "checkpoints").glob("ppo_*_steps.zip")
                    if (m := _CHECKPOINT.search(p.name))), key=lambda item: item[0])
    if not found:
        raise FileNotFoundError(f"no checkpoint (checkpoints/ppo_<n>_steps.zip) under {path}")
    return found[-1][1]


def plot_learning_curve(history: list[dict[str, Any]], path: Path, spec: RunSpec,
                        window: int = 10) -> None:
    """Mean return and goal/collision (and intervention) rates against SB3 timesteps.

    Each point is the mean over the last ``window`` rollouts (episode-weighted for the
    per-episode figures), as single rollouts finish only tens of agent episodes.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_return, ax_rate) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    for ax, keys in ((ax_return, ("mean_return",)),
                     (ax_rate, ("goal_rate", "collision_rate", "intervention_rate"))):
        for key in keys:
            points = _moving_average(history, key, window)
            if points:
                x, y = zip(*points, strict=True)
                ax.plot(x, y, label=key.replace("_", " "))
        ax.set_xlabel("timesteps (agent slots)")
        ax.grid(alpha=0.3)
    ax_return.set_ylabel("mean agent-episode return")
    ax_rate.set_ylabel("fraction of agent episodes (steps)")
    ax_rate.set_ylim(-0.02, 1.02)
    ax_rate.legend(loc="best")
    title = f"PPO, {spec.n_agents} {spec.model}s, {spec.scenario}"
    title += (f", filter eps={spec.filter.epsilon} ({spec.filter.method})" if spec.filtered
              else ", no filter")
    fig.suptitle(f"{title} — moving average over {window} rollouts")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _moving_average(history: list[dict[str, Any]], key: str,
                    window: int) -> list[tuple[int, float]]:
    """``(timesteps, mean)`` per row; episode figures are weighted by ``agent_episodes``."""
    per_step = key in ("intervention_rate", "mean_correction_norm")
    points = []
    for i, row in enumerate(history):
        recent = [r for r in history[max(0, i - window + 1):i + 1] if r[key] is not None]
        weights = [1.0 if per_step else r["agent_episodes"] for r in recent]
        if recent and sum(weights) > 0:
            value = sum(w * r[key] for w, r in zip(weights, recent, strict=True)) / sum(weights)
            points.append((row["timesteps"], value))
    return points


def _whole_rollouts(timesteps: int, rollout: int) -> int:
    """``timesteps`` (>= 0) rounded up to whole rollouts, where SB3's ``learn`` stops."""
    return -(-max(timesteps, 0) // rollout) * rollout


def _read_history(path: Path) -> list[dict[str, Any]]:
    return json.loads(path.read_text()) if path.exists() else []
