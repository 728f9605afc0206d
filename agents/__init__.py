"""Nominal policies: goal-seeking, PPO-backed and the MPC-only baseline."""

from agents.goal_seeking import GoalSeeking
from agents.mpc_only import MPCOnly
from agents.policy import Policy

__all__ = ["GoalSeeking", "MPCOnly", "Policy"]
