"""``FilterConfig``: every option of the safety filter, declared once.

:class:`~safety_filter.filter.SafetyFilter`, both wrappers, :class:`agents.mpc_only.MPCOnly`,
training, evaluation and the experiments take one ``FilterConfig`` (or its fields as keywords,
which override a given config). The ``pcc`` CLI generates its filter options from the fields and
their ``metadata`` (``help``, ``choices``), so a new field is a new command-line option of every
command that runs the filter. Values are validated here, at construction, so that a bad setting
fails at once with a message naming the field rather than later inside a solve.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from safety_filter.constraints import CONSTRAINT_METHODS
from safety_filter.coordination import COORDINATIONS
from safety_filter.mpc import SOLVERS

RISK_ALLOCATIONS = ("step", "horizon", "episode")
"""What ``epsilon`` bounds: ``"step"`` -- one planned step and one neighbour (the paper's
reading); ``"horizon"`` -- any of the ``N`` planned steps, by Boole's inequality: every step
gets ``epsilon / N``; ``"episode"`` -- any collision of this robot with anything during the
episode (:mod:`safety_filter.risk`)."""

PLAN_UNCERTAINTIES = ("replanning", "open_loop")
"""How a plan's uncertainty is predicted: ``"replanning"`` -- the robot's covariances along the
plan are those its EKF will predict at each step (pose measured at every step,
:func:`pcc_envs.ekf.propagate_covariance` with the measurement), and the plan it publishes
carries the measured deviation of re-planning on top (:mod:`safety_filter.replanning`), so
that neighbours plan against where it will really be; ``"open_loop"`` -- the paper's
"last-loop" propagation without measurements, published as it is."""

MIN_EPSILON = 1e-9
"""Smallest accepted ``epsilon``: below it ``1 - epsilon`` is too close to 1 in double precision
for the chi-square quantiles of the constraint forms."""


@dataclass(frozen=True)
class FilterConfig:
    """Options of the chance-constrained MPC safety filter (units: m, probabilities).

    Attributes:
        epsilon: largest allowed collision probability, in ``[MIN_EPSILON, 1)``; what it bounds
            is set by ``risk_allocation``. By default the probability that this robot has any
            collision during the episode.
        method: constraint method, one of ``safety_filter.constraints.CONSTRAINT_METHODS``
            (``pcc_bound`` is a valid bound; ``thomas2021`` is the paper's, which is not).
        horizon: planning steps ``N`` (``None``: the model's ``default_horizon``, 1 s for the
            unicycle and 2 s for the quadrotor at ``dt = 0.1`` s).
        solver: one of :data:`safety_filter.mpc.SOLVERS` (``hpipm``: real-time iteration).
        margin: soft robustness margin (m): every collision row is planned with this extra
            clearance, softly (it gives way before the chance constraint does); only a violation
            of the chance constraint itself counts as slack. Default 0: the safety promise is
            the chance constraint's alone; a margin only adds comfort distance.
        slack_tolerance: largest slack (m) still counted as zero.
        risk_allocation: one of :data:`RISK_ALLOCATIONS` (default ``"episode"``; ``"step"`` is
            the paper's reading).
        plan_uncertainty: one of :data:`PLAN_UNCERTAINTIES` (default ``"replanning"``;
            ``"open_loop"`` is the paper's propagation).
        rti_refinements: with a real-time-iteration solver, how many more QPs a step may
            solve, each linearised at the previous solution, while its plan still needs slack
            (before falling back); ``None``: the model's ``default_refinements``.
        coordination: one of :data:`safety_filter.coordination.COORDINATIONS`, how the
            robots of one env step plan (``"sequential"``: in turn, each seeing this step's
            plans of those before it; ``"simultaneous"``: all against last step's plans, as
            in the paper); ``None``: the model's ``default_coordination``. Read by the
            multi-robot wrapper and :class:`agents.mpc_only.MPCOnly`.
    """

    epsilon: float = field(default=0.05, metadata={
        "help": "largest allowed collision probability (see --risk-allocation)"})
    method: str = field(default="pcc_bound", metadata={
        "help": "chance-constraint method", "choices": CONSTRAINT_METHODS})
    horizon: int | None = field(default=None, metadata={
        "help": "MPC planning steps (default: the model's, unicycle 10, quadrotor 20)"})
    solver: str = field(default="hpipm", metadata={"help": "MPC solver", "choices": SOLVERS})
    margin: float = field(default=0.0, metadata={
        "help": "soft extra clearance (m) asked of every collision row (comfort only: the "
                "chance constraint carries the safety)"})
    slack_tolerance: float = field(default=1e-5, metadata={
        "help": "largest slack (m) still counted as zero"})
    risk_allocation: str = field(default="episode", metadata={
        "help": "what epsilon bounds: one planned step and neighbour (step), any step of the "
                "plan (horizon), or any collision in the episode (episode)",
        "choices": RISK_ALLOCATIONS})
    plan_uncertainty: str = field(default="replanning", metadata={
        "help": "uncertainty of a plan: filtered covariances plus the measured deviation of "
                "re-planning in published plans (replanning), or the paper's open-loop "
                "propagation (open_loop)",
        "choices": PLAN_UNCERTAINTIES})

    rti_refinements: int | None = field(default=None, metadata={
        "help": "extra real-time iterations (QPs re-linearised at the last solution) while a "
                "step's plan needs slack (default: the model's; quadrotor 2, unicycle 0)"})
    coordination: str | None = field(default=None, metadata={
        "help": "how the robots of a step plan: in turn, each seeing this step's plans of "
                "those before it (sequential), or all against last step's plans "
                "(simultaneous, the paper's); default: the model's (quadrotor sequential, "
                "unicycle simultaneous)",
        "choices": COORDINATIONS})

    def __post_init__(self) -> None:
        _check_real("epsilon", self.epsilon)
        if not MIN_EPSILON <= self.epsilon < 1.0:
            raise ValueError(
                f"epsilon must be a probability in [{MIN_EPSILON:g}, 1), got {self.epsilon!r}")
        _check_choice("method", self.method, CONSTRAINT_METHODS)
        _check_choice("solver", self.solver, SOLVERS)
        _check_choice("risk_allocation", self.risk_allocation, RISK_ALLOCATIONS)
        _check_choice("plan_uncertainty", self.plan_uncertainty, PLAN_UNCERTAINTIES)
        if self.coordination is not None:
            _check_choice("coordination", self.coordination, COORDINATIONS)
        if self.horizon is not None and not (
            isinstance(self.horizon, numbers.Integral) and not isinstance(self.horizon, bool)
            and self.horizon >= 1
        ):
            raise ValueError(f"horizon must be a positive integer or None, got {self.horizon!r}")
        if self.rti_refinements is not None and not (
            isinstance(self.rti_refinements, numbers.Integral)
            and not isinstance(self.rti_refinements, bool) and self.rti_refinements >= 0
        ):
            raise ValueError(
                f"rti_refinements must be an integer >= 0 or None, got {self.rti_refinements!r}")
        for name in ("margin", "slack_tolerance"):
            value = getattr(self, name)
            _check_real(name, value)
            if value < 0:
                raise ValueError(f"{name} must be finite and >= 0 m, got {value!r}")

    def replace(self, **changes: Any) -> FilterConfig:
        """A copy with ``changes`` (validated; unknown names raise ``ValueError``)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ValueError(
                f"unknown filter option(s) {', '.join(sorted(unknown))}; valid: "
                f"{', '.join(f.name for f in fields(self))}")
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-serialisable dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> FilterConfig:
        """The inverse of :meth:`to_dict` (missing fields take their defaults)."""
        return cls().replace(**values)


def make_config(config: FilterConfig | None = None, **options: Any) -> FilterConfig:
    """``config`` (default: the defaults) with the keyword ``options`` applied."""
    base = FilterConfig() if config is None else config
    if not isinstance(base, FilterConfig):
        raise ValueError(f"config must be a FilterConfig, got {type(base).__name__}")
    return base.replace(**options) if options else base


def _check_real(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(choices)}")
