"""The validated environment configuration (one frozen dataclass).

Every field is checked at construction; a bad value raises ``ValueError`` whose message starts
with the field name. Units are SI: metres, seconds, radians; variances in m^2, rad^2, (m/s)^2.

Noise defaults (per control period ``dt``) belong to the model: ``measurement_noise`` and
``process_noise`` of its :class:`pcc_envs.kinematics.Kinematics`.

``measurement_noise_scale`` multiplies the measurement covariance (the paper's Table 2 uses 1, 4
and 16). The initial belief is that of a robot that has stood at its start for
``initial_measurements`` control periods: the (scaled) measurement covariance on the measured
states and ``initial_velocity_variance`` on the velocity (quadrotor), fused by the EKF with
``initial_measurements - 1`` further measurements at rest. Robots start only
``2 robot_radius + START_CLEARANCE`` apart, so a one-measurement belief (``1``) would already
put a neighbour within reach: that risk comes from the start, and no filter can avoid it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from pcc_envs.ekf import check_covariance
from pcc_envs.models import MODEL_NAMES, kinematics, model_options

SCENARIO_NAMES = ("swap", "crossing", "random")
START_CLEARANCE = 0.2  # m, least gap between robot spheres at the starts and at the goals

_DEFAULT_AGENTS = {"swap": 2, "crossing": 1, "random": 4}
_RENDER_MODES = (None, "human", "rgb_array")

NoiseSpec = Sequence[float] | Sequence[Sequence[float]] | np.ndarray | None


@dataclass(frozen=True, eq=False)
class EnvConfig:
    """Configuration of :class:`pcc_envs.multi_robot.MultiRobotEnv` (all fields keyword-able).

    Attributes:
        model: ``"unicycle"`` or ``"quadrotor"``.
        scenario: ``"swap"``, ``"crossing"`` or ``"random"`` (see :mod:`pcc_envs.scenarios`).
        n_agents: number of robots; ``None`` picks the scenario default (swap 2, crossing 1,
            random 4). ``crossing`` needs exactly 1.
        dt: control period (s).
        max_steps: episode length before truncation (steps); :func:`make_config` also takes
            PettingZoo's name for it, ``max_cycles``.
        robot_radius: radius of every robot sphere (m).
        model_options: extra keyword options of :func:`pcc_envs.models.make_model` (e.g.
            ``v_min``, ``v_max``, ``omega_max``; ``substeps``, ``thrust_max`` ...; not ``dt``).
        measurement_noise: measurement covariance, diagonal variances ``(nz,)`` or a full
            ``(nz, nz)`` matrix; ``None`` = the model's default.
        measurement_noise_scale: factor on the measurement covariance (> 0).
        process_noise: process-noise covariance per step, ``(nx,)`` variances or ``(nx, nx)``;
            ``None`` = the model's default; zeros are allowed.
        initial_velocity_variance: initial belief variance of unmeasured velocity ((m/s)^2).
        initial_measurements: measurements at rest the initial belief has fused (>= 1; 1 = a
            single measurement, the covariance above): the robot localised at its start for
            this many control periods before the episode (see the module docstring).
        obstacle_radius: radius of the static spheres (m).
        obstacle_variance: isotropic variance of each obstacle centre per axis (m^2); the true
            centre is drawn from ``N(mean, obstacle_variance I)`` at every reset.
        n_obstacles: number of static obstacles of the ``random`` scenario.
        swap_radius: circle radius of ``swap`` (m); ``None`` = ``max(2, spacing)`` so that
            neighbours start at least ``2 robot_radius + 0.2`` m apart.
        arena_size: half-width of the square (x-y) sampling area of ``random`` (m).
        goal_tolerance: a robot has reached its goal when its true position is this close (m).
        k_nearest: number of neighbour slots (robots and obstacles) in the observation.
        reward_progress: weight of the decrease of the true distance to the goal (per m).
        reward_goal: bonus on reaching the goal.
        reward_collision: penalty on a ground-truth collision (subtracted).
        reward_effort: weight of the squared norm of the normalised action (subtracted).
        render_mode: ``None``, ``"human"`` or ``"rgb_array"``.
    """

    model: str = "unicycle"
    scenario: str = "swap"
    n_agents: int | None = None
    dt: float = 0.1
    max_steps: int = 400
    robot_radius: float = 0.2
    model_options: Mapping[str, float] = field(default_factory=dict)
    measurement_noise: NoiseSpec = None
    measurement_noise_scale: float = 1.0
    process_noise: NoiseSpec = None
    initial_velocity_variance: float = 0.01
    initial_measurements: int = 20
    obstacle_radius: float = 0.2
    obstacle_variance: float = 0.01
    n_obstacles: int = 3
    swap_radius: float | None = None
    arena_size: float = 3.0
    goal_tolerance: float = 0.1
    k_nearest: int = 4
    reward_progress: float = 1.0
    reward_goal: float = 10.0
    reward_collision: float = 10.0
    reward_effort: float = 0.01
    render_mode: str | None = None

    def __post_init__(self) -> None:
        _choice("model", self.model, MODEL_NAMES)
        _choice("scenario", self.scenario, SCENARIO_NAMES)
        _choice("render_mode", self.render_mode, _RENDER_MODES)
        if self.n_agents is None:
            object.__setattr__(self, "n_agents", _DEFAULT_AGENTS[self.scenario])
        _integer("n_agents", self.n_agents, minimum=1)
        if self.scenario == "crossing" and self.n_agents != 1:
            raise ValueError(f"n_agents: the crossing scenario has 1 robot, got {self.n_agents}")
        _integer("max_steps", self.max_steps, minimum=1)
        _integer("n_obstacles", self.n_obstacles, minimum=0)
        _integer("k_nearest", self.k_nearest, minimum=0)
        _integer("initial_measurements", self.initial_measurements, minimum=1)
        for name in (
            "dt",
            "robot_radius",
            "measurement_noise_scale",
            "obstacle_radius",
            "arena_size",
            "goal_tolerance",
        ):
            _real(name, getattr(self, name), positive=True)
        for name in (
            "initial_velocity_variance",
            "obstacle_variance",
            "reward_progress",
            "reward_goal",
            "reward_collision",
            "reward_effort",
        ):
            _real(name, getattr(self, name), positive=False)
        if self.swap_radius is not None:
            _real("swap_radius", self.swap_radius, positive=True)
            if self.scenario == "swap" and self.swap_radius < self.swap_spacing():
                raise ValueError(
                    f"swap_radius: {self.swap_radius} m puts neighbours closer than 2 robot_radius"
                    f" + {START_CLEARANCE} m; need >= {self.swap_spacing():.3f} m"
                )
        if not isinstance(self.model_options, Mapping):
            raise ValueError("model_options: must be a mapping of make_model keyword options")
        if "dt" in self.model_options:
            raise ValueError("model_options: set dt through the dt field, not model_options")
        valid = list(model_options(self.model))
        unknown = sorted(set(self.model_options) - set(valid))
        if unknown:
            raise ValueError(
                f"model_options: unknown {self.model} option(s) {unknown}; valid: {valid}"
            )
        object.__setattr__(self, "model_options", dict(self.model_options))
        self.measurement_cov()  # validates measurement_noise
        self.process_cov()  # validates process_noise

    @property
    def state_dim(self) -> int:
        return kinematics(self.model).state_dim

    @property
    def obstacle_count(self) -> int:
        """Number of static obstacles of the scenario (swap 0, crossing 1, random
        ``n_obstacles``)."""
        return {"swap": 0, "crossing": 1}.get(self.scenario, self.n_obstacles)

    def swap_spacing(self) -> float:
        """Smallest swap circle radius (m) keeping neighbours ``2 r + START_CLEARANCE`` apart."""
        n = self.n_agents
        return (
            (2 * self.robot_radius + START_CLEARANCE) / (2 * math.sin(math.pi / n))
            if n > 1
            else 0.0
        )

    def measurement_cov(self) -> np.ndarray:
        """The measurement covariance ``(nz, nz)`` including ``measurement_noise_scale``."""
        geometry = kinematics(self.model)
        spec = self.measurement_noise
        if spec is None:
            spec = geometry.measurement_noise
        cov = _covariance("measurement_noise", spec, geometry.measurement_dim, definite=True)
        return self.measurement_noise_scale * cov

    def process_cov(self) -> np.ndarray:
        """The process-noise covariance ``(nx, nx)`` per control period."""
        spec = kinematics(self.model).process_noise if self.process_noise is None \
            else self.process_noise
        return _covariance("process_noise", spec, self.state_dim, definite=False)

    def replace(self, **changes) -> EnvConfig:
        """A copy with some fields changed (validated again)."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(changes)
        return EnvConfig(**values)


