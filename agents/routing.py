"""Routes around static obstacles for the goal-seeking nominal (ground robots).

A safety filter projects one command at a time: it stops a robot that heads into an obstacle,
but it cannot tell it to go around. A nominal that aims straight at a goal behind an obstacle
(or behind two obstacles too close together to pass between under the risk budget) then
turns back towards it after every avoidance and the robot circles in front of the obstacle
until the episode ends. :class:`Route` gives the nominal an aim point on the shortest path
around the obstacles instead.

The path is planned on a grid of the plane (cells of :data:`CELL` m) in which every cell closer
to an obstacle centre than its *keep-out* radius (:func:`pcc_envs.scenarios.obstacle_keep_out`:
robot and obstacle radii plus three standard deviations of the obstacle's position plus
0.1 m, the distance the ``random`` scenario keeps starts and goals from obstacles) is
*blocked*. Steps into blocked cells cost :data:`BLOCKED_COST` times their length instead of
being forbidden, so that a robot already inside a keep-out disc (the filter lets it come
closer) is routed out of it by the shortest way. One Dijkstra search from the goal
(``scipy.sparse.csgraph``) gives every cell's path to it. A robot aims at the goal itself when
the straight segment to it clears every keep-out disc (the nominal then does exactly what it
did without routes), else at the farthest point of its cell's path within :data:`LOOKAHEAD` m
that it sees past the discs, so that heading for it does not cut a corner into one.
Obstacles and goals are static during an episode, so a route is planned once per goal and
obstacle layout. :class:`Router` keeps them for a policy: the goal-seeking nominal and the
MPC-only baseline both aim along its routes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from pcc_envs.predictions import Belief
from pcc_envs.scenarios import obstacle_keep_out

CELL = 0.1  # m, grid spacing
BLOCKED_COST = 100.0  # cost per metre inside a keep-out disc, relative to free space
LOOKAHEAD = 0.8  # m along the path: beyond the distance at which the nominal slows down
BORDER = 1.0  # m of free grid around the obstacles' keep-out discs, the goal and the robot
ROUTES_KEPT = 64  # routes a Router keeps (one per goal and obstacle layout)
_STEPS = np.array([(1, 0), (0, 1), (1, 1), (1, -1)])  # 8-connected grid, each edge once


def segments_clear(starts: np.ndarray, ends: np.ndarray, centres: np.ndarray,
                   keep_out: np.ndarray) -> np.ndarray:
    """Whether each segment ``starts[k] -> ends[k]`` (points ``(K, 2)``) stays out of every
    disc ``(centres (M, 2), keep_out (M,))``: ``(K,)`` bool."""
    starts, ends = np.atleast_2d(starts), np.atleast_2d(ends)
    if len(centres) == 0:
        return np.ones(len(starts), dtype=bool)
    sx, sy = starts[:, 0:1], starts[:, 1:2]  # (K, 1): x and y apart, small arrays are cheaper
    dx, dy = ends[:, 0:1] - sx, ends[:, 1:2] - sy
    rx, ry = centres[:, 0] - sx, centres[:, 1] - sy  # (K, M)
    length2 = dx * dx + dy * dy
    t = np.clip((rx * dx + ry * dy) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    gx, gy = rx - t * dx, ry - t * dy
    return np.all(gx * gx + gy * gy >= keep_out * keep_out, axis=1)


class Route:
    """Shortest paths to one ``goal`` ``(2,)`` around keep-out discs ``(centres (M, 2),
    keep_out (M,))`` on a grid covering ``points`` ``(K, 2)`` (e.g. robot positions) and the
    discs, with :data:`BORDER` m to spare (positions outside it are clamped to its edge)."""

    def __init__(self, goal: np.ndarray, centres: np.ndarray, keep_out: np.ndarray,
                 points: np.ndarray):
        self.goal = np.asarray(goal, dtype=float)[:2]
        self.centres = np.asarray(centres, dtype=float).reshape(-1, 2)
        self.keep_out = np.asarray(keep_out, dtype=float).reshape(-1)
        corners = np.vstack([self.goal[None], np.asarray(points, dtype=float).reshape(-1, 2),
                             self.centres - self.keep_out[:, None],
                             self.centres + self.keep_out[:, None]])
        self.low = corners.min(axis=0) - BORDER
        self.shape = tuple(int(n) + 1 for n in
                           np.ceil((corners.max(axis=0) + BORDER - self.low) / CELL))
        cells = np.stack(np.meshgrid(*(np.arange(n) for n in self.shape), indexing="ij"), -1)
        self._positions = self.low + CELL * cells.reshape(-1, 2)  # (cells, 2) m
        gaps = np.linalg.norm(self._positions[:, None] - self.centres[None], axis=2)
        blocked = (gaps < self.keep_out).any(axis=1) if len(self.centres) else \
            np.zeros(len(self._positions), bool)
        self._distance, self._next = self._search(cells, blocked)

    def contains(self, position: np.ndarray) -> bool:
        """Whether ``position`` ``(2,)`` lies on the grid (else a new route should cover it)."""
        x, y = (float(position[0]) - self.low[0]) / CELL, (float(position[1]) - self.low[1]) / CELL
        return 0.0 <= x <= self.shape[0] - 1 and 0.0 <= y <= self.shape[1] - 1

    def aim(self, position: np.ndarray) -> np.ndarray:
        """The point ``(2,)`` a robot at ``position`` ``(2,)`` should head for: the goal when
        the straight way is clear, else the farthest point of its path within
        :data:`LOOKAHEAD` m (along the path) that it sees without crossing a keep-out disc
        (the path's next cell when it is inside one), moved along its direction to
        :data:`LOOKAHEAD` m from the robot (the goal-seeking speed falls near the aim)."""
        position = np.asarray(position, dtype=float)[:2]
        nodes = [self._index(position)]
        travelled = 0.0
        while travelled < LOOKAHEAD and self._next[nodes[-1]] >= 0:
            following = self._next[nodes[-1]]
            travelled += float(np.linalg.norm(self._positions[following] -
                                              self._positions[nodes[-1]]))
            nodes.append(following)
        points = self._positions[nodes[1:]].copy()
        ends_at_goal = len(points) > 0 and self._next[nodes[-1]] < 0
        if ends_at_goal:
            points[-1] = self.goal  # the path ends at the goal's cell: the goal itself
        points = np.vstack([self.goal[None], points])  # the goal first: straight if clear
        clear = segments_clear(np.tile(position, (len(points), 1)), points, self.centres,
                               self.keep_out)
        seen = np.flatnonzero(clear[1:])
        chosen = 1 + (seen[-1] if len(seen) else 0)
        if clear[0] or len(points) == 1 or (ends_at_goal and chosen == len(points) - 1):
            return self.goal.copy()
        aim = points[chosen]
        offset = aim - position  # stretched to the look-ahead: the nominal slows near its aim
        return position + offset * (LOOKAHEAD / max(float(np.linalg.norm(offset)), 1e-9))

    def path_length(self, position: np.ndarray) -> float:
        """Cost of the grid path from ``position``'s cell to the goal (m, blocked steps
        weighted by :data:`BLOCKED_COST`)."""
        return float(self._distance[self._index(position)])

    def _index(self, position: np.ndarray) -> int:
        i = min(max(round((float(position[0]) - self.low[0]) / CELL), 0), self.shape[0] - 1)
        j = min(max(round((float(position[1]) - self.low[1]) / CELL), 0), self.shape[1] - 1)
        return int(i) * self.shape[1] + int(j)

    def _search(self, cells: np.ndarray, blocked: np.ndarray) -> tuple[np.ndarray, list[int]]:
        """Dijkstra from the goal's cell: every cell's path cost and the next cell towards
        the goal (``-1`` at the goal; a list, walked one cell at a time)."""
        index = np.arange(cells.shape[0] * cells.shape[1]).reshape(self.shape)
        rows, cols, weights = [], [], []
        for step in _STEPS:
            a = index[max(0, -step[0]):self.shape[0] - max(0, step[0]),
                      max(0, -step[1]):self.shape[1] - max(0, step[1])]
            b = index[max(0, step[0]):self.shape[0] + min(0, step[0]),
                      max(0, step[1]):self.shape[1] + min(0, step[1])]
            a, b = a.ravel(), b.ravel()
            length = CELL * float(np.hypot(*step))
            weights.append(length * np.where(blocked[a] | blocked[b], BLOCKED_COST, 1.0))
            rows.append(a)
            cols.append(b)
        n = blocked.size
        graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows),
                                                      np.concatenate(cols))), shape=(n, n))
        goal = self._index(self.goal)
        distance, predecessors = dijkstra(graph.tocsr(), directed=False, indices=goal,
                                          return_predecessors=True)
        return distance, np.where(predecessors < 0, -1, predecessors).tolist()


class Layout(Protocol):
    """What routes read of an env (``env.unwrapped`` of a ``pcc_envs`` env): the robots, their
    beliefs, the static obstacles and the robot radius."""

    robot_radius: float  # m
    agents: Sequence[str]  # robots still moving
    possible_agents: Sequence[str]  # every robot, those that are done included

    def belief(self, agent: str) -> Belief:
        """The robot's belief (mean ``(nx,)``, covariance ``(nx, nx)``)."""
        ...

    def static_obstacles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Believed centres ``(m, d)``, covariances ``(m, d, d)`` and radii ``(m,)``."""
        ...


class Router:
    """The routes of one policy, planned on first use per goal and layout and kept until
    :meth:`reset` (one per episode). A route is planned on a grid that covers the robots when
    its layout first appears, so a router created later in the episode may pick another of
    several equally short paths."""

    def __init__(self) -> None:
        self._routes: dict[bytes, Route] = {}

    def reset(self) -> None:
        """Forget the routes of the last episode (its goals and obstacles)."""
        self._routes.clear()

    def aims(self, base: Layout, means: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Where robots with belief means ``(n, nx)`` head on their routes to ``goals``
        ``(n, d)`` (m) around the static obstacles of ``base`` (the unwrapped env) and the
        robots that are done, which stay where they stopped: the goal where the straight way
        to it clears every keep-out disc, else :meth:`Route.aim` (horizontal coordinates
        replaced, any others kept)."""
        centres, covs, radii = base.static_obstacles()
        live = set(base.agents)
        parked = [base.belief(a) for a in base.possible_agents if a not in live]
        if parked:
            centres = np.vstack([centres, [b.mean[:2] for b in parked]])
            covs = np.vstack([covs[:, :2, :2], [b.cov[:2, :2] for b in parked]])
            radii = np.concatenate([radii, np.full(len(parked), base.robot_radius)])
        if len(centres) == 0:
            return goals
        centres = centres[:, :2]
        keep_out = obstacle_keep_out(base.robot_radius, radii,
                                     np.linalg.eigvalsh(covs[:, :2, :2])[:, -1])
        aims = goals.astype(float).copy()
        blocked = ~segments_clear(means[:, :2], goals[:, :2], centres, keep_out)
        for i in range(len(means)):
            # planned when the layout first appears (its grid covers every robot then), so
            # that a robot's route does not depend on when its way first became blocked
            key = np.concatenate([goals[i, :2], centres.ravel(), keep_out]).tobytes()
            route = self._routes.get(key)
            if route is None or not route.contains(means[i, :2]):
                if len(self._routes) >= ROUTES_KEPT:
                    self._routes.clear()
                route = self._routes[key] = Route(goals[i], centres, keep_out, means[:, :2])
            if blocked[i]:
                aims[i, :2] = route.aim(means[i, :2])
        return aims
