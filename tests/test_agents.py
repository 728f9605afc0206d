"""Nominal policies: GoalSeeking (with the keep-right option) and the MPC-only baseline."""

import numpy as np
import pytest

import pcc_envs
from agents import GoalSeeking, MPCOnly, Policy
from pcc_envs.models import unicycle


def _run(policy, env, seed=0):
    observations, _ = env.reset(seed=seed)
    policy.reset(seed)
    while env.agents:
        actions = policy.act(observations, env)
        assert set(actions) == set(observations)
        for action in actions.values():
            assert action.shape == (env.unwrapped.model.input_dim,)
            assert np.all(np.abs(action) <= 1.0)
        observations, *_ = env.step(actions)
    return env.unwrapped.history()


def test_policies_follow_the_protocol():
    assert isinstance(GoalSeeking(), Policy) and isinstance(MPCOnly(), Policy)


def test_keep_right_aims_right_of_the_goal_and_vanishes_at_it():
    policy = GoalSeeking(keep_right=0.5)
    model = unicycle()
    means = np.array([[0.0, 0.0, 0.0], [2.9, 0.0, 0.0]])
    goals = np.array([[4.0, 0.0], [3.0, 0.0]])
    aim = policy.aim_points(model, means, goals)
    np.testing.assert_allclose(aim[0], [4.0, -0.5])  # heading +x: right is -y
    np.testing.assert_allclose(aim[1], [3.0, -0.025])  # 0.1 m away: 5% of the offset
    with pytest.raises(ValueError):
        GoalSeeking(keep_right=-1.0)


@pytest.mark.parametrize("model", ["unicycle", "quadrotor"])
def test_goal_seeking_reaches_the_goal_alone(model):
    env = pcc_envs.parallel_env(model=model, n_agents=1, scenario="swap")
    history = _run(GoalSeeking(keep_right=0.3), env)
    assert history.reached.all()


def test_mpc_only_swaps_two_unicycles_and_publishes_plans():
    env = pcc_envs.parallel_env(model="unicycle", n_agents=2, scenario="swap")
    policy = MPCOnly(epsilon=0.1)
    observations, _ = env.reset(seed=0)
    policy.act(observations, env)
    plan = policy.last_infos["robot_0"].plan_means
    seen = env.unwrapped.neighbour_predictions("robot_1", 10)[0]
    np.testing.assert_allclose(seen.means, plan)  # published, not yet shifted
    history = _run(policy, env)
    assert history.reached.all() and not history.collided.any()


def test_mpc_only_quadrotor_steps():
    env = pcc_envs.parallel_env(model="quadrotor", n_agents=2, scenario="swap", max_steps=15)
    history = _run(MPCOnly(), env)
    assert not history.collided.any()
    assert np.all(np.isfinite(history.true_positions))


def test_mpc_only_plans_simultaneous_robots_together_with_their_own_numbers():
    # MPCOnly plans all simultaneous robots in one plan_together call; a reference of one
    # plan_to_goal call per robot on its own filters gives the same plans bit for bit
    from safety_filter.filter import SafetyFilter

    together, alone = (pcc_envs.parallel_env(model="unicycle", n_agents=4, scenario="random")
                       for _ in range(2))
    policy = MPCOnly(route_around_obstacles=False)
    observations, _ = together.reset(seed=3)
    alone.reset(seed=3)
    filters = {agent: SafetyFilter.for_env(alone) for agent in alone.possible_agents}
    for _ in range(8):
        actions = policy.act(observations, together)
        reference = {agent: filters[agent].plan_to_goal(
            alone.belief(agent), alone.goal(agent),
            alone.neighbour_predictions(agent, filters[agent].horizon)) for agent in alone.agents}
        for agent, (u, info) in reference.items():
            alone.publish_plan(agent, info.plan_means, info.publish_covs)
            np.testing.assert_array_equal(policy.last_infos[agent].plan_inputs, info.plan_inputs)
            np.testing.assert_array_equal(actions[agent],
                                          np.clip(alone.input_to_action(u), -1.0, 1.0))
        observations, *_ = together.step(actions)
        alone.step(actions)
