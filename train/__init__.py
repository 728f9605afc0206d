"""Training (stable-baselines3) and experiment scripts behind the ``pcc`` CLI."""
