"""Joint-space quintic trajectories for every stage, and the limit checks every plan passes before it is sent.

The paper (section 3.3) plans all four stages as fifth-order polynomials in joint space between fixed
boundary states; ``interfaces.trajectory.quintic_segment`` builds each segment and the driver evaluates
them with the same code. What is built here:

- a move to a posture (awaiting, preparation, back to awaiting): from the current desired state
  (q, qd, qdd) to the posture at rest, with a duration from the distance and a nominal joint speed;
- the hitting plan: from the current desired state to the hitting posture with the hitting joint
  velocity exactly at the hit time, then the finishing segment from the hit state to the finishing
  posture at rest.

Every plan is checked before it is returned (``check``): joint positions within the limits less a
margin and joint speeds within qd_max times a factor, both exactly
(``interfaces.trajectory.quintic_extrema``: the extrema of each quintic from the roots of its
derivative, the function the driver checks with too), joint torques
(``services.arm_model.feedforward_torque``: RNEA with armature plus the joints' viscous damping, the
driver's feed-forward) within tau_max times a factor, and the racket centre above the table surface
while over the table, both on a time grid of torque_dt_s. A failed check names the joint, the limit and
the first time it is broken (exact for a position or a speed, whose value is then the joint's extreme
beyond the limit; the first grid time for a torque or the table).

Times: absolute start times are integer ns (the bus's convention); durations in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from interfaces.messages import JointTrajectory, TrajectorySegment
from interfaces.trajectory import (
    Extrema,
    eval_quintic,
    first_times_beyond,
    polynomial_derivative,
    quintic_extrema,
    quintic_segment,
    sample_times_s,
)
from services.arm_model import ArmModel, FramePositions, feedforward_torque
from services.planner.ik import racket_reach

__all__ = [
    "JointState",
    "LimitViolation",
    "Plan",
    "TrajectoryChecks",
    "TrajectoryPlanner",
    "state_at",
]

_NS = 1_000_000_000


@dataclass(frozen=True)
class JointState:
    """Desired joint state: q [rad], qd [rad/s], qdd [rad/s^2]."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray

    @staticmethod
    def at_rest(q: ArrayLike) -> JointState:
        return JointState(np.asarray(q, dtype=float).copy(), np.zeros(7), np.zeros(7))


@dataclass(frozen=True)
class TrajectoryChecks:
    """Limits every plan must keep, as margins on the arm model's limits."""

    position_margin: float = 0.02  # [rad] inside q_min/q_max (RL's player uses 0.02)
    velocity_factor: float = 0.95  # |qd| <= factor * qd_max
    torque_factor: float = 0.9  # |tau| <= factor * tau_max: room for the driver's feedback
    torque_dt_s: float = 0.002  # [s] torque/table check grid (the driver's 500 Hz tick)
    table_clearance: float = 0.03  # [m] racket centre above the surface wherever it is over the table
    table_half_x: float = 0.7625  # [m] table half width (x_W)
    table_half_y: float = 1.37  # [m] table half length (y_W)
    table_z: float = 0.0  # [m] playing surface height in W
    check_table: bool = True

    def __post_init__(self) -> None:
        if not (0 < self.velocity_factor <= 1 and 0 < self.torque_factor <= 1):
            raise ValueError("velocity_factor and torque_factor must be in (0, 1]")
        if not (self.position_margin >= 0 and self.torque_dt_s > 0 and self.table_clearance >= 0):
            raise ValueError("position_margin, table_clearance must be >= 0 and torque_dt_s > 0")


@dataclass(frozen=True)
class LimitViolation:
    """The first limit a plan breaks: which joint (1-based, 0 for the racket), which limit, when."""

    kind: str  # 'position', 'velocity', 'torque', 'table', 'input'
    joint: int  # 1..7, or 0 for the racket/table check and bad input
    value: float  # the offending value [rad], [rad/s], [N m] or [m]; position/velocity: the extreme beyond
    limit: float  # the limit it breaks (same unit)
    t_ns: int  # absolute time [ns] the limit is first broken (exact; torque, table: the first grid time)
    segment: int  # index of the segment in the plan

    def describe(self, t_ref_ns: int | None = None) -> str:
        unit = {"position": "rad", "velocity": "rad/s", "torque": "N m", "table": "m"}.get(self.kind, "")
        when = f"t = {self.t_ns} ns" if t_ref_ns is None else f"{(self.t_ns - t_ref_ns) / 1e6:+.1f} ms"
        who = f"joint {self.joint}" if self.joint else "racket"
        if self.kind == "table":
            return f"{who} {self.value:.3f} m above the table surface (need {self.limit:.3f} m) at {when}, " \
                   f"segment {self.segment}"
        if self.kind == "input":
            return f"bad input: {self.value}"
        return f"{who} {self.kind} {self.value:+.3f} {unit} beyond the limit {self.limit:.3f} {unit} at {when}, " \
               f"segment {self.segment}"


