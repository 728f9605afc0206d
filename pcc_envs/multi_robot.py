"""The PettingZoo ``ParallelEnv``: uncertain robots with EKF beliefs among uncertain obstacles.

Each step, for every live robot (all at once, vectorised):

1. the action ``a in [-1, 1]^m`` is clipped (components outside are counted) and mapped to the
   physical input ``u = u_low + (a + 1) / 2 (u_high - u_low)``;
2. the ground truth moves: ``x+ = f(x, u) + n``, ``n ~ N(0, process_cov)`` (unicycle heading
   wrapped to ``(-pi, pi]``, quadrotor quaternion renormalised);
3. the pose sensor measures ``z = x+[measurement_indices] + v``, ``v ~ N(0, measurement_cov)``;
4. the EKF predicts with ``u`` and fuses ``z``.

A robot is done when its true position is within ``goal_tolerance`` of its goal (terminated,
reached) or its true sphere overlaps another robot or an obstacle (terminated, collided); all
are truncated at ``max_steps``. A robot that is done leaves ``agents`` (PettingZoo parallel
semantics) but stays in the world, frozen where it is, as an obstacle for the others.

Reward per live robot and step: ``reward_progress * (previous - current true distance to goal)
+ reward_goal * reached - reward_collision * collided - reward_effort * |a|^2`` (``a`` clipped).
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from gymnasium.logger import warn
from pettingzoo import ParallelEnv

from pcc_envs.actions import stack_actions
from pcc_envs.config import EnvConfig, check_seed
from pcc_envs.ekf import ExtendedKalmanFilter
from pcc_envs.history import EpisodeHistory
from pcc_envs.models import RobotModel, make_model
from pcc_envs.observations import ObservationBuilder, observation_size
from pcc_envs.predictions import (
    Belief,
    Neighbour,
    Plan,
    constant_velocity,
    shifted_plan,
)
from pcc_envs.scenarios import Scenario, make_scenario, sample_obstacle_truth

INFO_KEYS = (
    "state",  # true state (nx,)
    "belief_mean",  # EKF mean (nx,)
    "belief_cov",  # EKF covariance (nx, nx)
    "distance_to_goal",  # true distance to the goal (m)
    "min_distance",  # true centre distance to the nearest other robot (m; inf if alone)
    "min_clearance",  # least true surface gap to any robot or obstacle (m; < 0 = collision)
    "collided",  # ground-truth collision happened (bool)
    "goal_reached",  # goal reached (bool)
    "action_clipped",  # action components clipped to [-1, 1] this step
    "action_clipped_total",  # ... since reset
)


def _psd_sqrt(cov: np.ndarray) -> np.ndarray:
    """Matrices ``S`` with ``S S^T = cov`` for positive semi-definite ``cov`` ``(..., n, n)``."""
    values, vectors = np.linalg.eigh(cov)
    return vectors * np.sqrt(np.maximum(values, 0.0))[..., None, :]


class MultiRobotEnv(ParallelEnv):
    """Multi-robot navigation under motion and sensing uncertainty (see the module docstring).

    Construct through :func:`pcc_envs.multi_robot_v0.parallel_env`. Agents are named
    ``robot_0 ... robot_{n-1}``. The accessors ``model``, ``robot_radius``, ``dt``,
    ``action_to_input``, ``input_to_action``, ``belief``, ``goal``, ``neighbour_predictions`` and
    ``publish_plan`` are the contract the safety filter relies on (``docs/architecture.md``).
    """

    metadata = {
        "name": "pcc_multi_robot_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(self, config: EnvConfig):
        self.config = config
        self.render_mode = config.render_mode
        self.model: RobotModel = make_model(config.model, dt=config.dt, **config.model_options)
        self.robot_radius: float = config.robot_radius
        self.dt: float = config.dt
        n = config.n_agents
        self.possible_agents = [f"robot_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        self._process_cov = config.process_cov()
        self._ekf = ExtendedKalmanFilter(self.model, self._process_cov, config.measurement_cov())
        self._process_sqrt = _psd_sqrt(self._process_cov)
        self._measurement_sqrt = _psd_sqrt(self._ekf.measurement_cov)
        self._initial_cov = self._initial_belief_cov()
        self._diagonal = (np.arange(n), np.arange(n))
        self._measured = np.array(self.model.measurement_indices)
        size = observation_size(config.model, config.k_nearest)
        m = self.model.input_dim
        self.observation_spaces = {
            a: spaces.Box(-np.inf, np.inf, (size,), np.float32) for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, (m,), np.float32) for a in self.possible_agents
        }
        state_size = n * self.model.state_dim + config.obstacle_count * self.model.position_dim
        self.state_space = spaces.Box(-np.inf, np.inf, (state_size,), np.float32)
        self._rng = np.random.default_rng()
        self._renderer = None
        self._scenario: Scenario | None = None

    # ---------------------------------------------------------------- PettingZoo API
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start an episode; every random draw comes from ``numpy.random.default_rng(seed)``
        (``seed`` an integer >= 0, or ``None``: continue the current stream)."""
        if seed is not None:
            check_seed(seed)
            self._rng = np.random.default_rng(seed)
        rng, n = self._rng, self.config.n_agents
        scenario = make_scenario(self.config, rng)
        self._scenario = scenario
        self._obstacle_true = sample_obstacle_truth(scenario, self.robot_radius, rng)
        self._gap_radius = self.robot_radius + np.concatenate(
            [np.full(n, self.robot_radius), scenario.obstacle_radii]
        )
        self._true = scenario.starts.copy()
        self._cov = self._localised_cov(self._true)
        error = np.einsum("nij,nj->ni", _psd_sqrt(self._cov), rng.standard_normal(self._true.shape))
        self._mean = self._ekf.normalise(self._true + error)
        self._goals = scenario.goals.copy()
        self._active = np.ones(n, dtype=bool)
        self._reached = np.zeros(n, dtype=bool)
        self._collided = np.zeros(n, dtype=bool)
        self._speeds = np.zeros(n)
        self._clipped = np.zeros(n, dtype=int)
        self._clipped_total = np.zeros(n, dtype=int)
        self._step_count = 0
        self._plans: dict[str, Plan] = {}
        self._predicted: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._record: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._observe = ObservationBuilder(
            self.config.model,
            self.robot_radius,
            self._goals,
            scenario.obstacle_means,
            scenario.obstacle_covs,
            scenario.obstacle_radii,
            self.config.k_nearest,
        )
        self._gaps, self._distance = self._true_gaps()
        self._record_step()
        self.agents = self.possible_agents[:]
        if self.render_mode == "human":
            self.render()
        return self._observations(self.agents), self._infos(self.agents)

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        """Advance all live robots by one control period ``dt`` (see the module docstring).

        ``actions`` must hold one finite action of shape ``(m,)`` for every live agent
        (:func:`pcc_envs.actions.check_action`: a ``ValueError`` naming the agent otherwise);
        actions of agents that are already done are ignored.
        """
        if self._scenario is None:
            raise RuntimeError("call reset() before step()")
        live_agents = list(self.agents)
        if not live_agents:
            return {}, {}, {}, {}, {}
        index = np.array([self._index[a] for a in live_agents], dtype=int)
        # a slice (views, no copies) in the common case that every robot is live
        live = slice(None) if len(index) == self.config.n_agents else index
        requested = stack_actions(actions, live_agents, self._index, self.model.input_dim)
        action = np.clip(requested, -1.0, 1.0)
        self._clipped[:] = 0
        self._clipped[live] = np.count_nonzero(action != requested, axis=1)
        self._clipped_total[live] += self._clipped[live]
        u = self.action_to_input(action)
        self._advance(live, u)

        previous = self._distance[live]
        self._gaps, self._distance = self._true_gaps()
        collided = np.any(self._gaps[live] < 0.0, axis=1)
        reached = (self._distance[live] < self.config.goal_tolerance) & ~collided
        self._collided[live] |= collided
        self._reached[live] |= reached
        done = collided | reached
        self._active[index[done]] = False
        self._speeds[index[done]] = 0.0
        self._plans = {a: p for a, p in self._plans.items() if self._active[self._index[a]]}
        self._record_step()

        c = self.config
        reward = (
            c.reward_progress * (previous - self._distance[live])
            + c.reward_goal * reached
            - c.reward_collision * collided
            - c.reward_effort * np.sum(action**2, axis=1)
        )
        truncated = self._step_count >= c.max_steps
        observations = self._observations(live_agents)
        infos = self._infos(live_agents)
        rewards = dict(zip(live_agents, reward.tolist(), strict=True))
        terminations = dict(zip(live_agents, done.tolist(), strict=True))
        truncations = dict.fromkeys(live_agents, bool(truncated))
        self.agents = (
            [] if truncated else [a for a, t in zip(live_agents, done, strict=True) if not t]
        )
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Global ground truth: all true robot states, then true obstacle centres (float32,
        in ``state_space``)."""
        if self._scenario is None:
            raise RuntimeError("call reset() before state()")
        return np.concatenate([self._true.ravel(), self._obstacle_true.ravel()]).astype(np.float32)

    def render(self) -> np.ndarray | None:
        """An ``(H, W, 3)`` uint8 frame (``rgb_array``), or draw in a window (``human``)."""
        if self.render_mode is None:
            warn("render() called without render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if self._renderer is None:
            from pcc_envs.rendering import Renderer

            self._renderer = Renderer(
                self.config.model, self.render_mode, self.metadata["render_fps"]
            )
        return self._renderer.render(self.history())

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---------------------------------------------------------------- accessors
    def action_to_input(self, action: np.ndarray) -> np.ndarray:
        """Physical input ``u_low + (a + 1) / 2 (u_high - u_low)`` of actions ``(..., m)``."""
        low, high = self.model.u_low, self.model.u_high
        return low + (np.asarray(action, dtype=float) + 1.0) * (0.5 * (high - low))

    def input_to_action(self, u: np.ndarray) -> np.ndarray:
        """Normalised action ``2 (u - u_low) / (u_high - u_low) - 1`` of inputs ``(..., m)``."""
        low, high = self.model.u_low, self.model.u_high
        return 2.0 * (np.asarray(u, dtype=float) - low) / (high - low) - 1.0

    def belief(self, agent: str) -> Belief:
        """The EKF belief (copies) of ``agent``: mean ``(nx,)``, covariance ``(nx, nx)``."""
        i = self._agent_index(agent)
        return Belief(self._mean[i].copy(), self._cov[i].copy())

    def goal(self, agent: str) -> np.ndarray:
        """Goal position ``(d,)`` of ``agent`` (world frame, m)."""
        return self._goals[self._agent_index(agent)].copy()

    def static_obstacles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The believed static obstacles (copies): centre means ``(m, d)`` (m), their
        covariances ``(m, d, d)`` (m^2) and radii ``(m,)`` (m)."""
        s = self._scenario
        if s is None:
            raise RuntimeError("call reset() before static_obstacles()")
        return s.obstacle_means.copy(), s.obstacle_covs.copy(), s.obstacle_radii.copy()

    def publish_plan(self, agent: str, means: np.ndarray, covs: np.ndarray) -> None:
        """Publish ``agent``'s predicted positions ``(N + 1, d)`` and covariances ``(N + 1, d, d)``.

        Index 0 is the current step. Others then see this plan, shifted by the steps elapsed,
        in :meth:`neighbour_predictions`. Plans are cleared on ``reset`` and when the robot is
        done.
        """
        i = self._agent_index(agent)
        d = self.model.position_dim
        means = np.array(means, dtype=float)
        covs = np.array(covs, dtype=float)
        if means.ndim != 2 or means.shape[1] != d or covs.shape != means.shape + (d,):
            raise ValueError(
                f"publish_plan: need means (N+1, {d}) and covs (N+1, {d}, {d}); "
                f"got {means.shape} and {covs.shape}"
            )
        if not (np.all(np.isfinite(means)) and np.all(np.isfinite(covs))):
            raise ValueError("publish_plan: means and covs must be finite")
        if self._active[i]:
            self._plans[agent] = Plan(self._step_count, means, covs)

    def neighbour_predictions(self, agent: str, horizon: int) -> list[Neighbour]:
        """Every other robot and every static obstacle over ``horizon`` steps (index 0 = now).

        Robots with a published plan follow it (shifted, padded with its last entry); others
        are predicted at constant velocity with growing covariance
        (:mod:`pcc_envs.predictions`); robots that are done and obstacles stay put with
        constant covariance.
        """
        i = self._agent_index(agent)
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
            raise ValueError(f"horizon: must be an integer >= 0, got {horizon!r}")
        others = [j for j in range(self.config.n_agents) if j != i]
        result = []
        for j in others:
            name = self.possible_agents[j]
            if name in self._plans:
                means, covs = shifted_plan(self._plans[name], self._step_count, horizon)
            else:
                cv_means, cv_covs = self._constant_velocity(horizon)
                means, covs = cv_means[j].copy(), cv_covs[j].copy()
            result.append(Neighbour(name, "robot", self.robot_radius, means, covs))
        s = self._scenario
        for k in range(len(s.obstacle_radii)):
            result.append(
                Neighbour(
                    f"obstacle_{k}",
                    "obstacle",
                    float(s.obstacle_radii[k]),
                    np.repeat(s.obstacle_means[k][None], horizon + 1, axis=0),
                    np.repeat(s.obstacle_covs[k][None], horizon + 1, axis=0),
                )
            )
        return result

    def history(self) -> EpisodeHistory:
        """The episode so far (for :func:`pcc_envs.rendering.plot_trajectories`)."""
        true, means, covs = (np.stack(x) for x in zip(*self._record, strict=True))
        s = self._scenario
        return EpisodeHistory(
            model=self.config.model,
            dt=self.dt,
            robot_radius=self.robot_radius,
            names=tuple(self.possible_agents),
            true_positions=true,
            belief_means=means,
            belief_covs=covs,
            goals=self._goals.copy(),
            obstacle_means=s.obstacle_means.copy(),
            obstacle_covs=s.obstacle_covs.copy(),
            obstacle_radii=s.obstacle_radii.copy(),
            obstacle_true=self._obstacle_true.copy(),
            collided=self._collided.copy(),
            reached=self._reached.copy(),
        )

    # ---------------------------------------------------------------- internals
    def _agent_index(self, agent: str) -> int:
        try:
            return self._index[agent]
        except KeyError:
            raise ValueError(
                f"unknown agent {agent!r}; agents are {self.possible_agents}"
            ) from None

    def _localised_cov(self, starts: np.ndarray) -> np.ndarray:
        """Initial belief covariances ``(n, nx, nx)``: ``P0`` fused with
        ``initial_measurements - 1`` further measurements at rest at ``starts`` (EKF predict with
        the model's come-to-rest input, then update). The initial mean error is drawn from it,
        so the belief is consistent."""
        cov = np.broadcast_to(self._initial_cov, (len(starts),) + self._initial_cov.shape).copy()
        if self.config.initial_measurements > 1:
            rest = self.model.kinematics.level_out_inputs(self.model, starts)
            at_rest = starts[:, self._measured]
            for _ in range(self.config.initial_measurements - 1):
                _, cov = self._ekf.predict(starts, cov, rest)
                _, cov = self._ekf.update(starts, cov, at_rest)
        return cov

    def _initial_belief_cov(self) -> np.ndarray:
        """``P0``: the measurement covariance on measured states, else the velocity variance."""
        nx = self.model.state_dim
        cov = np.diag(np.full(nx, self.config.initial_velocity_variance))
        index = list(self.model.measurement_indices)
        cov[np.ix_(index, index)] = self.config.measurement_cov()
        return cov

    def _advance(self, live: np.ndarray | slice, u: np.ndarray) -> None:
        """Truth, measurement and EKF for the robots selected by ``live`` (inputs ``u``)."""
        model, nx = self.model, self.model.state_dim
        white = self._rng.standard_normal((len(u), nx + model.measurement_dim))
        true = model.step_batch(self._true[live], u) + white[:, :nx] @ self._process_sqrt.T
        self._true[live] = true = self._ekf.normalise(true)  # wrap heading, unit quaternion
        z = true[:, self._measured] + white[:, nx:] @ self._measurement_sqrt.T
        mean, cov = self._ekf.predict(self._mean[live], self._cov[live], u)
        self._mean[live], self._cov[live] = self._ekf.update(mean, cov, z)
        self._speeds[live] = u[:, 0]
        self._step_count += 1
        self._predicted = {}

    def _true_gaps(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth surface gaps (m) ``(n, n + m)`` from each robot to every other robot
        (columns ``0..n-1``, ``inf`` on the diagonal) and every obstacle (``< 0``: collision),
        and the true distances to the goals ``(n,)`` (m)."""
        positions = self._true[:, : self.model.position_dim]
        points = np.concatenate([positions, self._obstacle_true, self._goals])
        relative = points[None, :, :] - positions[:, None, :]
        distance = np.sqrt(np.einsum("ijk,ijk->ij", relative, relative))
        n = len(positions)
        gaps = distance[:, : n + len(self._obstacle_true)] - self._gap_radius
        gaps[self._diagonal] = np.inf
        return gaps, distance[self._diagonal[0], -n + self._diagonal[0]]

    def _constant_velocity(self, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Every robot's constant-velocity prediction over ``horizon`` steps (means
        ``(n, horizon + 1, d)``, covariances ``(n, horizon + 1, d, d)``; done robots stay put),
        computed once per env step and horizon: every robot without a plan is predicted the
        same way for each robot that asks."""
        if horizon not in self._predicted:
            d = self.model.position_dim
            means, moving = self._mean, self._active
            jac = self.model.kinematics.position_velocity_map(means, self._speeds, moving)
            jac_t = np.swapaxes(jac, 1, 2)
            joint_cov = jac @ self._cov @ jac_t
            joint_process = jac @ self._process_cov @ jac_t
            joint_process[~moving] = 0.0
            vel = self.model.kinematics.velocities(means, self._speeds) * moving[:, None]
            self._predicted[horizon] = constant_velocity(means[:, :d], vel, joint_cov,
                                                         joint_process, self.dt, horizon)
        return self._predicted[horizon]

    def _observations(self, agents: list[str]) -> dict[str, np.ndarray]:
        obs = self._observe(
            self._mean, self._cov, self.model.kinematics.velocities(self._mean, self._speeds)
        )
        return {a: obs[self._index[a]] for a in agents}

    def _infos(self, agents: list[str]) -> dict[str, dict]:
        rows = np.array([self._index[a] for a in agents], dtype=int)
        gaps = self._gaps[rows]
        columns = zip(
            self._true[rows],
            self._mean[rows],
            self._cov[rows],
            self._distance[rows].tolist(),
            (gaps[:, : self.config.n_agents].min(axis=1) + 2 * self.robot_radius).tolist(),
            gaps.min(axis=1).tolist(),
            self._collided[rows].tolist(),
            self._reached[rows].tolist(),
            self._clipped[rows].tolist(),
            self._clipped_total[rows].tolist(),
            strict=True,
        )
        infos = {}
        for agent, values in zip(agents, columns, strict=True):
            infos[agent] = dict(zip(INFO_KEYS, values, strict=True))
        return infos

    def _record_step(self) -> None:
        d = self.model.position_dim
        self._record.append(
            (self._true[:, :d].copy(), self._mean[:, :d].copy(), self._cov[:, :d, :d].copy())
        )
