"""``agents.routing`` and the goal-seeking nominal's routes around static obstacles."""

from typing import Any

import numpy as np
import pytest

import pcc_envs
from agents import GoalSeeking, MPCOnly
from agents.routing import CELL, LOOKAHEAD, Route, Router, segments_clear
from pcc_envs.predictions import Belief
from pcc_envs.scenarios import Scenario, obstacle_keep_out
from safety_filter.wrappers import SafetyFilterWrapper


def _follow(route: Route, start: np.ndarray, step: float = 0.05, limit: int = 400) -> np.ndarray:
    """The positions of a point that moves ``step`` m towards its aim until the goal."""
    path = [np.asarray(start, dtype=float)]
    for _ in range(limit):
        delta = route.aim(path[-1]) - path[-1]
        distance = np.linalg.norm(delta)
        if distance < 1e-9:
            break
        path.append(path[-1] + delta * min(1.0, step / distance))
    return np.array(path)


def test_keep_out_is_the_random_scenarios_clearance():
    assert obstacle_keep_out(0.2, 0.2, 0.01) == pytest.approx(0.2 + 0.2 + 0.3 + 0.1)


def test_segments_clear_against_closed_form_distances():
    centres, keep_out = np.array([[1.0, 0.5]]), np.array([0.51])
    ends = np.array([[2.0, 0.0], [0.4, 0.0], [0.0, 0.0]])  # through, ending before, a point
    np.testing.assert_array_equal(segments_clear(np.zeros((3, 2)), ends, centres, keep_out),
                                  [False, True, True])  # closest distances 0.5, 0.78, 1.12
    np.testing.assert_array_equal(
        segments_clear(np.zeros((1, 2)), ends[:1], centres, np.array([0.49])), [True])
    np.testing.assert_array_equal(
        segments_clear(np.zeros((1, 2)), ends[:1], np.zeros((0, 2)), np.zeros(0)), [True])


def test_route_around_one_disc_has_the_length_of_tangent_arc_tangent():
    start, goal, radius = np.array([-2.0, 0.0]), np.array([2.0, 0.0]), 0.8
    route = Route(goal, np.zeros((1, 2)), np.array([radius]), start[None])
    d = 2.0  # centre distance of start and goal
    exact = 2 * np.sqrt(d**2 - radius**2) + radius * (np.pi - 2 * np.arccos(radius / d))
    # an 8-connected grid path is at most 1 / cos(22.5 deg) - 1 = 8.2 % longer than the curve
    assert exact - CELL <= route.path_length(start) <= 1.085 * exact
    path = _follow(route, start)
    assert np.linalg.norm(path[-1] - goal) < 1e-9
    assert np.min(np.linalg.norm(path, axis=1)) > radius - CELL  # around, not through
    length = np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))
    assert exact - CELL <= length <= 1.085 * exact


def test_route_aims_at_the_goal_when_the_way_is_clear_and_ahead_when_not():
    goal = np.array([3.0, 0.0])
    route = Route(goal, np.array([[1.5, 2.0]]), np.array([0.8]), np.zeros((1, 2)))
    np.testing.assert_array_equal(route.aim(np.zeros(2)), goal)  # the disc is off the line
    blocked = Route(goal, np.array([[1.5, 0.0]]), np.array([0.8]), np.zeros((1, 2)))
    aim = blocked.aim(np.zeros(2))
    assert abs(aim[1]) > 0.2  # it steps aside
    assert np.linalg.norm(aim) == pytest.approx(LOOKAHEAD, abs=2 * CELL)


def test_a_robot_inside_a_keep_out_disc_is_routed_out_and_on():
    goal = np.array([3.0, 0.0])
    route = Route(goal, np.array([[1.5, 0.0], [1.5, 1.1], [1.5, -1.1]]), np.full(3, 0.8),
                  np.array([[1.0, 0.0]]))
    path = _follow(route, np.array([1.0, 0.0]), limit=2000)  # a wall of three discs
    assert np.linalg.norm(path[-1] - goal) < 1e-9
    assert np.max(np.abs(path[:, 1])) > 1.1 + 0.8 - CELL  # it went around the wall's end