@dataclass(frozen=True)
class Plan:
    """Checked segments (contiguous, absolute times), or why they failed."""

    segments: tuple[TrajectorySegment, ...]
    ok: bool
    violation: LimitViolation | None
    reason: str | None
    peak_velocity_ratio: float  # max over joints and time of |qd| / qd_max (exact)
    peak_torque_ratio: float  # max over joints and grid times of |tau| / tau_max

    @property
    def start_ns(self) -> int:
        return self.segments[0].t0_ns

    @property
    def end_ns(self) -> int:
        return self.segments[-1].end_ns


def state_at(traj: JointTrajectory | tuple[TrajectorySegment, ...], t_ns: int) -> JointState:
    """Desired state of a trajectory at t_ns; after its end, its last point at rest (what the driver holds).

    Every plan of this module ends at rest, so a splice after the end starts from the held end point.
    Before the start: the first point (not used: new trajectories never start before the previous one).
    """
    segments = traj.segments if isinstance(traj, JointTrajectory) else traj
    seg = segments[0]
    for s in segments:
        if s.t0_ns <= t_ns:
            seg = s
        else:
            break
    if seg is segments[-1] and t_ns >= seg.end_ns:
        q, _, _ = eval_quintic(seg.coeffs, seg.duration_s)
        return JointState(q, np.zeros(7), np.zeros(7))
    t = max(t_ns - seg.t0_ns, 0) / 1e9
    q, qd, qdd = eval_quintic(seg.coeffs, t)
    return JointState(q, qd, qdd)


