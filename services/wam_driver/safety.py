"""Safety rules of the driver, above the backend, so they are the same in simulation and in the lab.

- `malformed_reason`: a trajectory that is not a well-formed JointTrajectory (wrong type, length, NaN,
  gaps between segments) never gets near the arm. Decoding from the bus already checks this; the driver
  checks again because in-process callers can hand it anything.
- `TrajectoryChecker`: the part of a trajectory that will run must stay inside the joint limits less a
  margin and within qd_max (both exact: `interfaces.trajectory.quintic_extrema`, the extremes of each
  quintic from the roots of its derivative, as the planner checks them), and its feed-forward torque
  (`services.arm_model.feedforward_torque`: RNEA + joint damping) must stay within tau_max at every control
  tick it would be executed at (the driver commands only at ticks; `TorqueWork`, resumable so that the
  cost can be spread over ticks). `bounds`: no longer than `max_trajectory_s`, at most
  `max_trajectory_segments` segments, so that the exact check has a bounded cost.
- `clamp_torque`: whatever the controller computes, the torque sent is within tau_max.
- `state_fault`: a measured state far outside the limits (a sensor fault, a collision, a runaway) is a
  fault, as the WAM's own safety module treats a velocity fault.
"""

from __future__ import annotations

import operator

import numpy as np

from interfaces.messages import CONTIGUITY_NS, MAX_SEGMENT_S, MAX_SEGMENTS, N_JOINTS, JointTrajectory, TrajectorySegment
from interfaces.trajectory import quintic_extrema
from services.arm_model import ArmModel, feedforward_torque
from services.wam_driver.config import DriverConfig

#: Rounding allowance of the limit checks [rad, rad/s]: a plan that ends exactly on a limit is not refused
#: for the last bit of a polynomial evaluation (the margins are the safety, not this).
LIMIT_EPS = 1e-9


def malformed_reason(traj: object) -> str | None:
    """Why `traj` is not a well-formed JointTrajectory for 7 joints, or None if it is."""
    if not isinstance(traj, JointTrajectory):
        return f"not a JointTrajectory but a {type(traj).__name__}"
    segments = getattr(traj, "segments", None)
    if not isinstance(segments, tuple | list) or not 1 <= len(segments) <= MAX_SEGMENTS:
        n = len(segments) if isinstance(segments, tuple | list) else type(segments).__name__
        return f"segments: expected 1 to {MAX_SEGMENTS} segments, got {n}"
    previous_end: int | None = None
    for i, seg in enumerate(segments):
        where = f"segments[{i}]"
        if not isinstance(seg, TrajectorySegment):
            return f"{where}: not a TrajectorySegment but a {type(seg).__name__}"
        t0 = seg.t0_ns
        if isinstance(t0, bool) or not isinstance(t0, int | np.integer) or t0 < 0:
            return f"{where}.t0_ns: expected an integer >= 0 [ns], got {t0!r}"
        T = seg.duration_s
        if isinstance(T, bool) or not isinstance(T, float | int) or not (1e-6 <= T <= MAX_SEGMENT_S):
            return f"{where}.duration_s: expected a number in [1e-06, {MAX_SEGMENT_S}] s, got {T!r}"
        c = seg.coeffs
        if not isinstance(c, np.ndarray) or c.shape != (6, N_JOINTS) or c.dtype.kind != "f":
            shape = getattr(c, "shape", type(c).__name__)
            return f"{where}.coeffs: expected a (6, {N_JOINTS}) float array, got {shape}"
        if not np.isfinite(c).all():
            return f"{where}.coeffs: not finite"
        if previous_end is not None and abs(int(t0) - previous_end) > CONTIGUITY_NS:
            return (f"{where}.t0_ns: starts {int(t0) - previous_end} ns after the end of segment {i - 1} "
                    f"(tolerance {CONTIGUITY_NS} ns)")
        previous_end = int(t0) + round(T * 1e9)
    return None