def _gap_env(max_steps: int, filtered: bool) -> Any:
    """One unicycle at the origin facing its goal ``(4, 0)``, behind two uncertain obstacles at
    ``(2, +-0.55)``: the 0.7 m gap between them is too narrow for the budget."""
    env = pcc_envs.parallel_env(model="unicycle", n_agents=1, scenario="random", n_obstacles=2,
                                max_steps=max_steps)
    return SafetyFilterWrapper(env, epsilon=0.05, margin=0.0) if filtered else env


def _play_gap(policy: Any, seed: int, max_steps: int = 250) -> tuple[bool, bool, int]:
    """The goal-seeking nominal through the filter, or MPC-only (its own chance constraints)
    on the bare env: (reached, collided, steps)."""
    env = _gap_env(max_steps, filtered=isinstance(policy, GoalSeeking))
    env.reset(seed=seed)
    base = env.unwrapped
    base._true[:] = [[0.0, 0.0, 0.0]]
    base._mean[:] = base._true
    base._goals[:] = [[4.0, 0.0]]
    obstacles = np.array([[2.0, 0.55], [2.0, -0.55]])
    base._scenario = Scenario(base._true.copy(), base._goals.copy(), obstacles,
                              np.array([0.01 * np.eye(2)] * 2), np.array([0.2, 0.2]))
    base._obstacle_true = obstacles.copy()
    base._gaps, base._distance = base._true_gaps()
    policy.reset(seed)
    steps = 0
    while env.agents:
        env.step(policy.act({a: None for a in env.agents}, env))
        steps += 1
    history = base.history()
    return bool(history.reached.all()), bool(history.collided.any()), steps


@pytest.mark.parametrize("seed", [0, 3])
@pytest.mark.parametrize("policy", [GoalSeeking, MPCOnly])
def test_routes_end_the_deadlock_in_front_of_a_gap_too_narrow_for_the_budget(policy, seed):
    # straight at the goal, the filter (or MPC-only's own constraints) stops the robot in
    # front of the gap and the goal pulls it back into it after every avoidance: no goal in 25 s
    assert _play_gap(policy(route_around_obstacles=False), seed=seed) == (False, False, 250)
    reached, collided, steps = _play_gap(policy(route_around_obstacles=True), seed=seed)
    assert reached and not collided and steps < 150  # around the pair: about 11 s


def test_without_obstacles_in_the_way_routes_change_nothing():
    env = pcc_envs.parallel_env(model="unicycle", n_agents=4, scenario="swap")
    observations, _ = env.reset(seed=0)
    routed = GoalSeeking().act(observations, env)
    straight = GoalSeeking(route_around_obstacles=False).act(observations, env)
    for agent in routed:
        np.testing.assert_array_equal(routed[agent], straight[agent])


def test_quadrotors_fly_straight_their_mpc_passes_over_and_under():
    env = pcc_envs.parallel_env(model="quadrotor", n_agents=4, scenario="random", n_obstacles=6)
    observations, _ = env.reset(seed=0)
    routed = GoalSeeking().act(observations, env)
    straight = GoalSeeking(route_around_obstacles=False).act(observations, env)
    for agent in routed:
        np.testing.assert_array_equal(routed[agent], straight[agent])


class _Layout:
    """The part of the env that routes read: robots, beliefs, static obstacles, radius."""

    robot_radius = 0.2
    possible_agents = ["robot_0", "robot_1"]

    def __init__(self, live: list[str]):
        self.agents = live

    def belief(self, agent: str) -> Belief:
        centre = {"robot_0": [0.0, 0.0, 0.0], "robot_1": [1.5, -0.5, 0.0]}[agent]
        return Belief(np.array(centre), 0.0025 * np.eye(3))

    def static_obstacles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array([[1.5, 1.2]]), 0.01 * np.eye(2)[None], np.array([0.2])


def test_robots_that_are_done_are_routed_around_like_obstacles():
    means, goals = np.zeros((1, 3)), np.array([[3.0, 0.0]])
    live = Router().aims(_Layout(["robot_0", "robot_1"]), means, goals)
    np.testing.assert_array_equal(live, goals)  # a moving robot is the filter's business
    parked = Router().aims(_Layout(["robot_0"]), means, goals)
    assert parked[0, 1] > 0.1  # robot_1 stopped 0.5 m right of the way: pass it on the left


@pytest.mark.parametrize("policy", [GoalSeeking, MPCOnly])
def test_route_option_is_checked(policy):
    with pytest.raises(ValueError, match="route_around_obstacles"):
        policy(route_around_obstacles="yes")
