"""Safety rules of the driver, above the backend, so they are the same in simulation and in the lab.

- `malformed_reason`: a trajectory that is not a well-formed JointTrajectory (wrong type, length, NaN,
  gaps between segments) never gets near the arm. Decoding from the bus already checks this; the driver
  checks again because in-process callers can hand it anything.
- `TrajectoryChecker`: the part of a trajectory that will run must stay inside the joint limits less a
  margin and within qd_max (both exact: `interfaces.trajectory.quintic_extrema`, the extremes of each
  quintic from the roots of its derivative, as the planner checks them), and its feed-forward torque
  (`services.arm_model.quintic_feedforward_torque`: RNEA + joint damping) must stay within tau_max
  (sampled).
- `clamp_torque`: whatever the controller computes, the torque sent is within tau_max.
- `state_fault`: a measured state far outside the limits (a sensor fault, a collision, a runaway) is a
  fault, as the WAM's own safety module treats a velocity fault.
"""

from __future__ import annotations

import operator

import numpy as np

from interfaces.messages import CONTIGUITY_NS, MAX_SEGMENT_S, MAX_SEGMENTS, N_JOINTS, JointTrajectory, TrajectorySegment
from interfaces.trajectory import quintic_extrema, sample_times_s
from services.arm_model import ArmModel, quintic_feedforward_torque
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
        self.dt_s = config.torque_check_dt_s
        self.max_samples = config.torque_check_max_samples

    def check(self, traj: JointTrajectory, from_ns: int) -> tuple[str, str] | None:
        """(kind, reason) if the part of `traj` from `from_ns` on breaks a limit, else None.

        kind is 'limits' (joint position or speed) or 'torque'. `traj` must be well formed.
        """
        from_ns = operator.index(from_ns)
        t_start = traj.segments[0].t0_ns
        reason = self._check_kinematics(traj, from_ns, t_start)
        if reason is not None:
            return "limits", reason
        reason = self._check_torques(traj, from_ns, t_start)
        return None if reason is None else ("torque", reason)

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

    def sample_times(self, traj: JointTrajectory, from_ns: int) -> list[tuple[int, np.ndarray]]:
        """(segment index, local times [s]) at which the torque check evaluates the trajectory.

        At most dt_s apart, sparser if the part that runs would need more than max_samples.
        """
        spans = [(i, s) for i, seg in enumerate(traj.segments) if (s := _span(seg, from_ns)) is not None]
        total = sum(tb - ta for _, (ta, tb) in spans)
        dt = max(self.dt_s, total / self.max_samples)
        return [(i, sample_times_s(ta, tb, dt)) for i, (ta, tb) in spans]

    def _check_torques(self, traj: JointTrajectory, from_ns: int, t_start: int) -> str | None:
        """Feed-forward torque of the part that runs, at the sample times, within tau_limit."""
        for i, t in self.sample_times(traj, from_ns):
            seg = traj.segments[i]
            tau = quintic_feedforward_torque(self.arm, seg.coeffs, t, self._pool)
            over = np.abs(tau) > self.tau_limit
            if over.any():
                k = int(np.argmax(over.any(axis=1)))
                j = int(np.argmax(np.abs(tau[k]) / self.tau_limit))
                at = (seg.t0_ns - t_start) / 1e9 + t[k]
                share = "" if self.tau_fraction == 1.0 else f" ({self.tau_fraction:g} of {self.arm.tau_max[j]})"
                return (f"joint {j + 1} needs {tau[k, j]:+.2f} N m at {at:.3f} s (segment {i}), beyond its torque "
                        f"limit {self.tau_limit[j]:.2f} N m{share}")
        return None


def clamp_torque(tau: np.ndarray, tau_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(tau clipped to +-tau_max [N m], which joints were clipped)."""
    saturated = np.abs(tau) > tau_max
    return np.clip(tau, -tau_max, tau_max), saturated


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
