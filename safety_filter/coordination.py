"""In which order the robots of one env step plan, and whose plans each one sees.

Every robot's filter plans against its neighbours' published plans. ``coordination``
(:class:`~safety_filter.config.FilterConfig`) says which:

* ``"simultaneous"`` -- every robot plans against the plans published at the previous step
  (shifted by one step), as in the paper; all plans are published after everyone planned.
* ``"sequential"`` -- robots plan one after the other in the env's agent order, and each one
  sees the plans of the robots before it *from this step* (the plans they will start on now),
  and the previous step's plans of the robots after it. Of every pair, the robot later in the
  order plans against what the earlier one is about to do, so the two cannot both dodge the
  other's stale plan in the same direction (the reciprocal dance of simultaneous re-planning,
  where two robots keep swerving into each other). It is one pass, no iteration: the cost
  per step is that of ``"simultaneous"``. It is a protocol among the robots of one process
  (or of a fleet that can pass plans along in order within a control period); the robots
  stay decentralised otherwise.

The default is the model's (``RobotModel.default_coordination``): the quadrotor plans
sequentially, the unicycle simultaneously (the set-up its calibration measured).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from pcc_envs.predictions import Neighbour

COORDINATIONS = ("simultaneous", "sequential")


def with_fresh_plans(
    neighbours: Sequence[Neighbour], fresh: Mapping[str, tuple[np.ndarray, np.ndarray]]
) -> list[Neighbour]:
    """``neighbours`` with the robots of ``fresh`` (``{name: (means (N + 1, d), covs
    (N + 1, d, d))}``, plans made this step, index 0 = now) following those plans instead,
    over the same number of steps (padded with their last entry)."""
    result = []
    for neighbour in neighbours:
        plan = fresh.get(neighbour.name)
        if plan is not None:
            means, covs = plan
            index = np.minimum(np.arange(len(neighbour.means)), len(means) - 1)
            neighbour = neighbour._replace(means=means[index], covs=covs[index])
        result.append(neighbour)
    return result


class StepPlans:
    """The plans made so far in one env step, for the robots that plan after them: one per
    step, shared by the robots of that step (:class:`~safety_filter.wrappers.
    SafetyFilterWrapper`, :class:`agents.mpc_only.MPCOnly`)."""

    def __init__(self) -> None:
        self._plans: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def neighbours(self, env: Any, agent: str, horizon: int) -> list[Neighbour]:
        """``env.neighbour_predictions(agent, horizon)`` with this step's plans so far."""
        return with_fresh_plans(env.neighbour_predictions(agent, horizon), self._plans)

    def add(self, agent: str, coordination: str, report: Any) -> None:
        """Record ``agent``'s plan (a ``SolveInfo``'s ``plan_means``/``publish_covs``) for
        those planning after it, if its ``coordination`` is ``"sequential"``."""
        if coordination == "sequential":
            self._plans[agent] = (report.plan_means, report.publish_covs)
