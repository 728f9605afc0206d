"""Episode risk budget: make ``epsilon`` a bound on "this robot collides at some step".

The safety filter's chance constraints bound, for the Gaussian beliefs of one solve, the
probability ``P_tj`` that the robot overlaps neighbour ``j`` at the next step ``t + 1``. With
``risk_allocation="episode"`` (:class:`RiskBudget`) ``epsilon`` is instead the probability that
the robot has *any* collision during an episode of ``T`` steps. By Boole's inequality

    P(collision at some step) <= sum_t sum_j P(collision with j at step t + 1)

and, writing ``F_t`` for what the robot knows when it plans step ``t`` (its belief and the
neighbours' predictions), ``P(C_tj) = E[P(C_tj | F_t)]``. The filter keeps a pathwise account
``c_t = sum_j p_tj`` of the believed risk of every executed step (``p_tj`` an upper bound of
``P(C_tj | F_t)``, :func:`step_risk`) and plans step ``t`` with the budget

    b_t = R_t / L_t,        R_t = epsilon - sum_{s < t} min(c_s, b_s)   (remaining budget),

split over the neighbours (:func:`split_budget`) so that every row that holds gives
``c_t <= b_t <= R_t``. ``L_t >= 1`` is the number of steps the robot still expects to plan:
``T - t`` without more knowledge, and ``min(T - t, A_t)`` when the filter knows the robot's
goal, with ``A_t`` (:func:`arrival_steps`) a generous estimate of the steps until the robot is
done (a robot's episode ends at its goal, ``pcc_envs``). Spreading the budget evenly over
``T`` steps would give a robot that finishes early a small fraction of it, exactly where it
needs it: a goal close to an uncertain obstacle or a parked robot can carry more believed risk
per step than ``epsilon / T``, and the robot is then held off its goal for the rest of the
episode. The choice of ``L_t`` does not enter the bound below (any ``b_t <= R_t`` keeps it);
it only decides how the budget is spent: too small an ``A_t`` (a robot that does not arrive
when expected) spends the remainder geometrically, ``R_{t+1} >= (1 - 1 / L_t) R_t``, never
below zero. Then ``sum_t c_t <= epsilon + sum_t max(c_t - b_t, 0)`` on every path
(the second sum, the *excess*, is zero unless a fallback could not keep a step within its
budget; it is reported, :attr:`RiskBudget.excess`), and taking expectations,
``P(collision in the episode) <= epsilon + E[excess]``. The allocation never decreases
while the robot spends less than it is given and ``L_{t+1} <= L_t - 1`` (``c_t <= b_t``
implies ``b_{t+1} >= b_t``), so a plan that is feasible now (e.g. standing still at a constant
risk) stays feasible at the next budget for the same beliefs. That holds for ``T - t`` and
while the robot approaches its goal; a robot that stops approaching it gets a budget that
shrinks by at most the factor ``(1 - c_t / R_t) L_t / L_{t+1}``, and where that leaves no
feasible plan the fallback (:mod:`safety_filter.fallback`) lowers the risk.

Assumptions (the promise is only as good as these): the beliefs are Gaussian and consistent
(the true relative position at ``t + 1`` is distributed as believed given ``F_t``; checked
by the step calibration of ``experiments/calibration.py``); neighbours follow the prediction
the robot planned against for the one step (a neighbour robot re-plans every step, see
``docs/safety_filter.md`` for the measured consistency); the executed step satisfies its
chance constraints (a fallback step that cannot is reported, ``SolveInfo.overspent``, and
its risk beyond the budget is charged as excess, not taken from the later steps' budget).
The bound is a union bound over strongly correlated events (a static obstacle's true
position does not change during an episode), so the true episode risk is usually well below
``epsilon``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import special

from safety_filter import probability

EXACT_TOLERANCE = 1e-6
"""Absolute error of ``collision_probability(method="exact")``; added to its value so that the
accounted risk stays an upper bound of the believed probability."""
_NEGLIGIBLE = 1e-9  # pcc_bound below this is charged as it is (no exact evaluation)
MIN_BUDGET = 1e-9
"""Smallest per-pair probability a chance-constraint row is planned with (an exhausted budget
still gives a valid, very conservative row; such a step may spend up to this much beyond
``epsilon``)."""
OPEN_ENDED_STEPS = 400
"""``T_0`` of an open-ended episode (``episode_steps=None``: the length is not known): every step
is given ``b_t = R_t / T_0``. The remaining budget then shrinks at most geometrically,
``R_{t+1} >= (1 - 1 / T_0) R_t``, so the spent risk stays below ``epsilon`` for episodes of any
length; ``T_0`` is the envs' default ``max_steps``, so an episode of that length gets at least
``1 - 1/e`` of the budget it would get with ``episode_steps`` known."""
ARRIVAL_SLACK = 2.0
"""Factor on the straight-line travel time in :func:`arrival_steps` (detours, waits)."""
SETTLE_TIME = 2.0
"""Seconds added in :func:`arrival_steps` for settling at the goal (under wide beliefs a robot
can hover beside its goal for a while before its true position is within tolerance)."""
GRID_PER_DECADE = 8
"""Per-pair probabilities are rounded *down* to ``10^(i / GRID_PER_DECADE)``: a smaller
probability is still within budget, and the constraint's ``kappa`` tables
(:mod:`safety_filter.constraints`, cached per probability) are reused instead of rebuilt."""


class RiskBudget:
    """Risk account of one robot over one episode (see the module docstring).

    Args:
        epsilon: episode budget in ``(0, 1)``: the allowed probability that the robot has any
            collision in the episode.
        episode_steps: ``T``, the number of control steps the budget is spread over (the
            env's ``max_steps``). Steps beyond ``T`` are planned with all that is left.
            ``None``: the length is not known (:data:`OPEN_ENDED_STEPS`).
    """

    def __init__(self, epsilon: float, episode_steps: int | None):
        if not 0.0 < epsilon < 1.0:
            raise ValueError(f"epsilon must be a probability in (0, 1), got {epsilon!r}")
        if episode_steps is not None and (
            isinstance(episode_steps, bool) or int(episode_steps) != episode_steps
            or episode_steps < 1
        ):
            raise ValueError(
                f"episode_steps must be an integer >= 1 or None, got {episode_steps!r}")
        self.epsilon = float(epsilon)
        self.episode_steps = None if episode_steps is None else int(episode_steps)
        self.reset()

    def reset(self) -> None:
        """Start a new episode: nothing consumed, step 0."""
        self.step = 0
        self.consumed = 0.0
        self.excess = 0.0
        self.steps_left = 0  # L_t of the last allocation
        self._last_allocation = 0.0

    @property
    def remaining(self) -> float:
        """``R_t = epsilon - (consumed - excess)``: the budget left for the coming steps."""
        return self.epsilon - (self.consumed - self.excess)

    def allocation(self, arrival: int | None = None) -> float:
        """The budget ``b_t = R_t / L_t`` of the coming step (at least :data:`MIN_BUDGET`).

        ``L_t = T - t`` (``T_0`` in an open-ended episode), or ``min(T - t, arrival)`` given
        ``arrival`` (>= 1), the steps the robot expects to need until it is done
        (:func:`arrival_steps`; module docstring).
        """
        steps_left = (OPEN_ENDED_STEPS if self.episode_steps is None
                      else max(self.episode_steps - self.step, 1))
        if arrival is not None:
            if isinstance(arrival, bool) or int(arrival) != arrival or arrival < 1:
                raise ValueError(f"arrival must be an integer >= 1 steps, got {arrival!r}")
            steps_left = min(steps_left, int(arrival))
        self.steps_left = steps_left
        self._last_allocation = max(self.remaining / steps_left, MIN_BUDGET)
        return self._last_allocation

    def charge(self, risk: float, budget: float | None = None) -> float:
        """Account the believed risk of the executed step and advance to the next step.

        ``budget``: what the step was allowed (default: the last :meth:`allocation`). Risk
        beyond it is *excess* (a fallback that no plan could keep within budget, e.g. the
        first steps of an episode under a wide initial belief): it is charged to
        :attr:`consumed` and to :attr:`excess`, and not taken from the later steps' budget,
        so the account promises ``P(collision) <= epsilon + excess`` with the excess
        reported instead of starving the rest of the episode. Returns this step's excess.
        """
        risk = float(risk)
        budget = self._last_allocation if budget is None else float(budget)
        excess = max(risk - budget, 0.0)
        self.consumed += risk
        self.excess += excess
        self.step += 1
        return excess


def arrival_steps(distance: float, speed: float, dt: float) -> int:
    """``A = ceil(ARRIVAL_SLACK * distance / (speed dt) + SETTLE_TIME / dt)``: a generous
    estimate of the control steps a robot ``distance`` (m) from its goal needs until it is
    done, at the typical ``speed`` (m/s, ``Kinematics.travel_speed``) and control period
    ``dt`` (s); the ``L_t`` of :class:`RiskBudget` (module docstring)."""
    if not (math.isfinite(distance) and distance >= 0 and speed > 0 and dt > 0):
        raise ValueError(f"need a finite distance >= 0 and speed, dt > 0; got {distance!r}, "
                         f"{speed!r}, {dt!r}")
    return max(math.ceil(ARRIVAL_SLACK * distance / (speed * dt) + SETTLE_TIME / dt), 1)


def split_budget(budget: float | np.ndarray, relevance: np.ndarray,
                 floor_fraction: float = 0.05) -> np.ndarray:
    """Per-neighbour probabilities ``(..., M)`` summing to at most ``budget``.

    Neighbours whose ``relevance`` (an upper estimate of the probability they can reach
    during the plan) is below ``floor_fraction * budget / M`` get that floor; the others share
    the rest equally. Every neighbour keeps a row: a far one whose risk grows unexpectedly is
    still bounded by its floor. Leading axes are independent splits (several robots' steps in
    one call), ``budget`` a number or one per split ``(...)``.
    """
    relevance = np.asarray(relevance, dtype=float)
    m = relevance.shape[-1]
    if m == 0:
        return np.zeros(relevance.shape)
    budget = np.asarray(budget, dtype=float)[..., None]
    floor = floor_fraction * budget / m
    relevant = relevance >= floor
    sharing = np.count_nonzero(relevant, axis=-1)[..., None]
    shares = np.where(relevant, (budget - floor * (m - sharing)) / np.maximum(sharing, 1), floor)
    return grid_floor(np.maximum(shares, MIN_BUDGET))


def grid_floor(probability: np.ndarray) -> np.ndarray:
    """``probability`` rounded down to the grid of :data:`GRID_PER_DECADE` (in ``(0, 1)``)."""
    exponent = np.floor(np.log10(probability) * GRID_PER_DECADE + 1e-9) / GRID_PER_DECADE
    return np.minimum(10.0**exponent, probability)


def halfspace_tail(rel_mean: np.ndarray, cov: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Zhu's half-space bound ``Phi((r - |mu|) / sigma_a)`` (``sigma_a^2 = a^T S a``,
    ``a = mu / |mu|``), a valid upper bound of the overlap probability, vectorised.

    ``rel_mean (..., d)`` relative mean, ``cov (..., d, d)`` relative covariance, ``radius
    (...)`` combined radius; returns ``(...)``.
    """
    dist = np.sqrt(np.add.reduce(rel_mean * rel_mean, axis=-1))  # np.linalg.norm's numbers
    direction = rel_mean / np.maximum(dist, 1e-12)[..., None]
    sigma = np.sqrt(np.maximum(np.einsum("...a,...ab,...b->...", direction, cov, direction),
                               1e-18))
    return special.ndtr((radius - dist) / sigma)


def reach_relevance(
    robot_means: np.ndarray,
    robot_covs: np.ndarray,
    means: np.ndarray,
    covs: np.ndarray,
    radius: np.ndarray,
    inflation: float = 2.0,
) -> np.ndarray:
    """Cheap upper estimate ``(..., M)`` of how much collision probability a neighbour can
    carry.

    ``robot_means (..., N, d)``, ``robot_covs (..., N, d, d)``: the warm start's planned
    steps; ``means (..., M, N, d)``, ``covs (..., M, N, d, d)``: the neighbours'; ``radius
    (..., M)`` combined radii (leading axes: several robots' steps in one call).
    :func:`halfspace_tail` with the relative covariance scaled by ``inflation^2``, maximised
    over the steps; the inflation covers the plan moving during the solve.
    """
    rel = robot_means[..., None, :, :] - means  # (..., M, N, d)
    cov = inflation**2 * (robot_covs[..., None, :, :, :] + covs)
    return halfspace_tail(rel, cov, radius[..., None]).max(axis=-1)


def step_risk(
    robot_mean: np.ndarray,
    robot_cov: np.ndarray,
    means: np.ndarray,
    covs: np.ndarray,
    robot_radius: float | np.ndarray,
    radii: np.ndarray,
) -> np.ndarray:
    """Believed collision probability ``(M,)`` with every neighbour at one step (upper bound).

    ``robot_mean (d,)``, ``robot_cov (d, d)`` (or one per pair, ``(M, d)``, ``(M, d, d)``,
    with ``robot_radius (M,)``: several robots' pairs in one call, each pair's number the
    same); ``means (M, d)``, ``covs (M, d, d)``, ``radii (M,)``. The least of
    ``exact + EXACT_TOLERANCE``, ``pcc_bound`` (what the filter's rows bound) and
    :func:`halfspace_tail`: all are valid upper bounds of the probability under the beliefs.
    The expensive ones are computed only where they can decide the value: ``pcc_bound``
    where the half-space bound is not negligible, and the exact probability (one batched
    evaluation) only where both bounds exceed ``EXACT_TOLERANCE``; where a bound
    ``b <= EXACT_TOLERANCE``, ``exact + EXACT_TOLERANCE >= b`` (the exact value is >= 0), so
    the least of the three is ``b`` without it.
    """
    m = len(radii)
    if m == 0:
        return np.zeros(0)
    rel = robot_mean - means
    radius = robot_radius + np.asarray(radii, dtype=float)
    bound = halfspace_tail(rel, robot_cov + covs, radius)
    close = np.flatnonzero(bound > _NEGLIGIBLE)
    if close.size:
        sym = 0.5 * (covs[close] + np.swapaxes(covs[close], -1, -2))
        own = robot_cov[close] if robot_cov.ndim == 3 else robot_cov
        cov = 0.5 * (own + np.swapaxes(own, -1, -2)) + sym
        pairs = probability.relative_pairs(rel[close], cov, radius[close], (close.size,))
        # pcc_bound = min(ncx2_bound, halfspace_bound): the optimal half-space only where
        # its lower bound does not already put it above the least of the others
        least = np.minimum(bound[close], probability.evaluate(pairs, "ncx2_bound"))
        needed = np.flatnonzero(probability.halfspace_floor(pairs) <= least * (1.0 + 1e-9))
        if needed.size:
            optimal = probability.optimal_halfspace(pairs.take(needed))[1]
            least[needed] = np.minimum(least[needed], optimal)
        undecided = np.flatnonzero(least > EXACT_TOLERANCE)
        if undecided.size:
            exact = probability.evaluate(pairs.take(undecided), "exact")
            least[undecided] = np.minimum(least[undecided], exact + EXACT_TOLERANCE)
        bound[close] = least
    return bound


def plan_risk(
    robot_means: np.ndarray,
    robot_covs: np.ndarray,
    means: np.ndarray,
    covs: np.ndarray,
    robot_radius: float,
    radii: np.ndarray,
) -> np.ndarray:
    """:func:`halfspace_tail` of every (planned step, neighbour) pair ``(..., N, M)``: the risk
    plans ``robot_means (..., N, d)`` (leading axes: several plans), ``robot_covs (N, d, d)``
    run against neighbours ``means (M, N, d)``, ``covs (M, N, d, d)``, ``radii (M,)`` if they
    are followed."""
    rel = robot_means[..., :, None, :] - np.swapaxes(means, 0, 1)  # (..., N, M, d)
    cov = robot_covs[:, None] + np.swapaxes(covs, 0, 1)
    return halfspace_tail(rel, cov, robot_radius + np.asarray(radii)[None])