def _span(seg: TrajectorySegment, from_ns: int) -> tuple[float, float] | None:
    """Local time range [s] of `seg` that runs at or after from_ns, or None if it is all before."""
    if seg.end_ns < from_ns:
        return None
    return max(0.0, (from_ns - seg.t0_ns) / 1e9), seg.end_ns / 1e9 - seg.t0_ns / 1e9


class TrajectoryChecker:
    """Joint position, speed and feed-forward torque limits of a trajectory, from a given time on."""

    def __init__(self, arm: ArmModel, config: DriverConfig) -> None:
        self.arm = arm
        self._pool = arm.new_pool()  # scratch of the torque check
        self.q_lo = arm.q_min + config.q_margin_rad
        self.q_hi = arm.q_max - config.q_margin_rad
        self.margin = config.q_margin_rad
        self.qd_max = arm.qd_max.copy()
        self.tau_limit = arm.tau_max * config.tau_ff_fraction
        self.tau_fraction = config.tau_ff_fraction
        self.period_ns = config.control_period_ns
        self.max_segments = config.max_trajectory_segments
        self.max_duration_ns = round(config.max_trajectory_s * 1e9)

    def check(self, traj: JointTrajectory, from_ns: int, tick_ns: int | None = None) -> tuple[str, str] | None:
        """(kind, reason) if the part of `traj` from `from_ns` on breaks a limit, else None.

        kind is 'limits' (joint position or speed) or 'torque'; the torques are checked at the control ticks
        on the grid of tick_ns (default: a tick at from_ns). `traj` must be well formed.
        """
        from_ns = operator.index(from_ns)
        reason = self.check_kinematics(traj, from_ns)
        if reason is not None:
            return "limits", reason
        reason = self.torque_work(traj, from_ns, from_ns if tick_ns is None else tick_ns).run(None)
        return None if reason is None else ("torque", reason)

    def check_kinematics(self, traj: JointTrajectory, from_ns: int) -> str | None:
        """Why the part of `traj` from from_ns on leaves the joint limits (less the margin) or qd_max, or None."""
        return self._check_kinematics(traj, operator.index(from_ns), traj.segments[0].t0_ns)

    def _check_kinematics(self, traj: JointTrajectory, from_ns: int, t_start: int) -> str | None:
        """Joint positions and speeds of the part that runs, from their exact extrema (all segments at once)."""
        spans = [(i, seg, span) for i, seg in enumerate(traj.segments) if (span := _span(seg, from_ns)) is not None]
        if not spans:
            return None
        n = len(spans)
        q_ext, qd_ext = quintic_extrema(np.concatenate([seg.coeffs for _, seg, _ in spans], axis=1),
                                        np.repeat([span[0] for _, _, span in spans], N_JOINTS),
                                        np.repeat([span[1] for _, _, span in spans], N_JOINTS))
        lo, t_lo, hi, t_hi = (x.reshape(n, N_JOINTS) for x in q_ext)
        dlo, t_dlo, dhi, t_dhi = (x.reshape(n, N_JOINTS) for x in qd_ext)
        for k, (i, seg, _) in enumerate(spans):  # segment by segment: positions first, then speeds
            at = (seg.t0_ns - t_start) / 1e9  # segment start, in s after the trajectory's start
            low, high = lo[k] < self.q_lo - LIMIT_EPS, hi[k] > self.q_hi + LIMIT_EPS
            if low.any() or high.any():
                j = int(np.argmax(low | high))
                value, t, limit = ((lo[k, j], t_lo[k, j], self.arm.q_min[j]) if low[j]
                                   else (hi[k, j], t_hi[k, j], self.arm.q_max[j]))
                return (f"joint {j + 1} reaches {value:.4f} rad at {at + t:.3f} s (segment {i}), beyond its "
                        f"limit {limit:+.3f} rad {'plus' if low[j] else 'less'} the margin {self.margin} rad")
            fast = np.maximum(-dlo[k], dhi[k]) > self.qd_max + LIMIT_EPS
            if fast.any():
                j = int(np.argmax(fast))
                value, t = (dlo[k, j], t_dlo[k, j]) if -dlo[k, j] > dhi[k, j] else (dhi[k, j], t_dhi[k, j])
                return (f"joint {j + 1} reaches {value:+.3f} rad/s at {at + t:.3f} s (segment {i}), beyond "
                        f"its speed limit {self.qd_max[j]} rad/s")
        return None

    def bounds(self, traj: JointTrajectory) -> str | None:
        """Why a well-formed trajectory is too long or has too many segments to take, or None."""
        t0_ns, end_ns = traj.segments[0].t0_ns, traj.segments[-1].end_ns
        if len(traj.segments) > self.max_segments:
            return f"{len(traj.segments)} segments, more than max_trajectory_segments = {self.max_segments}"
        if end_ns - t0_ns > self.max_duration_ns:
            return (f"lasts {(end_ns - t0_ns) / 1e9:.3f} s, more than max_trajectory_s = "
                    f"{self.max_duration_ns / 1e9:g} s (the driver holds by itself after a trajectory ends)")
        return None

    def torque_work(self, traj: JointTrajectory, from_ns: int, tick_ns: int) -> TorqueWork:
        """The feed-forward torque check of `traj` at every control tick from from_ns on, ticks on the grid of
        tick_ns (a tick at or before from_ns), to run in pieces (`TorqueWork.run`)."""
        return TorqueWork(self, traj, from_ns, tick_ns)


