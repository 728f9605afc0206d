"""Nominal policies: goal-seeking, PPO-backed and the MPC-only baseline."""