def make_config(**config) -> EnvConfig:
    """Build an :class:`EnvConfig`, rejecting unknown keywords with a ``ValueError``.

    ``max_cycles`` (PettingZoo's keyword, e.g. of ``pettingzoo.test.max_cycles_test``) is an
    alias of ``max_steps``; giving both with different values is an error.
    """
    if "max_cycles" in config:
        cycles = config.pop("max_cycles")
        if "max_steps" in config and config["max_steps"] != cycles:
            raise ValueError(
                f"max_cycles: alias of max_steps, got max_cycles={cycles!r} and "
                f"max_steps={config['max_steps']!r}"
            )
        config["max_steps"] = cycles
    known = {f.name for f in fields(EnvConfig)}
    unknown = sorted(set(config) - known)
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown configuration field; valid: {sorted(known)}")
    return EnvConfig(**config)


def check_seed(seed: object) -> None:
    """A ``ValueError`` unless ``seed`` is an integer >= 0 (``numpy.random.default_rng``'s
    seeds; a bool is not one), the rule of every ``reset(seed=...)`` of these envs."""
    _integer("seed", seed, 0)


def _choice(name: str, value: object, valid: tuple) -> None:
    if value not in valid:
        raise ValueError(f"{name}: unknown value {value!r}; valid: {valid}")


def _integer(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: must be an integer >= {minimum}, got {value!r}")


def _real(name: str, value: object, positive: bool) -> None:
    ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    ok = ok and math.isfinite(value) and (value > 0 if positive else value >= 0)
    if not ok:
        raise ValueError(
            f"{name}: must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}"
        )


def _covariance(name: str, spec: NoiseSpec, dim: int, definite: bool) -> np.ndarray:
    try:
        array = np.asarray(spec, dtype=float)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: not a numeric array ({error})") from None
    if array.shape == (dim,):
        array = np.diag(array)
    return check_covariance(array, dim, name, definite=definite)
