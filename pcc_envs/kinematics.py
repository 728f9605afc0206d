"""What differs between robot models beyond ``x_next = f(x, u)``, one class per model.

A :class:`Kinematics` object (``RobotModel.kinematics``, or :func:`kinematics` by model name,
without building the CasADi model) answers every model-specific question the envs, the filter
and the scripted controllers ask -- default sensor and process noise, body frames, world
velocities, initial states, the state-to-(position, velocity) map of the constant-velocity
predictions, normalisation of means, the observation's pose features and the MPC's goal
reference, the scripted goal-seeking and level-out controllers -- so that no other module
branches on the model's name (as VMAS puts model behaviour on its ``Dynamics`` classes).

States: unicycle ``(x, y, theta)``; quadrotor ``(p (3), q (4) = (w, x, y, z), v (3))``. The body
frame of a unicycle is the planar rotation by ``theta``, that of a quadrotor ``R(q)``; a world
vector ``v`` is ``R^T v`` in the body frame. Units: m, s, rad.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

GRAVITY = 9.8066  # m/s^2, the value used by RPG-MPC and the paper
_DEG2 = (np.pi / 180) ** 2  # rad^2 per deg^2

# quadrotor PD loop (s^-2, s^-1, m, m/s^2, s^-1); see RigidBodyKinematics.goal_seeking_inputs
_KP, _KD = 1.0, 1.8  # far from the goal
_KP_NEAR, _FORCE_NEAR = 16.0, 2.0  # stiffness near the goal and where it saturates
_KD_NEAR, _DAMPING_RADIUS = 5.0, 0.5  # velocity gain at the goal, ramp radius
_ACCEL_MAX = 4.0
_TRAVEL_SPEED = 1.0  # m/s, a low typical speed of the goal-seeker (travel_speed)
_ATTITUDE_GAIN = 10.0
# quadrotor altitude escape (m, s^-2, s^-1, m/s^2); see RigidBodyKinematics.escape_laws
_ESCAPE_ALTITUDE = 0.8
_ESCAPE_KP, _ESCAPE_KD = 16.0, 8.0
_ESCAPE_ACCEL_MAX = 7.0
# weight of the quadrotor's come-to-rest continuation relative to the first input's projection
_CONTINUATION_SCALE = 0.01


class Continuation(NamedTuple):
    """The safety filter's plan after its first input (:meth:`Kinematics.filter_continuation`).

    Attributes:
        inputs: input reference ``(nu,)`` of planned steps ``1..N-1`` (physical units).
        input_scale: factor on those inputs' weights (the filter's plan weight times the
            action-unit metric).
        states: state reference ``(nx,)`` of planned states ``2..N``.
        state_weights: their diagonal weights ``(nx,)``.
    """

    inputs: np.ndarray
    input_scale: float
    states: np.ndarray
    state_weights: np.ndarray


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to ``(-pi, pi]`` (rad)."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


class Kinematics:
    """The model-specific geometry of one robot model (batched over ``n`` robots).

    Attributes:
        position_dim: ``d``, 2 (planar) or 3.
        state_dim: ``nx``.
        pose_size: length of the observation's ``own_state`` block (:meth:`pose_features`).
        turns_in_place: input 0 is a forward speed and input 1 a yaw rate, so that the robot
            can turn without moving (the safety filter's turn-away recovery).
        drives_around_obstacles: the robot moves in the plane of the obstacles and passes one
            only by going around it (a ground robot); the goal-seeking nominal then aims along
            a route around them (:mod:`agents.routing`). A quadrotor can also pass over or
            under an obstacle, which its MPC finds itself.
        view_panels: panels of a trajectory picture (x-y; quadrotors add a side view).
        measurement_noise: default variances ``(nz,)`` of the pose sensor, one per measured
            state (``RobotModel.measurement_indices``); :class:`pcc_envs.config.EnvConfig`'s
            default ``measurement_noise``.
        process_noise: default process-noise variances ``(nx,)`` per control period
            (``EnvConfig``'s default ``process_noise``).
    """

    position_dim: int
    state_dim: int
    pose_size: int
    turns_in_place: bool = False
    drives_around_obstacles: bool = False
    view_panels: int = 1
    measurement_noise: tuple[float, ...]
    process_noise: tuple[float, ...]

    @property
    def measurement_dim(self) -> int:
        """``nz``, the number of measured state components."""
        return len(self.measurement_noise)

    def body_rotations(self, states: np.ndarray) -> np.ndarray:
        """Rotation matrices body -> world ``(n, d, d)`` of states ``(n, nx)``."""
        raise NotImplementedError

    def world_to_body(self, states: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        """World-frame vectors ``(n, ..., d)`` of robots with states ``(n, nx)`` in body frames."""
        return np.einsum("nji,n...j->n...i", self.body_rotations(states), vectors)

    def velocities(self, states: np.ndarray, speeds: np.ndarray) -> np.ndarray:
        """World-frame velocities ``(n, d)`` (m/s); ``speeds (n,)`` is the last applied forward
        speed, for models whose state has no velocity."""
        raise NotImplementedError

    def initial_states(self, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """States ``(n, nx)`` at rest at ``positions (n, d)`` facing ``goals (n, d)``."""
        raise NotImplementedError

    def position_velocity_map(
        self, means: np.ndarray, speeds: np.ndarray, moving: np.ndarray
    ) -> np.ndarray:
        """Linear map ``J (n, 2d, nx)`` from a state perturbation to the ``(p, v)`` one (rows of
        robots that are not ``moving`` map to zero velocity)."""
        n, d = len(means), self.position_dim
        jac = np.zeros((n, 2 * d, self.state_dim))
        jac[:, np.arange(d), np.arange(d)] = 1.0
        self._velocity_rows(jac[:, d:], means, speeds)
        jac[~moving, d:] = 0.0
        return jac

    def _velocity_rows(self, rows: np.ndarray, means: np.ndarray, speeds: np.ndarray) -> None:
        raise NotImplementedError

    def normalise(self, means: np.ndarray) -> np.ndarray:
        """Means ``(n, nx)`` made valid states in place (angles wrapped, unit quaternions)."""
        return means

    def pose_features(self, means: np.ndarray) -> np.ndarray:
        """The observation's ``own_state`` block ``(n, pose_size)`` of belief means."""
        raise NotImplementedError

    def goal_seeking_inputs(self, model: Any, means: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Scripted inputs ``(n, nu)`` of ``model`` (a ``RobotModel``, for its bounds) driving
        robots with belief means ``(n, nx)`` to goals ``(n, d)``; no collision avoidance."""
        raise NotImplementedError

    def travel_speed(self, model: Any) -> float:
        """A typical speed (m/s) of a robot driving to its goal, on the low side: the safety
        filter's episode budget estimates from it how many steps a robot has left before it is
        done (:func:`safety_filter.risk.arrival_steps`)."""
        raise NotImplementedError

    def level_out_inputs(self, model: Any, means: np.ndarray) -> np.ndarray:
        """Recovery inputs ``(n, nu)``: come to rest (and level) from belief means."""
        return np.tile(model.fallback_input, (len(means), 1))

    def filter_continuation(self, model: Any, u_nominal: np.ndarray) -> Continuation:
        """What the safety filter's plan is pulled towards after its first input.

        The filter projects the first input onto the safe set; the planned steps ``1..N-1``
        are the robot's certificate that it can go on safely and the prediction it publishes.
        Default: hold the nominal input at full plan weight, no state term (a unicycle holding
        ``(v, omega)`` drives a constant arc, a faithful continuation).
        """
        zeros = np.zeros(self.state_dim)
        return Continuation(np.asarray(u_nominal, dtype=float), 1.0, zeros, zeros)

    def escape_laws(self, model: Any, mean: np.ndarray) -> dict[str, Callable[[np.ndarray],
                                                                           np.ndarray]]:
        """Closed-loop laws ``means (n, nx) -> inputs (n, nu)`` of the model's escape
        manoeuvres from belief mean ``mean (nx,)``, by name: extra candidates of the safety
        filter's fallback (:mod:`safety_filter.fallback`), which applies one only where it
        runs less believed risk than the others. Default: none."""
        return {}

    def stop_and_escape_law(self, model: Any, mean: np.ndarray
                            ) -> tuple[tuple[str, ...], Callable[[np.ndarray], np.ndarray]]:
        """The stop (:meth:`level_out_inputs`) and the escape manoeuvres
        (:meth:`escape_laws`) from belief mean ``mean (nx,)`` as one closed-loop law over
        rows, so that the fallback rolls them all out in one pass: ``(names, law)``, where
        ``law`` maps means ``(len(names), nx)`` to inputs ``(len(names), nu)``, row ``0``
        following the stop (``names[0]`` is ``model.stop_action``) and row ``i`` the escape
        ``names[i]``, each row the numbers of its own law. Default: every row by its own law."""
        escapes = self.escape_laws(model, mean)
        laws = [functools.partial(self.level_out_inputs, model), *escapes.values()]

        def law(means: np.ndarray) -> np.ndarray:
            return np.concatenate([one(means[i:i + 1]) for i, one in enumerate(laws)])

        return (model.stop_action, *escapes), law

    def goal_reference(self, goal: np.ndarray, weight: float) -> tuple[np.ndarray, np.ndarray]:
        """State reference and weights ``(nx,)`` of the MPC's goal-tracking cost: the goal
        position at ``weight``, plus whatever else the model needs to settle there."""
        d = self.position_dim
        x_ref, x_weight = np.zeros(self.state_dim), np.zeros(self.state_dim)
        x_ref[:d], x_weight[:d] = goal, weight
        return x_ref, x_weight


class PlanarKinematics(Kinematics):
    """The unicycle: pose ``(x, y, theta)``, forward speed from the last input.

    Noise: the paper's measurement ``diag(0.02 m^2, 0.02 m^2, 1.2 deg^2)``; process
    ``diag(1e-4 m^2, 1e-4 m^2, 3e-4 rad^2)`` (1 cm and 1 deg per step).
    """

    position_dim, state_dim, pose_size = 2, 3, 4
    turns_in_place = True
    drives_around_obstacles = True
    measurement_noise = (0.02, 0.02, 1.2 * _DEG2)
    process_noise = (1e-4, 1e-4, 3e-4)

    def body_rotations(self, states: np.ndarray) -> np.ndarray:
        c, s = np.cos(states[:, 2]), np.sin(states[:, 2])
        return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)

    def world_to_body(self, states: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        c, s = np.cos(states[:, 2]), np.sin(states[:, 2])
        shape = (-1,) + (1,) * (vectors.ndim - 2)
        c, s = c.reshape(shape), s.reshape(shape)
        x, y = vectors[..., 0], vectors[..., 1]
        body = np.empty_like(vectors)
        body[..., 0] = c * x + s * y
        body[..., 1] = c * y - s * x
        return body

    def velocities(self, states: np.ndarray, speeds: np.ndarray) -> np.ndarray:
        return speeds[:, None] * np.column_stack([np.cos(states[:, 2]), np.sin(states[:, 2])])

    def initial_states(self, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        delta = goals - positions
        return np.column_stack([positions, np.arctan2(delta[:, 1], delta[:, 0])])

    def _velocity_rows(self, rows: np.ndarray, means: np.ndarray, speeds: np.ndarray) -> None:
        rows[:, 0, 2] = -speeds * np.sin(means[:, 2])
        rows[:, 1, 2] = speeds * np.cos(means[:, 2])

    def normalise(self, means: np.ndarray) -> np.ndarray:
        means[:, 2] = wrap_angle(means[:, 2])
        return means

    def pose_features(self, means: np.ndarray) -> np.ndarray:
        return np.column_stack([means[:, :2], np.cos(means[:, 2]), np.sin(means[:, 2])])

    def travel_speed(self, model: Any) -> float:
        """The forward speed limit ``v_max``."""
        return float(model.u_high[0])

    def goal_seeking_inputs(self, model: Any, means: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Turn towards the goal, ``omega = 2 alpha`` (``alpha`` the heading error), and drive at
        ``v = min(0.8 |goal - p|, v_max) max(cos alpha, 0)``. Level out: brake."""
        delta = goals - means[:, :2]
        alpha = wrap_angle(np.arctan2(delta[:, 1], delta[:, 0]) - means[:, 2])
        speed = np.minimum(0.8 * np.linalg.norm(delta, axis=1), model.u_high[0])
        u = np.column_stack([speed * np.maximum(np.cos(alpha), 0.0), 2.0 * alpha])
        return model.clip_input(u)


class RigidBodyKinematics(Kinematics):
    """The quadrotor: position, unit quaternion ``(w, x, y, z)`` and world velocity.

    Noise: measurement (position ``p`` and quaternion ``q``, components added independently)
    ``0.02 m^2`` per position axis, the 3D analogue of the unicycle, and ``1.2 deg^2 / 4`` per
    quaternion component, a rotation noise of ``1.2 deg^2`` per axis (a small rotation
    ``delta`` changes the vector part of ``q`` by ``delta / 2``); process ``1e-5 m^2`` per
    position axis, ``1e-5`` per quaternion component (about 0.4 deg per step),
    ``1e-4 (m/s)^2`` per velocity axis.
    """

    position_dim, state_dim, pose_size = 3, 10, 10
    view_panels = 2
    measurement_noise = (0.02, 0.02, 0.02) + (1.2 * _DEG2 / 4,) * 4
    process_noise = (1e-5,) * 3 + (1e-5,) * 4 + (1e-4,) * 3

    def body_rotations(self, states: np.ndarray) -> np.ndarray:
        w, x, y, z = states[:, 3], states[:, 4], states[:, 5], states[:, 6]
        rows = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
        return np.stack([np.stack(row, -1) for row in rows], -2)

    def velocities(self, states: np.ndarray, speeds: np.ndarray) -> np.ndarray:
        return states[:, 7:10]

    def initial_states(self, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        delta = goals - positions
        heading = np.arctan2(delta[:, 1], delta[:, 0])
        n = len(positions)
        quaternion = np.column_stack([np.cos(heading / 2), np.zeros((n, 2)), np.sin(heading / 2)])
        return np.column_stack([positions, quaternion, np.zeros((n, 3))])

    def _velocity_rows(self, rows: np.ndarray, means: np.ndarray, speeds: np.ndarray) -> None:
        rows[:, np.arange(3), np.arange(7, 10)] = 1.0

    def normalise(self, means: np.ndarray) -> np.ndarray:
        means[:, 3:7] /= np.linalg.norm(means[:, 3:7], axis=1, keepdims=True)
        return means

    def pose_features(self, means: np.ndarray) -> np.ndarray:
        return means

    def travel_speed(self, model: Any) -> float:
        """:data:`_TRAVEL_SPEED`: the far-field PD loop of :meth:`goal_seeking_inputs` settles
        at ``|e| / k_d``, above it for goals farther than 1.8 m."""
        return _TRAVEL_SPEED

    def goal_seeking_inputs(self, model: Any, means: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """A PD position loop ``a = F(|e|) e / |e| - k_d(|e|) v`` on the position error
        ``e = goal - p`` (norm capped at 4 m/s^2) plus gravity gives the thrust ``|a + g e_z|``
        and the desired body z axis; body rates ``w = 10 R^T (z_body x z_desired)`` tilt the
        body towards it (no yaw rate). Far from the goal it is the plain PD loop
        ``F = 1.0 |e|``, ``k_d = 1.8``; near the goal it is stiffer so that it holds the goal
        despite the estimation noise: ``F = max(1.0 |e|, min(16 |e|, 2.0 m/s^2))`` and ``k_d``
        rises linearly from 1.8 at 0.5 m to 5.0 s^-1 at the goal. Why: the loop acts on the EKF
        mean, whose velocity is not measured, so the plain loop's ``1.8 v`` term injects slowly
        varying acceleration noise larger than its restoring force at the 0.1 m goal
        tolerance, and the robot hovers beside its goal (``docs/results.md``, quadrotor swaps).
        Under wide beliefs the robot holds its believed position only roughly, and its true
        position enters the goal tolerance only now and then, so the stiffer the hold the
        sooner it is done (``docs/safety_filter.md``, *Goal rate under wide beliefs*); much
        higher position gains were unstable with the attitude loop."""
        delta = goals - means[:, :3]
        distance = np.linalg.norm(delta, axis=1, keepdims=True)
        force = np.maximum(_KP * distance, np.minimum(_KP_NEAR * distance, _FORCE_NEAR))
        near = np.clip(1.0 - distance / _DAMPING_RADIUS, 0.0, 1.0)
        damping = _KD + (_KD_NEAR - _KD) * near
        accel = delta * (force / np.maximum(distance, 1e-9)) - damping * means[:, 7:10]
        return self._thrust_and_rates(model, means, accel)

    def level_out_inputs(self, model: Any, means: np.ndarray) -> np.ndarray:
        """The attitude and thrust law of :meth:`goal_seeking_inputs` with the position term
        switched off, ``a = -1.8 v``: levels the body, cancels the velocity, holds altitude
        (plain hover would keep the tilt and velocity it has)."""
        return self._recovery_inputs(model, np.array([np.nan]), means)

    def escape_laws(self, model: Any, mean: np.ndarray) -> dict[str, Callable[[np.ndarray],
                                                                           np.ndarray]]:
        """``"climb"`` and ``"descend"``: brake horizontally as :meth:`level_out_inputs` does
        and move to :data:`_ESCAPE_ALTITUDE` above / below the current altitude (a PD loop,
        acceleration capped at :data:`_ESCAPE_ACCEL_MAX`), staying level. Thrust changes the
        vertical acceleration at once, while a horizontal one must first tilt the body; so
        when two quadrotors meet head-on at one altitude too fast to stop, changing altitude
        is what still separates them. A direction whose target leaves the altitude band of
        the state limits (``z_min``, ``z_max``) is not offered."""
        return {name: functools.partial(self._recovery_inputs, model, np.array([target]))
                for name, target in self._escape_targets(model, mean).items()}

    def stop_and_escape_law(self, model: Any, mean: np.ndarray
                            ) -> tuple[tuple[str, ...], Callable[[np.ndarray], np.ndarray]]:
        """The level-out and the altitude escapes in one vectorised law (the rows' numbers
        are those of :meth:`level_out_inputs` and of :meth:`escape_laws`' laws)."""
        targets = self._escape_targets(model, mean)
        return ((model.stop_action, *targets), functools.partial(
            self._recovery_inputs, model, np.array([np.nan, *targets.values()])))

    def _escape_targets(self, model: Any, mean: np.ndarray) -> dict[str, float]:
        """The altitude (m) of each escape offered from ``mean`` (:meth:`escape_laws`)."""
        values = {} if model.state_limits is None else model.state_limits.values
        low, high = values.get("z_min"), values.get("z_max")
        targets = {}
        for name, sign in (("climb", 1.0), ("descend", -1.0)):
            target = float(mean[2]) + sign * _ESCAPE_ALTITUDE
            if (low is not None and target < low) or (high is not None and target > high):
                continue
            targets[name] = target
        return targets

    def _recovery_inputs(self, model: Any, targets: np.ndarray, means: np.ndarray) -> np.ndarray:
        """Per row ``i`` of ``means (n, nx)``: the level-out (``targets[i]`` NaN) or the
        altitude escape to ``targets[i]`` (m); one target serves every row."""
        accel = -_KD * means[:, 7:10]
        targets = np.broadcast_to(targets, len(means))
        escape = ~np.isnan(targets)
        accel[escape, 2] = (_ESCAPE_KP * (targets[escape] - means[escape, 2])
                            - _ESCAPE_KD * means[escape, 9])
        accel_max = np.where(escape, _ESCAPE_ACCEL_MAX, _ACCEL_MAX)[:, None]
        return self._thrust_and_rates(model, means, accel, accel_max)

    def _thrust_and_rates(self, model: Any, means: np.ndarray, accel: np.ndarray,
                          accel_max: float | np.ndarray = _ACCEL_MAX) -> np.ndarray:
        """Thrust ``|a + g e_z|`` and body rates turning body z towards it (``|a|`` capped at
        ``accel_max``, a number or one per row ``(n, 1)``)."""
        norm = np.linalg.norm(accel, axis=1, keepdims=True)
        accel = accel * np.minimum(1.0, accel_max / np.maximum(norm, 1e-9))
        accel[:, 2] += GRAVITY
        thrust = np.linalg.norm(accel, axis=1)
        rotation = self.body_rotations(means)
        tilt = np.cross(rotation[:, :, 2], accel / thrust[:, None])
        rates = _ATTITUDE_GAIN * np.einsum("nji,nj->ni", rotation, tilt)
        u = np.column_stack([thrust, rates[:, 0], rates[:, 1], np.zeros(len(means))])
        return model.clip_input(u)

    def filter_continuation(self, model: Any, u_nominal: np.ndarray) -> Continuation:
        """Come to rest: hover inputs, a level attitude and zero velocity (the state weights
        of :meth:`goal_reference` without its position term), all scaled by
        :data:`_CONTINUATION_SCALE`.

        Holding the nominal input would hold its body rates, which tumbles the plan within a
        fraction of the horizon: the plan then lives on its tilt limits, is a poor
        linearisation point and a poor prediction for the neighbours, and quadrotors meeting
        in a swap ran into infeasible plans and fallbacks. A plan that comes to rest after
        its first input is the predictive safety filter's backup: a robot that can stop
        within its chance constraints has a safe way on. The state terms reach back to the
        first input through the dynamics; the scale keeps them a tie-breaker among
        continuations, so that an unconstrained step returns the nominal command to well
        within the intervention tolerance of :mod:`agents.episode`.
        """
        x_ref, x_weight = self.goal_reference(np.zeros(self.position_dim), 1.0)
        x_weight[: self.position_dim] = 0.0
        return Continuation(np.asarray(model.fallback_input, dtype=float),
                            _CONTINUATION_SCALE, x_ref, _CONTINUATION_SCALE * x_weight)

    def goal_reference(self, goal: np.ndarray, weight: float) -> tuple[np.ndarray, np.ndarray]:
        """Also a level attitude ``q = (1, 0, 0, 0)`` and zero velocity, with small weights, so
        that the plan settles at the goal instead of swinging through it."""
        x_ref, x_weight = super().goal_reference(goal, weight)
        x_ref[3] = 1.0
        x_weight[3:7] = 0.5 * weight
        x_weight[7:10] = 0.2 * weight
        return x_ref, x_weight
