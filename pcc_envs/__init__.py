"""Uncertain unicycles and quadrotors with EKF beliefs: PettingZoo and Gymnasium environments."""
