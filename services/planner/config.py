"""Planner configuration: every parameter of the model, with its default and the reason for it.

``PlannerConfig.from_toml(table)`` builds it from the ``[planner]`` table of a deployment TOML file (as
parsed by ``tomllib``): unknown keys and bad values raise ValueError naming the key, so a typo fails at
start-up instead of silently running the default. Sub-tables configure the parts:
``[planner.ik]``, ``[planner.checks]``, ``[planner.goal]`` (goal distribution),
``[planner.goal_solver]``, ``[planner.estimator]``, ``[planner.ball]`` (ball model). README.md in this
folder explains the defaults.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from services.planner.ball_model import BallModelParams
from services.planner.estimator import EstimatorConfig
from services.planner.goal_solver import GoalDistribution, GoalSolverConfig
from services.planner.ik import IKConfig
from services.planner.trajectory_planner import TrajectoryChecks

__all__ = ["PlannerConfig", "Q_AWAITING", "Q_PREPARATION"]

#: Awaiting (rest) posture: the RL group's 'RIGHT' posture (shared/reference/barrett_wam.md 1.6), racket on
#: the forehand side just above table height, 0.8 m behind the end line; the simulated arm starts here.
Q_AWAITING = (1.0, -0.2, -0.1, 1.8, -1.57, 0.1, 0.3)
#: Preparation posture: the racket drawn back 9 cm from the rest posture with its face turned toward the
#: net. It is the mean hitting posture of launcher balls less a quarter second of the mean hitting joint
#: velocity (benchmarks/planner_postures.py, a 27-ball sample), so a typical stroke from here accelerates
#: one way only.
Q_PREPARATION = (1.06, -0.32, -0.15, 1.91, -1.68, -0.13, 0.37)


@dataclass(frozen=True)
class PlannerConfig:
    """The planner's model and limits (times in s unless named _ns, lengths in m, angles in rad)."""

    # -- virtual hitting plane and movement initiation (paper 3.1) -------------------------------
    y_vhp: float = -1.85  # [m] virtual hitting plane y_W = y_vhp, 0.48 m behind the end line
    y_vhp_alternatives: tuple[float, ...] = (-1.95, -1.78)  # [m] other planes ("another timing") if y_vhp fails
    t_e: float = 0.4  # [s] operational timing: start hitting when the time to the hit drops below t_e
    d: float = 0.02  # [m] re-plan when the virtual hitting point's estimate moves farther than d
    d_t: float = 0.008  # [s] ... or when its predicted time moves by more than d_t
    min_replan_s: float = 0.06  # [s] no re-plan closer to the hit than this (the plan stays)
    min_hit_s: float = 0.12  # [s] shortest hitting segment that is tried at all
    incoming_speed: float = 0.5  # [m/s] a ball counts as coming toward the robot when v_y < -this
    lost_timeout_ns: int = 250_000_000  # no accepted observation for this long: ball lost
    # -- timing of the plans ---------------------------------------------------------------------
    latency_ns: int = 5_000_000  # processing latency: a trajectory starts >= observation stamp + this
    #: ... and >= the latest known time (the sim clock in realtime) + this [ns]: a frame that reaches the
    #: planner late gets a later start, one that comes on time does not (0: off, as lockstep needs)
    min_lead_ns: int = 0
    future_tolerance_ns: int = 50_000_000  # observations later than the latest known time + this are refused
    finish_s: float = 0.4  # [s] finishing segment (follow-through to rest)
    min_finish_s: float = 0.15  # [s] shortest finishing segment (near a joint limit)
    posture_speed: float = 1.5  # [rad/s] nominal peak joint speed of posture moves
    min_move_s: float = 0.3  # [s] shortest posture move
    # -- postures (paper 3.1: fixed final joint configurations for these stages) -----------------
    q_awaiting: tuple[float, ...] = Q_AWAITING
    q_preparation: tuple[float, ...] = Q_PREPARATION
    q_finishing: tuple[float, ...] | None = None  # None: follow through (q_hit + qd_hit T/2)
    # -- goal (paper 3.2) --------------------------------------------------------------------------
    racket_contact_offset: float = 0.027  # [m] racket centre behind the ball centre at contact: r_ball + face
    max_goal_tries: int = 3  # rounds over the planes (a fresh goal target each) for a first plan
    max_attempts_per_update: int = 1  # hit-plan attempts (goal + IK + checks, ~7 ms each) per observation
    zero_tilt_rate: bool = True  # ask zero angular velocity of the normal at the hit
    #: [rad] the driver follows a sent trajectory when its desired posture is within this of it (the driver's
    #: own splice tolerance, wam_driver.splice_q_tol_rad)
    follow_tol_rad: float = 1e-3
    # -- parts -------------------------------------------------------------------------------------
    ik: IKConfig = field(default_factory=IKConfig)
    checks: TrajectoryChecks = field(default_factory=TrajectoryChecks)
    goal: GoalDistribution = field(default_factory=GoalDistribution)
    goal_solver: GoalSolverConfig = field(default_factory=GoalSolverConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    ball: BallModelParams = field(default_factory=BallModelParams)

    def __post_init__(self) -> None:
        positive = ("t_e", "d", "d_t", "min_replan_s", "min_hit_s", "lost_timeout_ns", "finish_s", "min_finish_s",
                    "posture_speed", "min_move_s", "max_goal_tries", "max_attempts_per_update", "follow_tol_rad")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"planner.{name} must be > 0, got {value!r}")
        for name in ("latency_ns", "min_lead_ns", "future_tolerance_ns", "incoming_speed", "racket_contact_offset"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"planner.{name} must be >= 0, got {value!r}")
        planes = [("y_vhp", self.y_vhp)]
        planes += [(f"y_vhp_alternatives[{i}]", y) for i, y in enumerate(self.y_vhp_alternatives)]
        for name, value in planes:
            if not (math.isfinite(value) and value < -self.ball.half_length):
                raise ValueError(f"planner.{name} must be behind the robot's end line "
                                 f"(y < {-self.ball.half_length}), got {value!r}")
        if self.min_finish_s > self.finish_s:
            raise ValueError("planner.min_finish_s must be <= planner.finish_s")
        if self.min_replan_s >= self.t_e or self.min_hit_s >= self.t_e:
            raise ValueError("planner.min_replan_s and planner.min_hit_s must be < planner.t_e")
        for name in ("q_awaiting", "q_preparation", "q_finishing"):
            q = getattr(self, name)
            if q is None and name == "q_finishing":
                continue
            if len(q) != 7 or not all(math.isfinite(v) for v in q):
                raise ValueError(f"planner.{name} must be 7 finite joint angles [rad]")

    @property
    def planes(self) -> tuple[float, ...]:
        """Virtual hitting planes in the order they are tried."""
        return (self.y_vhp, *self.y_vhp_alternatives)

    @classmethod
    def from_toml(cls, table: dict[str, Any]) -> PlannerConfig:
        """Build from a parsed TOML table; refuses unknown keys and bad values (ValueError naming the key)."""
        return _build(cls, table, "planner")


_SUBTABLES: dict[str, type] = {
    "ik": IKConfig,
    "checks": TrajectoryChecks,
    "goal": GoalDistribution,
    "goal_solver": GoalSolverConfig,
    "estimator": EstimatorConfig,
    "ball": BallModelParams,
}


def _build(cls: type, table: Any, where: str) -> Any:
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        name = f"{where}.{key}"
        if key not in fields:
            raise ValueError(f"{name}: unknown key (known: {', '.join(sorted(fields))})")
        hint = hints[key]
        if cls is PlannerConfig and key in _SUBTABLES:
            kwargs[key] = _build(_SUBTABLES[key], value, name)
        else:
            kwargs[key] = _convert(hint, value, name)
    try:
        return cls(**kwargs)
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(where) else f"{where}: {msg}") from exc


def _convert(hint: Any, value: Any, name: str) -> Any:
    """Check a TOML value against a field's type hint and convert (lists to tuples, ints to floats)."""
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, name)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise ValueError(f"{name}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{name}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ValueError(f"{name}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{name}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{name}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{name}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{name}: must be finite, got {value!r}")
        return float(value)
    raise ValueError(f"{name}: unsupported value {value!r}")  # pragma: no cover -- a field type we do not use