class TrajectoryPlanner:
    """Builds stage trajectories from quintic segments and checks them against the arm's limits."""

    def __init__(self, arm: ArmModel, checks: TrajectoryChecks | None = None, posture_speed: float = 1.5,
                 min_move_s: float = 0.3):
        self.arm = arm
        self.checks = checks or TrajectoryChecks()
        if not (posture_speed > 0 and min_move_s > 0):
            raise ValueError("posture_speed and min_move_s must be > 0")
        self.posture_speed = posture_speed  # [rad/s] nominal peak joint speed of posture moves
        self.min_move_s = min_move_s  # [s] shortest posture move
        self._pool = arm.new_pool()  # scratch of the torque check
        self._racket = FramePositions(arm.model, arm.racket_frame)
        c = self.checks
        self.q_lo = arm.q_min + c.position_margin
        self.q_hi = arm.q_max - c.position_margin
        self.qd_lim = arm.qd_max * c.velocity_factor
        self.tau_lim = arm.tau_max * c.torque_factor
        # The racket-table check can fail only where the racket centre can be over the table and lower than
        # the clearance. When that whole region is farther from the shoulder than the racket's reach (this
        # mount: 1.27 m against 1.16 m), no posture breaks it and the grid positions are not computed.
        p_shoulder, reach = racket_reach(arm)
        nearest = np.array([np.clip(p_shoulder[0], -c.table_half_x, c.table_half_x),
                            np.clip(p_shoulder[1], -c.table_half_y, c.table_half_y),
                            min(p_shoulder[2], c.table_z + c.table_clearance)])
        self.table_in_reach = bool(np.linalg.norm(p_shoulder - nearest) <= reach)

    # -- building --------------------------------------------------------------------------------
    def move_duration(self, start: JointState, q_goal: ArrayLike) -> float:
        """Duration [s] of a move to q_goal at rest: a rest-to-rest quintic peaks at 1.875 dq / T.

        A start velocity needs extra time to be turned around: add |qd0| / (a nominal 10 rad/s^2).
        """
        dq = float(np.max(np.abs(np.asarray(q_goal, dtype=float) - start.q)))
        turn = float(np.max(np.abs(start.qd))) / 10.0
        return max(self.min_move_s, 1.875 * dq / self.posture_speed + turn)

    def to_posture(self, t0_ns: int, start: JointState, q_goal: ArrayLike, duration_s: float | None = None,
                   stretch: tuple[float, ...] = (1.0, 1.5, 2.25)) -> Plan:
        """Move from start (at t0_ns) to q_goal at rest; if it breaks a limit, try slower (stretch)."""
        q_goal = np.asarray(q_goal, dtype=float)
        T0 = self.move_duration(start, q_goal) if duration_s is None else float(duration_s)
        plan: Plan | None = None
        for k in stretch:
            seg = quintic_segment(t0_ns, T0 * k, start.q, start.qd, start.qdd, q_goal, np.zeros(7), np.zeros(7))
            plan = self.check((seg,))
            if plan.ok:
                return plan
        assert plan is not None
        return plan

    def hitting(self, t0_ns: int, start: JointState, q_hit: ArrayLike, qd_hit: ArrayLike, t_hit_ns: int,
                q_finish: ArrayLike, finish_s: float) -> Plan:
        """Hitting segment to (q_hit, qd_hit, qdd = 0) at t_hit_ns, then finishing to q_finish at rest.

        The hit acceleration is zero so that the racket velocity is steady around the hit: a timing
        error then changes the racket pose but hardly its velocity.
        """
        if not t_hit_ns > t0_ns:
            seg = quintic_segment(t0_ns, 1e-3, start.q, start.qd, start.qdd, start.q, np.zeros(7), np.zeros(7))
            v = LimitViolation("input", 0, math.nan, math.nan, t0_ns, 0)
            return Plan((seg,), False, v, f"hit time {t_hit_ns} ns is not after the start {t0_ns} ns", math.nan,
                        math.nan)
        q_hit, qd_hit = np.asarray(q_hit, dtype=float), np.asarray(qd_hit, dtype=float)
        T_hit = (t_hit_ns - t0_ns) / 1e9
        hit = quintic_segment(t0_ns, T_hit, start.q, start.qd, start.qdd, q_hit, qd_hit, np.zeros(7))
        fin = quintic_segment(hit.end_ns, finish_s, q_hit, qd_hit, np.zeros(7), q_finish, np.zeros(7), np.zeros(7))
        return self.check((hit, fin))

    def follow_through(self, q_hit: ArrayLike, qd_hit: ArrayLike, finish_s: float,
                       min_finish_s: float = 0.15) -> tuple[np.ndarray, float]:
        """Finishing posture that continues the swing, q_hit + qd_hit T / 2, and its duration T [s].

        For a quintic from (q, v, 0) to (q + v T / 2, 0, 0) the speed falls monotonically,
        v (1 - 3 s^2 + 2 s^3) with s = t / T, so the arm decelerates without reversing and without
        passing its end point. T is shortened (not below min_finish_s) where a joint would run out of
        range; what still does not fit is clipped to the range (the check then judges the overshoot).
        """
        q = np.asarray(q_hit, dtype=float)
        v = np.asarray(qd_hit, dtype=float)
        lo, hi = self.q_lo + 0.02, self.q_hi - 0.02
        room = np.where(v > 0, hi - q, q - lo)
        speed = np.abs(v)
        T = float(finish_s)
        moving = speed > 1e-9
        if moving.any():
            T = min(T, float(np.min(2.0 * np.maximum(room[moving], 0.0) / speed[moving])))
        T = max(T, min_finish_s)
        return np.clip(q + 0.5 * T * v, lo, hi), T

    # -- checking --------------------------------------------------------------------------------
    def check(self, segments: tuple[TrajectorySegment, ...]) -> Plan:
        """Check positions and speeds (exact extrema), torques and racket-table clearance (grid) of segments.

        The extrema of all segments come from one batched call; the first violation in time is reported.
        """
        segments = tuple(segments)
        S = len(segments)
        q_ext, qd_ext = quintic_extrema(np.concatenate([seg.coeffs for seg in segments], axis=1), 0.0,
                                        np.repeat([seg.duration_s for seg in segments], 7))
        q_ext, qd_ext = (Extrema(*(x.reshape(S, 7) for x in e)) for e in (q_ext, qd_ext))
        # the grids of all segments in one torque call and one racket-position call (rows are independent:
        # the same numbers as per segment, without the per-call overhead)
        c = self.checks
        grids = [sample_times_s(0.0, seg.duration_s, c.torque_dt_s) for seg in segments]
        sizes = [ts.size for ts in grids]
        # every grid row with its segment's coefficients (6, rows, 7): one Horner pass for all segments, the
        # same element-wise operations as per segment
        rows_coeffs = np.repeat(np.stack([seg.coeffs for seg in segments], axis=1), sizes, axis=1)
        Q, QD, QDD = eval_quintic(rows_coeffs, np.concatenate(grids)[:, None])
        tau_all = feedforward_torque(self.arm, Q, QD, QDD, self._pool)
        p_all = self._racket(Q) if c.check_table and self.table_in_reach else None
        bounds = np.cumsum([0, *sizes])
        peak_v = 0.0
        peak_tau = 0.0
        first: LimitViolation | None = None
        for i, seg in enumerate(segments):
            rows = slice(bounds[i], bounds[i + 1])
            v, pv, pt = self._check_segment(i, seg, Extrema(*(x[i] for x in q_ext)),
                                            Extrema(*(x[i] for x in qd_ext)), grids[i], tau_all[rows],
                                            None if p_all is None else p_all[rows])
            peak_v, peak_tau = max(peak_v, pv), max(peak_tau, pt)
            if v is not None and (first is None or v.t_ns < first.t_ns):
                first = v
        if first is not None:
            return Plan(segments, False, first, first.describe(segments[0].t0_ns), peak_v, peak_tau)
        return Plan(segments, True, None, None, peak_v, peak_tau)

    def _check_segment(self, i: int, seg: TrajectorySegment, q_ext: Extrema, qd_ext: Extrema, ts: np.ndarray,
                       tau: np.ndarray, p_racket: np.ndarray | None) -> tuple[LimitViolation | None, float, float]:
        """One segment: positions and speeds from their exact extrema (per joint, (7,) each), torques and
        racket clearance on the grid ts (local times [s]) of torque_dt_s: tau (n, 7) [N m] and p_racket (n, 3)
        [m] there, or None without the table check. Returns (earliest violation, peak speed ratio, peak
        torque ratio).

        A position or speed violation is reported at the first time the limit is broken (exact), with the
        joint's extreme beyond it as the value.
        """
        c = self.checks
        t0 = seg.t0_ns
        found: list[LimitViolation] = []

        broken = _first_broken(seg.coeffs, seg.duration_s, q_ext, self.q_lo, self.q_hi)
        if broken is not None:
            j, value, limit, t = broken
            found.append(LimitViolation("position", j + 1, value, limit, t0 + round(t * 1e9), i))
        broken = _first_broken(polynomial_derivative(seg.coeffs), seg.duration_s, qd_ext, -self.qd_lim, self.qd_lim)
        if broken is not None:
            j, value, _, t = broken
            found.append(LimitViolation("velocity", j + 1, value, float(self.qd_lim[j]), t0 + round(t * 1e9), i))
        peak_v = float(np.max(np.maximum(-qd_ext.lo, qd_ext.hi) / self.arm.qd_max))
        # torques (the driver's feed-forward) and racket clearance on the grid ts, computed by check()
        peak_tau = float(np.max(np.abs(tau) / self.arm.tau_max))
        over = np.abs(tau) > self.tau_lim
        if over.any():
            k = int(np.argmax(over.any(axis=1)))
            j = int(np.argmax(np.abs(tau[k]) / self.tau_lim))
            found.append(LimitViolation("torque", j + 1, float(tau[k, j]), float(self.tau_lim[j]),
                                        t0 + round(ts[k] * 1e9), i))
        if p_racket is not None:
            over_table = (np.abs(p_racket[:, 0]) <= c.table_half_x) & (np.abs(p_racket[:, 1]) <= c.table_half_y)
            low = over_table & (p_racket[:, 2] - c.table_z < c.table_clearance)
            if low.any():
                k = int(np.argmax(low))
                found.append(LimitViolation("table", 0, float(p_racket[k, 2] - c.table_z), c.table_clearance,
                                            t0 + round(ts[k] * 1e9), i))
        first = min(found, key=lambda v: v.t_ns) if found else None
        return first, peak_v, peak_tau


def _first_broken(coeffs: np.ndarray, T: float, ext: Extrema, lo: np.ndarray,
                  hi: np.ndarray) -> tuple[int, float, float, float] | None:
    """The limit of [lo, hi] (7,) that the polynomials coeffs (k, 7) on [0, T] [s] break first, or None.

    Returns (joint index, the joint's extreme beyond the limit, the limit, first local time beyond it [s]),
    the earliest over joints and sides (on a tie the lower joint). ext: exact extrema of the same
    polynomials; only the joints that break a limit are solved for their first time beyond it.
    """
    bad = np.concatenate([ext.lo < lo, ext.hi > hi])
    if not bad.any():
        return None
    k = np.flatnonzero(bad)
    j, upper = k % 7, k >= 7
    limit = np.concatenate([lo, hi])[k]
    t = first_times_beyond(coeffs[:, j], limit, upper, 0.0, T)
    t = np.where(np.isnan(t), np.concatenate([ext.t_lo, ext.t_hi])[k], t)  # a touch lost to rounding: the peak
    m = int(np.lexsort((j, t))[0])
    return int(j[m]), float(np.concatenate([ext.lo, ext.hi])[k[m]]), float(limit[m]), float(t[m])
