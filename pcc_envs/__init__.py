"""Uncertain unicycles and quadrotors with EKF beliefs: PettingZoo and Gymnasium environments.

``pcc_envs.parallel_env(model=..., n_agents=..., scenario=..., **config)`` is the PettingZoo
``ParallelEnv``; importing the package registers the Gymnasium ids
``pcc_envs/UnicycleNav-v0`` and ``pcc_envs/QuadrotorNav-v0``. See ``docs/environments.md``.
"""

from pcc_envs.config import EnvConfig
from pcc_envs.history import EpisodeHistory
from pcc_envs.models import RobotModel, make_model
from pcc_envs.multi_robot import MultiRobotEnv
from pcc_envs.multi_robot_v0 import parallel_env
from pcc_envs.predictions import Belief, Neighbour
from pcc_envs.single_agent import SingleRobotNavEnv, register_envs

__all__ = [
    "Belief",
    "EnvConfig",
    "EpisodeHistory",
    "MultiRobotEnv",
    "Neighbour",
    "RobotModel",
    "SingleRobotNavEnv",
    "make_model",
    "parallel_env",
]

register_envs()
