"""Version 0 of the multi-robot environment, in PettingZoo's versioned-module style.

``parallel_env(model="unicycle", n_agents=None, scenario="swap", **config)`` builds the
:class:`~pcc_envs.multi_robot.MultiRobotEnv` from validated :class:`~pcc_envs.config.EnvConfig`
fields; ``env(...)`` is the same environment through PettingZoo's AEC conversion. Both take
PettingZoo's ``max_cycles`` as an alias of ``max_steps`` (so ``pettingzoo.test.max_cycles_test``
runs on this module).
"""

from __future__ import annotations

from pettingzoo.utils import parallel_to_aec
from pettingzoo.utils.env import AECEnv

from pcc_envs.config import make_config
from pcc_envs.multi_robot import MultiRobotEnv


def parallel_env(
    model: str = "unicycle", n_agents: int | None = None, scenario: str = "swap", **config
) -> MultiRobotEnv:
    """The PettingZoo ``ParallelEnv``; ``config`` takes any other ``EnvConfig`` field (and
    ``max_cycles``, the alias of ``max_steps``).

    Raises:
        ValueError: naming the field, on an unknown or invalid configuration value.
    """
    return MultiRobotEnv(make_config(model=model, n_agents=n_agents, scenario=scenario, **config))


def env(**kwargs) -> AECEnv:
    """The same environment as a PettingZoo ``AECEnv`` (agents act in turn)."""
    return parallel_to_aec(parallel_env(**kwargs))
