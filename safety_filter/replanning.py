"""The uncertainty of re-planning: how far a robot strays from the plans it published.

A robot publishes its plan (positions ``m_k`` and covariances ``P_k``, ``k = 0..N``) and its
neighbours plan against it: they take its position ``k`` steps after publication to be
``N(m_k, P_k)``. But the robot re-plans at every step, so its belief mean ``k`` steps later is
not ``m_k``: it moves with the measurements (``P_k`` of the filtered prediction is the
covariance *around the future belief mean*, not around ``m_k``) and with every new decision
(in dense traffic, where every robot reacts to the others, the plans change most). A
neighbour's prediction is consistent only if it carries that deviation too:

    true position_k - m_k = (true position_k - mean_k) + (mean_k - m_k),

whose covariance is ``P_k + D_k`` when the two parts are uncorrelated, with
``D_k = E[(mean_k - m_k)(mean_k - m_k)^T]`` the second moment of the *re-planning deviation*
at lag ``k``. :class:`PlanDeviation` measures ``D_k`` online from the robot's own history (its
belief mean now against what every plan of the last ``N`` steps said about now), with
exponential forgetting so that it follows the traffic, and the filter publishes
``P_k + D_k`` (``SolveInfo.publish_covs``). The second moment includes any bias of the
deviation. It is an estimate from the past: a robot whose behaviour changes abruptly is
under-covered for the few steps the estimate needs to catch up.
"""

from __future__ import annotations

import numpy as np

FORGETTING = 0.95
"""Weight per step of the past in :class:`PlanDeviation` (memory of about
``1 / (1 - FORGETTING)`` steps)."""


class PlanDeviation:
    """Re-planning deviation ``D_k`` of one robot, ``k = 0..N`` (see the module docstring).

    Args:
        horizon: ``N``, the plans' number of steps (plans have ``N + 1`` positions).
        position_dim: ``d``.
        forgetting: weight per step of the past, in ``[0, 1)``.

    Call :meth:`update` once per control step, in order, with the belief mean's position and
    the plan the robot publishes at that step.
    """

    def __init__(self, horizon: int, position_dim: int, forgetting: float = FORGETTING):
        if not 0.0 <= forgetting < 1.0:
            raise ValueError(f"forgetting must be in [0, 1), got {forgetting!r}")
        self.horizon = int(horizon)
        self.position_dim = int(position_dim)
        self.forgetting = float(forgetting)
        self.reset()

    def reset(self) -> None:
        """Forget every plan and deviation (episode start)."""
        n, d = self.horizon, self.position_dim
        self._plans = np.zeros((n, n + 1, d))  # the last N published plans, a ring
        self._newest = n - 1  # the ring slot of the newest plan
        self._count = 0  # how many of them are real
        self._moment = np.zeros((n + 1, d, d))  # forgotten sum of e e^T per lag
        self._weight = np.zeros(n + 1)  # forgotten number of samples per lag
        self._lags = np.arange(1, n + 1)

    def update(self, position: np.ndarray, plan_means: np.ndarray) -> None:
        """Measure the deviation of ``position (d,)`` (the belief mean now) from what every
        stored plan predicted for now, then store ``plan_means (N + 1, d)``."""
        n, lags = self.horizon, self._lags
        valid = (lags <= self._count).astype(float)
        # lag l: the plan published l calls ago, at position l
        errors = position[None, :] - self._plans[(self._newest + 1 - lags) % n, lags]  # (N, d)
        # new arrays, rebound: the state is never changed in place, so that a shallow copy of
        # this object is a snapshot of it (SafetyFilter.snapshot)
        moment = self._moment * self.forgetting
        weight = self._weight * self.forgetting
        moment[1:] += valid[:, None, None] * errors[:, :, None] * errors[:, None, :]
        weight[1:] += valid
        plans = self._plans.copy()
        self._newest = (self._newest + 1) % n
        plans[self._newest] = plan_means
        self._moment, self._weight, self._plans = moment, weight, plans
        self._count = min(self._count + 1, n)

    def covariances(self) -> np.ndarray:
        """``D_k`` ``(N + 1, d, d)`` (m^2); zero at lag 0 and where nothing was measured yet."""
        return self._moment / np.maximum(self._weight, 1e-300)[:, None, None]