class TorqueWork:
    """The exact torque check of one trajectory: RNEA + damping at every control tick it would run at.

    The driver commands only at ticks, so the ticks are what must stay within tau_limit: one row per tick
    from the first tick at or after from_ns to the trajectory's end, except that a segment that does not move
    (coefficients of t^1..t^5 all zero: q constant, qd = qdd = 0) is checked at its first tick only. Rows are
    evaluated in batches (`feedforward_torque`, rneaInParallel) of at most `budget` per `run`, so a long
    check can be spread over ticks.
    """

    def __init__(self, checker: TrajectoryChecker, traj: JointTrajectory, from_ns: int, tick_ns: int) -> None:
        from_ns, tick_ns = operator.index(from_ns), operator.index(tick_ns)
        self._checker = checker
        segs = traj.segments
        self._t_start = segs[0].t0_ns
        self._t0s = [seg.t0_ns for seg in segs]
        self._coeffs = np.stack([seg.coeffs for seg in segs])  # (S, 6, 7)
        period = checker.period_ns
        first = tick_ns + -(-(from_ns - tick_ns) // period) * period  # first tick at or after from_ns
        end = segs[-1].end_ns
        n = (end - first) // period + 1 if end >= first else 0
        rel = np.arange(n, dtype=np.int64) * period  # tick times after `first` [ns]
        t0_rel = np.array([seg.t0_ns - first for seg in segs], dtype=np.int64)
        idx = np.searchsorted(t0_rel, rel, side="right") - 1  # the later segment wins at a boundary (evaluate)
        keep = idx >= 0
        still = ~np.any(self._coeffs[:, 1:, :] != 0.0, axis=(1, 2))  # segments that do not move
        if still.any():
            first_of_segment = np.ones(n, dtype=bool)
            first_of_segment[1:] = idx[1:] != idx[:-1]
            keep &= ~still[np.maximum(idx, 0)] | first_of_segment
        self._idx = idx[keep]
        self._t = (rel[keep] - t0_rel[self._idx]) / 1e9  # local time in the segment [s]
        self._first = first
        self.cursor = 0
        self.ticks = n  #: control ticks the trajectory covers from from_ns on

    @property
    def rows(self) -> int:
        """Inverse dynamics evaluations the whole check takes."""
        return len(self._idx)

    @property
    def done(self) -> bool:
        return self.cursor >= len(self._idx)

    def run(self, budget: int | None) -> str | None:
        """Check up to `budget` more rows (all with None); the reason of the first tick beyond the limit, else None."""
        c = self._checker
        stop = len(self._idx) if budget is None else min(len(self._idx), self.cursor + max(int(budget), 0))
        if stop <= self.cursor:
            return None
        idx, t = self._idx[self.cursor:stop], self._t[self.cursor:stop, None]
        self.cursor = stop
        a = self._coeffs[idx]  # (m, 6, 7)
        q = ((((a[:, 5] * t + a[:, 4]) * t + a[:, 3]) * t + a[:, 2]) * t + a[:, 1]) * t + a[:, 0]
        qd = (((5 * a[:, 5] * t + 4 * a[:, 4]) * t + 3 * a[:, 3]) * t + 2 * a[:, 2]) * t + a[:, 1]
        qdd = ((20 * a[:, 5] * t + 12 * a[:, 4]) * t + 6 * a[:, 3]) * t + 2 * a[:, 2]
        tau = feedforward_torque(c.arm, q, qd, qdd, c._pool)
        over = np.abs(tau) > c.tau_limit
        if not over.any():
            return None
        k = int(np.argmax(over.any(axis=1)))
        j = int(np.argmax(np.abs(tau[k]) / c.tau_limit))
        i = int(idx[k])
        at = (self._t0s[i] - self._t_start) / 1e9 + float(t[k, 0])  # after the trajectory's start [s]
        share = "" if c.tau_fraction == 1.0 else f" ({c.tau_fraction:g} of {c.arm.tau_max[j]})"
        return (f"joint {j + 1} needs {tau[k, j]:+.2f} N m at {at:.3f} s (segment {i}, a control tick), beyond its "
                f"torque limit {c.tau_limit[j]:.2f} N m{share}")


def clamp_torque(tau: np.ndarray, tau_max: np.ndarray,
                 tau_min: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(tau clipped to +-tau_max [N m], which joints were clipped); tau_min: -tau_max, if the caller keeps it.

    minimum(maximum(...)) is what np.clip computes, bit for bit, at a third of its overhead for 7 values."""
    saturated = np.abs(tau) > tau_max
    return np.minimum(np.maximum(tau, -tau_max if tau_min is None else tau_min), tau_max), saturated


class StateLimits:
    """`state_fault` for the driver's tick: the bounds computed once, and a measured state inside them judged
    with plain float comparisons (a few numpy calls on 7 values cost more than the comparisons); a state
    outside them, or anything unusual, gets `state_fault` itself, so the verdict and its reason are the same."""

    def __init__(self, arm: ArmModel, config: DriverConfig) -> None:
        self._arm, self._config = arm, config
        beyond = config.fault_q_beyond_limit_rad
        self._q_lo = (arm.q_min - beyond).tolist()  # the same float64 sums state_fault compares with
        self._q_hi = (arm.q_max + beyond).tolist()
        qd_max = (config.fault_qd_factor * arm.qd_max).tolist()
        self._qd_lo = [-x for x in qd_max]
        self._qd_hi = qd_max

    def fault(self, q: np.ndarray, qd: np.ndarray) -> str | None:
        """Why the measured state (q [rad], qd [rad/s], 7 finite values each) is a fault, or None."""
        ql, qdl = q.tolist(), qd.tolist()
        if (all(map(operator.le, self._q_lo, ql)) and all(map(operator.le, ql, self._q_hi))
                and all(map(operator.le, self._qd_lo, qdl)) and all(map(operator.le, qdl, self._qd_hi))):
            return None
        return state_fault(q, qd, self._arm, self._config)


def state_fault(q: np.ndarray, qd: np.ndarray, arm: ArmModel, config: DriverConfig) -> str | None:
    """Why a measured state is a fault (far beyond a joint limit or too fast), or None."""
    beyond = config.fault_q_beyond_limit_rad
    low, high = q < arm.q_min - beyond, q > arm.q_max + beyond
    if low.any() or high.any():
        j = int(np.argmax(low | high))
        limit = arm.q_min[j] if low[j] else arm.q_max[j]
        return f"joint {j + 1} measured at {q[j]:+.3f} rad, more than {beyond} rad beyond its limit {limit:+.3f} rad"
    fast = np.abs(qd) > config.fault_qd_factor * arm.qd_max
    if fast.any():
        j = int(np.argmax(fast))
        return (f"joint {j + 1} measured at {qd[j]:+.2f} rad/s, above {config.fault_qd_factor:g} x its speed limit "
                f"{arm.qd_max[j]} rad/s")
    return None
