"""Safety rules of the driver, above the backend, so they are the same in simulation and in the lab.

- `malformed_reason`: a trajectory that is not a well-formed JointTrajectory (wrong type, length, NaN,
  gaps between segments) never gets near the arm. Decoding from the bus already checks this; the driver
  checks again because in-process callers can hand it anything.
- `TrajectoryChecker`: the part of a trajectory that will run must stay inside the joint limits less a
  margin and within qd_max (both exact: the extremes of each quintic are found from the roots of its
  derivative), and its feed-forward torque (RNEA + joint damping) must stay within tau_max (sampled).
- `clamp_torque`: whatever the controller computes, the torque sent is within tau_max.
- `state_fault`: a measured state far outside the limits (a sensor fault, a collision, a runaway) is a
  fault, as the WAM's own safety module treats a velocity fault.
"""

from __future__ import annotations

import math
import operator

import numpy as np
import pinocchio as pin

from interfaces.messages import CONTIGUITY_NS, MAX_SEGMENT_S, MAX_SEGMENTS, N_JOINTS, JointTrajectory, TrajectorySegment
from services.arm_model import ArmModel
from services.wam_driver.config import DriverConfig

_D1 = np.array([1.0, 2.0, 3.0, 4.0, 5.0])  # d/dt of a quintic: coefficient factors of a1..a5
_D2 = np.array([2.0, 6.0, 12.0, 20.0])  # d2/dt2: factors of a2..a5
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


def _roots_in(dc: np.ndarray, ta: float, tb: float) -> np.ndarray:
    """Real parts of the roots of the polynomials dc (ascending, (d+1, n)) clipped to [ta, tb] -> (n, d).

    One batched eigenvalue call on the companion matrices (in time scaled by tb, for conditioning);
    np.roots only for a polynomial whose leading coefficient vanishes. All roots' real parts are kept: a
    spurious candidate only adds a sample, and a double root (complex by rounding) is never lost.
    """
    d, n = dc.shape[0] - 1, dc.shape[1]
    out = np.full((n, d), ta)
    scale = tb if tb > 0 else 1.0
    u = dc * scale ** np.arange(d + 1)[:, None]
    size = np.abs(u).max(axis=0)
    regular = np.abs(u[-1]) > 1e-9 * size
    if regular.any():
        monic = u[:-1, regular] / u[-1, regular]  # (d, g)
        companion = np.zeros((monic.shape[1], d, d))
        companion[:, np.arange(1, d), np.arange(d - 1)] = 1.0
        companion[:, :, -1] = -monic.T
        out[regular] = np.linalg.eigvals(companion).real * scale
    for j in np.flatnonzero(~regular & (size > 0)):
        roots = np.roots(u[::-1, j]).real * scale
        out[j, :len(roots)] = roots
    return np.clip(out, ta, tb)


def _extremes(c: np.ndarray, ta: float, tb: float) -> tuple[np.ndarray, ...]:
    """Per column of c (ascending coefficients (k, n)) on [ta, tb]: (min, t_min, max, t_max), exact."""
    k = c.shape[0]
    t = np.concatenate([np.full((c.shape[1], 2), (ta, tb)), _roots_in(c[1:] * np.arange(1, k)[:, None], ta, tb)],
                       axis=1)
    v = np.zeros_like(t)
    for a in c[::-1]:
        v = v * t + a[:, None]
    rows = np.arange(c.shape[1])
    i_min, i_max = v.argmin(axis=1), v.argmax(axis=1)
    return v[rows, i_min], t[rows, i_min], v[rows, i_max], t[rows, i_max]


class TrajectoryChecker:
    """Joint position, speed and feed-forward torque limits of a trajectory, from a given time on."""

    def __init__(self, arm: ArmModel, config: DriverConfig) -> None:
        self.arm = arm
        self._data = arm.model.createData()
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
        for i, seg in enumerate(traj.segments):
            span = _span(seg, from_ns)
            if span is None:
                continue
            ta, tb = span
            at = (seg.t0_ns - t_start) / 1e9  # segment start, in s after the trajectory's start
            lo, t_lo, hi, t_hi = _extremes(seg.coeffs, ta, tb)
            low, high = lo < self.q_lo - LIMIT_EPS, hi > self.q_hi + LIMIT_EPS
            if low.any() or high.any():
                j = int(np.argmax(low | high))
                value, t, limit = (lo[j], t_lo[j], self.arm.q_min[j]) if low[j] else (hi[j], t_hi[j], self.arm.q_max[j])
                return (f"joint {j + 1} reaches {value:.4f} rad at {at + t:.3f} s (segment {i}), beyond its "
                        f"limit {limit:+.3f} rad {'plus' if low[j] else 'less'} the margin {self.margin} rad")
            dlo, t_dlo, dhi, t_dhi = _extremes(seg.coeffs[1:] * _D1[:, None], ta, tb)
            fast = np.maximum(-dlo, dhi) > self.qd_max + LIMIT_EPS
            if fast.any():
                j = int(np.argmax(fast))
                value, t = (dlo[j], t_dlo[j]) if -dlo[j] > dhi[j] else (dhi[j], t_dhi[j])
                return (f"joint {j + 1} reaches {value:+.3f} rad/s at {at + t:.3f} s (segment {i}), beyond "
                        f"its speed limit {self.qd_max[j]} rad/s")
        return None

    def sample_times(self, traj: JointTrajectory, from_ns: int) -> list[tuple[int, np.ndarray]]:
        """(segment index, local times [s]) at which the torque check evaluates the trajectory."""
        spans = [(i, _span(seg, from_ns)) for i, seg in enumerate(traj.segments)]
        spans = [(i, s) for i, s in spans if s is not None]
        total = sum(tb - ta for _, (ta, tb) in spans)
        dt = max(self.dt_s, total / self.max_samples)
        out = []
        for i, (ta, tb) in spans:
            n = max(1, math.ceil((tb - ta) / dt))
            out.append((i, np.linspace(ta, tb, n + 1)))  # both ends: boundaries are where torques jump
        return out

    def _check_torques(self, traj: JointTrajectory, from_ns: int, t_start: int) -> str | None:
        model, data, damping = self.arm.model, self._data, self.arm.model.damping
        for i, t in self.sample_times(traj, from_ns):
            seg = traj.segments[i]
            c = seg.coeffs
            tc = t[:, None]
            q = _poly_rows(c, tc)
            qd = _poly_rows(c[1:] * _D1[:, None], tc)
            qdd = _poly_rows(c[2:] * _D2[:, None], tc)
            tau = np.empty_like(q)
            for k in range(len(t)):
                tau[k] = pin.rnea(model, data, q[k], qd[k], qdd[k])
            tau += damping * qd
            over = np.abs(tau) > self.tau_limit
            if over.any():
                k = int(np.argmax(over.any(axis=1)))
                j = int(np.argmax(np.abs(tau[k]) / self.tau_limit))
                at = (seg.t0_ns - t_start) / 1e9 + t[k]
                share = "" if self.tau_fraction == 1.0 else f" ({self.tau_fraction:g} of {self.arm.tau_max[j]})"
                return (f"joint {j + 1} needs {tau[k, j]:+.2f} N m at {at:.3f} s (segment {i}), beyond its torque "
                        f"limit {self.tau_limit[j]:.2f} N m{share}")
        return None


def _poly_rows(c: np.ndarray, tc: np.ndarray) -> np.ndarray:
    """Polynomials with ascending coefficient rows c (k, n) at times tc (m, 1) -> (m, n)."""
    out = np.zeros((tc.shape[0], c.shape[1]))
    for a in c[::-1]:
        out = out * tc + a
    return out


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
