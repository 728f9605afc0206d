"""RLlib recipe: the ``pcc_envs`` PettingZoo env, safety filter inside, as an RLlib multi-agent env.

RLlib (``pip install 'ray[rllib]'``) trains PettingZoo ``ParallelEnv`` s through its
``ParallelPettingZooEnv`` wrapper. :func:`make_env` builds one from a
:class:`agents.run.RunSpec` dict (default: the filtered env), :func:`register` registers it
under :data:`ENV_NAME`, and
:func:`ppo_config` is multi-agent PPO on RLlib's new API stack with one policy shared by every
robot (parameter sharing, as ``pcc train``) and :class:`FilterInfoCallback`, which reads the
filter's per-robot ``info["filter"]`` back into RLlib's metrics::

    import ray
    from train.rllib_env import ppo_config

    ray.init()                                   # or ray.init(address="auto") on a cluster
    algo = ppo_config({"model": "unicycle", "n_agents": 4, "scenario": "random",
                       "env_options": {"max_steps": 200}},
                      num_env_runners=2).build_algo()
    result = algo.train()
    result["env_runners"]["filter_correction_norm"]  # mean ||a_safe - a_nominal|| per robot-step

The env is built inside RLlib's env runners from the registered name, so this module must be
importable there (``pip install -e .`` on every node). Unlike :class:`train.vec_env.ParallelVecEnv`
RLlib does not pad finished robots: an agent leaves its episode when it terminates or
truncates. Importing this module imports RLlib.
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.tune.registry import register_env

from agents.run import RunSpec

ENV_NAME = "pcc_filtered"
SHARED_POLICY = "shared"
DEFAULT_ENV: dict[str, Any] = {"filter": {}}


def make_env(env_config: dict[str, Any] | None = None) -> ParallelPettingZooEnv:
    """``ParallelPettingZooEnv`` around ``RunSpec.from_dict(env_config).make_env()`` (the
    filter at its defaults unless ``env_config`` says ``"filter": None`` or gives its
    fields)."""
    spec = RunSpec.from_dict({**DEFAULT_ENV, **dict(env_config or {})})
    return ParallelPettingZooEnv(spec.make_env())


def register(name: str = ENV_NAME) -> str:
    """Register :func:`make_env` with Ray Tune under ``name`` (returns ``name``)."""
    register_env(name, make_env)
    return name


def shared_policy(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    """The policy mapping of parameter sharing: every robot acts with :data:`SHARED_POLICY`."""
    return SHARED_POLICY


class FilterInfoCallback(RLlibCallback):
    """Logs the safety filter's reports (``info["filter"]`` of every robot-step) as RLlib
    metrics: ``filter_correction_norm`` (mean correction), ``filter_fallback_rate`` (share of
    robot-steps with a fallback action) and ``filter_robot_steps`` (filtered robot-steps per
    episode)."""

    def on_episode_step(self, *, episode: Any, metrics_logger: Any = None,
                        **kwargs: Any) -> None:
        if metrics_logger is None:
            return
        for info in episode.get_infos(-1).values():
            report = info.get("filter") if isinstance(info, dict) else None
            if report is None:
                continue
            metrics_logger.log_value("filter_correction_norm", float(report["correction_norm"]),
                                     reduce="mean")
            metrics_logger.log_value("filter_fallback_rate", float(report["fallback"]),
                                     reduce="mean")

    def on_episode_end(self, *, episode: Any, metrics_logger: Any = None,
                       **kwargs: Any) -> None:
        if metrics_logger is None:
            return
        steps = sum(len(agent_episode) for agent_episode in episode.agent_episodes.values())
        metrics_logger.log_value("filter_robot_steps", steps, reduce="mean")


def ppo_config(env_config: dict[str, Any] | None = None, num_env_runners: int = 1,
               train_batch_size: int = 4000, minibatch_size: int = 128, num_epochs: int = 10,
               seed: int = 0) -> PPOConfig:
    """Multi-agent PPO over :func:`make_env` with one shared policy (see the module)."""
    return (
        PPOConfig()
        .environment(register(), env_config={**DEFAULT_ENV, **dict(env_config or {})})
        .multi_agent(policies={SHARED_POLICY}, policy_mapping_fn=shared_policy)
        .env_runners(num_env_runners=num_env_runners)
        .training(train_batch_size_per_learner=train_batch_size, minibatch_size=minibatch_size,
                  num_epochs=num_epochs)
        .callbacks(FilterInfoCallback)
        .debugging(seed=seed)
    )
