"""Collision-probability methods, MPC constraint forms, the CasADi MPC and the safety filter."""
