"""The driver's control core: trajectories in, one torque per control tick out. Pure: time is an argument.

A node feeds it four things and publishes what `tick` returns:

    core.submit(msg) / core.take_in(now_ns, ...) -> [Verdict]  JointTrajectories from the bus: a bounded
                                                 queue, checked within a budget of work per tick
    core.on_trajectory(msg, now_ns) -> Verdict   one trajectory checked at once (in-process callers)
    core.on_state(stamp_ns, q, qd, epoch) -> bool  the arm's measured state from the backend
    core.set_missing_peers(names)                the services the arm depends on that are not on the bus
    core.tick(now_ns)               -> Command   once per control period: tau to write (or None: brakes),
                                                 WamState / WamStatus contents

Queue and budget. `submit` keeps only the newest `queue_length` trajectories (older ones would be replaced
by the newer anyway; dropped and counted). `take_in` checks them oldest first, spending at most
`check_budget_per_tick` inverse dynamics evaluations (a trajectory's cheap checks count
`check_base_cost`); a torque check that needs more goes on at the next tick, and the trajectory is
joined at the time it is accepted. So the cost of refusals per tick is bounded whatever arrives.

Trajectories. The core keeps a plan: trajectories, each in force from a time on. A new trajectory
replaces the plan's future from its start t0 (or from now, if it starts in the past): the splice time
t_s = max(t0, now). It is accepted only if it is well formed, still runs at t_s, joins what would be
commanded at t_s without a jump (position and velocity within `splice_q_tol_rad`, `splice_qd_tol_rad_s`)
and keeps the joint, speed and feed-forward torque limits from t_s on (services.wam_driver.safety: exact
extrema for positions and speeds, the torque at every control tick), and is no longer than
`max_trajectory_s` with at most `max_trajectory_segments` segments.
What "would be commanded at t_s" is the plan's trajectory at t_s if it covers t_s, otherwise the hold
that the driver is in or will be in then. A future hold is a prediction (it will start from the measured
state), so a trajectory checked against one is checked again, against the real hold, when it starts.

Torque. tau = RNEA(q_d, qd_d, qdd_d) + damping qd_d + Kp (q_d - q) + Kd (qd_d - qd): the inverse
dynamics of the model (rigid bodies and rotor armature, pin.rnea; the MJCF's viscous joint damping)
does the work, the PD only corrects what the model gets wrong. Clamped to tau_max, every clamp counted.

Holding (the command watchdog). When no trajectory covers the present -- before the first one, after
one runs out, after a refusal with nothing running -- the core holds: the same control law on a quintic
that brings the arm from its measured (q, qd) at the first such tick to rest, then gravity compensation
plus PD on that posture. A trajectory that ends at time T is thus followed by a hold from the first tick
after T, less than one control period later.

Brakes (state `braked`, tick returns no torque and the node engages the backend's brakes): while a
required peer is missing (`set_missing_peers`, from the liveliness tokens the node watches), and for
`epoch_brake_ns` after a new epoch of the world. Then the core holds at the measured position and takes
trajectories again; trajectories that arrive while braked are refused.

Epochs and time. An arm state carries the epoch of the world it comes from (a restarted simulator starts a
new one at t = 0): a new epoch resets the time base (plan, queue, last tick and state) and brakes. Within
an epoch a state older than the last one is dropped and counted (`states_backwards`); only
`backwards_states_fault` of them in a row are a fault, so one forged state cannot stop the stack.

Faults (the state watchdog and the measured limits). An arm state older than `state_timeout_ns`, a
measured state far beyond the joint or speed limits, or time running backwards within an epoch is a
fault: tick returns no torque until `reset` (or a new epoch, for the timing faults). In the lab the
backend's deactivation then hands the arm to the WAM's safety module.
"""

from __future__ import annotations

import bisect
import math
import operator
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from interfaces.messages import N_JOINTS, JointTrajectory, WamState, WamStatus
from interfaces.trajectory import JointSample, evaluate, quintic_coeffs, time_span_ns
from services.arm_model import ArmModel, load_arm_model
from services.wam_driver.config import DriverConfig
from services.wam_driver.safety import StateLimits, TorqueWork, TrajectoryChecker, clamp_torque, malformed_reason

REASON_MAX_BYTES = 256  #: WamStatus.reason limit
COUNTER_NAMES = (
    "ticks", "commands", "states", "states_refused", "states_backwards", "epochs",
    "trajectories", "accepted", "completed", "dropped_superseded", "dropped_epoch",
    "refused_malformed", "refused_bounds", "refused_fault", "refused_braked", "refused_no_state",
    "refused_late", "refused_splice", "refused_limits", "refused_torque", "refused_at_start",
    "checks_deferred", "holds", "braked_ticks", "peer_losses",
    "faults", "fault_state_timeout", "fault_state_limits", "fault_time", "fault_control", "resets",
    "saturated_ticks", *(f"saturated_j{j}" for j in range(1, N_JOINTS + 1)),
)
#: The fault kinds that a new epoch of the world clears (its clock starts again; nothing about the arm).
EPOCH_CLEARS = ("fault_time", "fault_state_timeout")


@dataclass(frozen=True)
class Verdict:
    """The answer to one trajectory."""

    accepted: bool
    reason: str  #: what happened, for logs and the status ("accepted trajectory 3 from ...", or why not)
    seq: int | None  #: the trajectory's seq (None if it was too malformed to have one)


@dataclass(frozen=True)
class Command:
    """Everything one tick decided: what to write to the backend and what to publish."""

    stamp_ns: int  #: time of the tick [ns]
    tau: np.ndarray | None  #: joint torques to write [N m], within tau_max; None: write nothing
    state: str  #: one of WAM_STATES
    reason: str  #: why the driver is in this state (and the latest refusal, if any), <= 256 bytes
    counters: dict[str, int]  #: counter name -> count since start
    q: np.ndarray | None = None  #: measured joint angles used [rad] (None before the first state)
    qd: np.ndarray | None = None  #: measured joint velocities used [rad/s]
    q_desired: np.ndarray | None = None  #: desired joint angles at stamp_ns [rad] (None without a command)
    qd_desired: np.ndarray | None = None  #: desired joint velocities [rad/s]
    tau_requested: np.ndarray | None = None  #: control law output before clamping [N m]
    saturated: np.ndarray | None = None  #: per joint: was tau clamped to tau_max
    trajectory_seq: int | None = None  #: seq of the trajectory being tracked (None when holding)

    def wam_state(self, tau_sent: ArrayLike | None = None) -> WamState | None:
        """WamState of this tick, with the torque the backend reports as sent (zero on the brakes); None if
        there is nothing to report (idle, fault)."""
        if self.q is None or self.q_desired is None:
            return None
        tau = self.tau if tau_sent is None else np.asarray(tau_sent, dtype=float)
        tau = np.zeros(N_JOINTS) if tau is None else tau
        return WamState(stamp_ns=self.stamp_ns, q=self.q, qd=self.qd, tau=tau, q_desired=self.q_desired,
                        tracking_error=self.q_desired - self.q)

    def wam_state_values(self, tau_sent: ArrayLike | None = None) -> tuple[int, np.ndarray, np.ndarray, np.ndarray,
                                                                         np.ndarray, np.ndarray] | None:
        """The fields of `wam_state(tau_sent)` in order (stamp_ns, q, qd, tau, q_desired, tracking_error), for
        a publisher that packs them without building the message (Publisher.put_packed); None as there."""
        if self.q is None or self.q_desired is None:
            return None
        tau = self.tau if tau_sent is None else np.asarray(tau_sent, dtype=float)
        tau = _ZEROS if tau is None else tau
        return self.stamp_ns, self.q, self.qd, tau, self.q_desired, self.q_desired - self.q

    def wam_status(self, extra_counters: dict[str, int] | None = None) -> WamStatus:
        """WamStatus of this tick; extra_counters (the node's, e.g. decode errors per key) join the core's."""
        counters = self.counters if not extra_counters else {**self.counters, **extra_counters}
        return WamStatus(stamp_ns=self.stamp_ns, state=self.state, reason=self.reason, counters=counters)


_ZEROS = np.zeros(N_JOINTS)
_ZEROS.setflags(write=False)


class _Quintic:
    """`eval_quintic` of one quintic (6, 7) for the tick, with q, qd and qdd stacked in one (3, 7) Horner:
    x <- x t + c five times, so 11 numpy calls instead of ~30. The same IEEE operations in the same order
    (the derivatives' factors 5 a5, 20 a5, ... made once, as eval_quintic makes them), so the same numbers,
    bit for bit but for the sign of a zero (tests/unit/test_driver_core.py)."""

    __slots__ = ("_first", "_steps")

    def __init__(self, coeffs: np.ndarray) -> None:
        a0, a1, a2, a3, a4, a5 = coeffs
        z = np.zeros_like(a0)
        steps = [np.array(rows) for rows in ((a5, z, z), (a4, 5 * a5, z), (a3, 4 * a4, 20 * a5),
                                              (a2, 3 * a3, 12 * a4), (a1, 2 * a2, 6 * a3), (a0, a1, 2 * a2))]
        self._first, self._steps = steps[0], steps[1:]

    def at(self, t: float) -> JointSample:
        """(q, qd, qdd) at local time t [s]: rows of a fresh array."""
        x = self._first.copy()
        for c in self._steps:
            x *= t
            x += c
        return x[0], x[1], x[2]


@dataclass
class _Entry:
    """One trajectory of the plan, in force from from_ns until the next entry's from_ns."""

    traj: JointTrajectory
    from_ns: int
    end_ns: int
    seq: int
    recheck: bool  #: its splice was checked against a predicted hold: check again when it starts
    started: bool = False
    _t0s: list[int] = field(init=False)
    _quintics: list[_Quintic] = field(init=False)

    def __post_init__(self) -> None:
        self._t0s = [seg.t0_ns for seg in self.traj.segments]
        self._quintics = [_Quintic(seg.coeffs) for seg in self.traj.segments]

    def sample(self, t_ns: int) -> JointSample | None:
        """`interfaces.trajectory.evaluate(traj, t_ns)`, the same rule for which segment holds t_ns, by _Quintic."""
        segments = self.traj.segments
        i = bisect.bisect_right(self._t0s, t_ns) - 1
        if i < 0 or (i == len(segments) - 1 and t_ns > segments[i].end_ns):
            return None
        return self._quintics[i].at((t_ns - self._t0s[i]) / 1e9)


@dataclass
class _Pending:
    """A trajectory past its cheap checks whose torque check is under way (possibly over several ticks)."""

    traj: JointTrajectory
    seq: int
    from_ns: int  #: its splice time when the check began; it is checked from here on
    began_ns: int  #: the tick at which the check began
    work: TorqueWork


@dataclass
class _Hold:
    """A quintic from (q0, qd0) at t0_ns to rest at q_target, then rest there."""

    t0_ns: int
    coeffs: np.ndarray  #: (6, 7)
    duration_ns: int
    q_target: np.ndarray
    reason: str
    _rest: JointSample = field(init=False)
    _quintic: _Quintic = field(init=False)

    def __post_init__(self) -> None:
        zero = np.zeros(N_JOINTS)
        self._rest = (self.q_target, zero, zero)
        self._quintic = _Quintic(self.coeffs)

    def at(self, t_ns: int) -> JointSample:
        dt_ns = t_ns - self.t0_ns
        if dt_ns >= self.duration_ns:
            return self._rest
        return self._quintic.at(max(dt_ns, 0) / 1e9)


def _all_finite(x: np.ndarray) -> bool:
    """Whether a few float64 values hold no NaN or inf: their sum is finite then (~5x cheaper than
    np.isfinite(x).all() for 7 values); a finite sum that overflowed is checked exactly."""
    return math.isfinite(sum(x.tolist())) or bool(np.isfinite(x).all())


def _truncate(text: str, limit: int = REASON_MAX_BYTES) -> str:
    data = text.encode("utf-8")
    if len(data) <= limit:
        return text
    return data[:limit - 3].decode("utf-8", errors="ignore") + "..."


class DriverCore:
    """Trajectory tracking with safety for the 7-DoF WAM; see the module docstring for the rules."""

    def __init__(self, config: DriverConfig | None = None, arm: ArmModel | None = None) -> None:
        """config: defaults if None; arm: a loaded model to share (default: load config.model_path)."""
        self.config = config = config if config is not None else DriverConfig()
        self.arm = arm = arm if arm is not None else load_arm_model(config.model_path)
        self._pool = arm.new_pool()  # for feedforward_torque, the planner's and the checker's inverse dynamics
        self._kp = np.array(config.kp)
        self._kd = np.array(config.kd)
        self._tau_max = arm.tau_max.copy()
        self._tau_min = -self._tau_max
        self._state_limits = StateLimits(arm, config)
        self._damping = arm.model.damping.copy()  # [N m s/rad], as feedforward_torque adds it
        self.checker = TrajectoryChecker(arm, config)
        self._hold_lo = self.checker.q_lo
        self._hold_hi = self.checker.q_hi
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)
        self._sat_keys = tuple(f"saturated_j{j}" for j in range(1, N_JOINTS + 1))
        self._entries: list[_Entry] = []
        self._hold: _Hold | None = None
        self._fault: str | None = None
        self._fault_kind = ""
        self._refusal: str | None = None
        self._state_stamp_ns: int | None = None
        self._q = np.zeros(N_JOINTS)
        self._qd = np.zeros(N_JOINTS)
        self._last_tick_ns: int | None = None
        self._queue: deque[JointTrajectory] = deque()
        self._pending: _Pending | None = None
        self._epoch: int | None = None
        self._epoch_brake_until_ns: int | None = None
        self._backwards_run = 0
        self._missing: tuple[str, ...] = ()
        self._last_accepted_seq: int | None = None

    # ---- inputs --------------------------------------------------------------------------------------
    def on_state(self, stamp_ns: int, q: ArrayLike, qd: ArrayLike, epoch: int | None = None) -> bool:
        """Take a measured state (stamp_ns [ns], q [rad], qd [rad/s], the world's epoch if it has one).

        False (and counted) if refused: malformed, or older than the last state of the same epoch (dropped;
        `backwards_states_fault` in a row are a fault). A new epoch resets the time base and brakes.
        """
        c = self._counters
        c["states"] += 1
        q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
        if (isinstance(stamp_ns, bool) or not isinstance(stamp_ns, int | np.integer)
                or q.shape != (N_JOINTS,) or qd.shape != (N_JOINTS,)
                or not (_all_finite(q) and _all_finite(qd))
                or (epoch is not None and (isinstance(epoch, bool) or not isinstance(epoch, int | np.integer)))):
            c["states_refused"] += 1
            return False
        if epoch is not None and self._epoch is not None and int(epoch) != self._epoch:
            self._new_epoch(int(epoch), int(stamp_ns))
        elif self._state_stamp_ns is not None and stamp_ns < self._state_stamp_ns:
            c["states_refused"] += 1
            c["states_backwards"] += 1
            self._backwards_run += 1
            if self._backwards_run >= self.config.backwards_states_fault and self._fault is None:
                self._set_fault("fault_time", f"time went backwards: {self._backwards_run} arm states in a row "
                                              f"older than the one at {self._state_stamp_ns} ns")
            return False
        if epoch is not None:
            self._epoch = int(epoch)
        self._backwards_run = 0
        self._state_stamp_ns = int(stamp_ns)
        self._q, self._qd = q.copy(), qd.copy()
        return True

    def set_missing_peers(self, peers: Iterable[str]) -> None:
        """The services the arm's motion depends on that are not on the bus now (empty: all are there).

        While any is missing tick() brakes; when all are back, the core holds at the measured position."""
        missing = tuple(sorted(set(peers)))
        if missing and not self._missing:
            self._counters["peer_losses"] += 1
        self._missing = missing

    @property
    def missing_peers(self) -> tuple[str, ...]:
        return self._missing

    def _new_epoch(self, epoch: int, stamp_ns: int) -> None:
        """A new epoch of the world: its clock starts again. Forget the old time base, brake, then hold."""
        c = self._counters
        c["epochs"] += 1
        c["dropped_epoch"] += len(self._queue) + (self._pending is not None)
        self._queue.clear()
        self._pending = None
        self._entries.clear()
        self._hold = None
        self._last_tick_ns = None
        self._state_stamp_ns = None
        self._backwards_run = 0
        self._last_accepted_seq = None
        self._epoch = epoch
        self._epoch_brake_until_ns = stamp_ns + self.config.epoch_brake_ns
        if self._fault is not None and self._fault_kind in EPOCH_CLEARS:
            self._fault = None
        self._refusal = None

    def on_trajectory(self, msg: JointTrajectory, now_ns: int) -> Verdict:
        """Check a trajectory at once, in full, and, if it passes, splice it into the plan from max(its start,
        now_ns). For in-process callers; the node uses `submit` and `take_in`."""
        now_ns = operator.index(now_ns)
        self._counters["trajectories"] += 1
        verdict, pending = self._begin(msg, now_ns)
        if verdict is not None:
            return verdict
        verdict, _ = self._continue(pending, now_ns, None)
        assert verdict is not None  # an unlimited check always ends
        return verdict

    def submit(self, msg: JointTrajectory) -> list[int | None]:
        """Queue a trajectory from the bus for `take_in`; returns the seqs of the older ones dropped for it."""
        self._counters["trajectories"] += 1
        self._queue.append(msg)
        dropped = []
        while len(self._queue) > self.config.queue_length:
            dropped.append(getattr(self._queue.popleft(), "seq", None))
            self._counters["dropped_superseded"] += 1
        return dropped

    def count_superseded(self, n: int) -> None:
        """Count n trajectories that a node dropped before they reached `submit` (superseded, as there)."""
        self._counters["trajectories"] += n
        self._counters["dropped_superseded"] += n

    def take_in(self, now_ns: int, up_to_seq: int | None = None, limited: bool = True) -> list[Verdict]:
        """Check the queued trajectories, oldest first, at tick now_ns: the verdicts of those decided.

        up_to_seq: only those with seq <= it (a lockstep barrier: later ones wait for the tick that names them).
        limited: spend at most `check_budget_per_tick` of work; an unfinished check goes on at the next call.
        """
        now_ns = operator.index(now_ns)
        budget = self.config.check_budget_per_tick if limited else None
        verdicts: list[Verdict] = []
        while budget is None or budget > 0:
            if self._pending is None:
                msg = self._pop_queued(up_to_seq)
                if msg is None:
                    break
                verdict, pending = self._begin(msg, now_ns)
                if budget is not None:
                    budget -= self.config.check_base_cost
                if verdict is not None:
                    verdicts.append(verdict)
                    continue
                self._pending = pending
                if budget is not None and budget <= 0:
                    break
            verdict, used = self._continue(self._pending, now_ns, budget)
            if budget is not None:
                budget -= used
            if verdict is None:
                self._counters["checks_deferred"] += 1
                break
            verdicts.append(verdict)
        return verdicts

    @property
    def queued(self) -> int:
        """Trajectories waiting to be checked, the one under check included."""
        return len(self._queue) + (self._pending is not None)

    @property
    def last_accepted_seq(self) -> int | None:
        """Seq of the trajectory accepted last (this epoch), None before the first: a lockstep barrier is
        released only by an accepted trajectory."""
        return self._last_accepted_seq

    def _pop_queued(self, up_to_seq: int | None) -> JointTrajectory | None:
        for i, msg in enumerate(self._queue):
            seq = getattr(msg, "seq", None)
            if up_to_seq is None or not isinstance(seq, int) or seq <= up_to_seq:
                del self._queue[i]
                return msg
        return None

    def _begin(self, msg: JointTrajectory, now_ns: int) -> tuple[Verdict | None, _Pending | None]:
        """The cheap checks, then the exact position and speed extrema: a refusal, or the torque check to run."""
        reason = malformed_reason(msg)
        if reason is not None:
            return self._refuse("malformed", None, f"malformed: {reason}"), None
        seq = msg.seq
        reason = self.checker.bounds(msg)
        if reason is not None:
            return self._refuse("bounds", seq, reason), None
        refusal = self._join_refusal(msg, now_ns)
        if refusal is not None:
            return refusal, None
        t_s = max(msg.segments[0].t0_ns, now_ns)
        reason = self.checker.check_kinematics(msg, t_s)
        if reason is not None:
            return self._refuse("limits", seq, reason), None
        return None, _Pending(msg, seq, t_s, now_ns, self.checker.torque_work(msg, t_s, now_ns))

    def _join_refusal(self, msg: JointTrajectory, now_ns: int) -> Verdict | None:
        """Whether the trajectory can be joined to the plan at now_ns: a refusal (fault, brakes, no state,
        late, jump at the splice), or None."""
        seq = msg.seq
        if self._fault is not None:
            return self._refuse("fault", seq, f"driver in fault ({self._fault}): reset first")
        braked = self._braked_reason(now_ns)
        if braked is not None:
            return self._refuse("braked", seq, braked)
        if self._state_stamp_ns is None:
            return self._refuse("no_state", seq, "no arm state yet: nothing to join the trajectory to")
        t0_ns, end_ns = time_span_ns(msg)
        if end_ns < now_ns:
            return self._refuse("late", seq, f"ended {(now_ns - end_ns) / 1e6:.1f} ms before now")
        t_s = max(t0_ns, now_ns)
        q_ref, qd_ref, _, what = self._reference_at(t_s, now_ns)
        q_new, qd_new, _ = evaluate(msg, t_s)
        jump = self._splice_jump(q_new, qd_new, q_ref, qd_ref)
        if jump is not None:
            return self._refuse("splice", seq, f"jump at its start {(t_s - t0_ns) / 1e9:.3f} s: {jump} vs {what}")
        return None

    def _continue(self, p: _Pending, now_ns: int, budget: int | None) -> tuple[Verdict | None, int]:
        """Run p's torque check for up to `budget` rows: (its verdict if decided, rows used)."""
        before = p.work.cursor
        reason = p.work.run(budget)
        used = p.work.cursor - before
        if reason is not None:
            self._pending = None
            return self._refuse("torque", p.seq, reason), used
        if not p.work.done:
            self._pending = p
            return None, used
        self._pending = None
        return self._admit(p, now_ns), used

    def _admit(self, p: _Pending, now_ns: int) -> Verdict:
        """Splice a fully checked trajectory into the plan at max(its start, now_ns). If ticks passed while it
        was checked, the cheap checks are repeated at now (the limit checks, from p.from_ns on, cover it)."""
        msg, seq = p.traj, p.seq
        if now_ns != p.began_ns:
            refusal = self._join_refusal(msg, now_ns)
            if refusal is not None:
                return refusal
        t0_ns, end_ns = time_span_ns(msg)
        t_s = max(t0_ns, now_ns)
        _, _, predicted, _ = self._reference_at(t_s, now_ns)
        self._entries = [e for e in self._entries if e.from_ns < t_s]
        self._entries.append(_Entry(msg, t_s, end_ns, seq, recheck=predicted))
        self._counters["accepted"] += 1
        self._refusal = None
        self._last_accepted_seq = seq
        return Verdict(True, f"accepted trajectory {seq} from t = {t_s} ns (its {(t_s - t0_ns) / 1e9:.3f} s) "
                             f"to {end_ns} ns", seq)

    def _braked_reason(self, now_ns: int) -> str | None:
        if self._missing:
            return f"brakes on: {', '.join(self._missing)} not on the bus"
        if self._epoch_brake_until_ns is not None and now_ns < self._epoch_brake_until_ns:
            return f"brakes on: a new epoch {self._epoch} of the world began"
        return None

    def reset(self) -> None:
        """Leave a fault (or restart after the clock was reset): drop the plan and the last state.

        The core is then idle until the next state arrives, and holds where the arm is from the next tick.
        Counters keep counting.
        """
        self._counters["resets"] += 1
        self._fault = None
        self._refusal = None
        self._entries.clear()
        self._hold = None
        self._last_tick_ns = None
        self._state_stamp_ns = None
        self._queue.clear()
        self._pending = None
        self._backwards_run = 0
        self._last_accepted_seq = None

    # ---- the control tick ----------------------------------------------------------------------------
    def tick(self, now_ns: int) -> Command:
        """One control period at now_ns [ns]: the torque to write and the driver's state."""
        now_ns = operator.index(now_ns)
        c = self._counters
        c["ticks"] += 1
        if self._fault is None and self._last_tick_ns is not None and now_ns < self._last_tick_ns:
            self._set_fault("fault_time", f"time went backwards: tick at {now_ns} ns after one at "
                                          f"{self._last_tick_ns} ns")
        self._last_tick_ns = now_ns
        if self._fault is not None:
            return self._no_torque(now_ns, "fault", f"fault: {self._fault}")
        if self._state_stamp_ns is None:
            return self._no_torque(now_ns, "idle", "waiting for the first arm state")
        age_ns = now_ns - self._state_stamp_ns
        if age_ns > self.config.state_timeout_ns:
            self._set_fault("fault_state_timeout", f"arm state is {age_ns / 1e6:.1f} ms old (limit "
                                                   f"{self.config.state_timeout_ns / 1e6:g} ms)")
            return self._no_torque(now_ns, "fault", f"fault: {self._fault}")
        reason = self._state_limits.fault(self._q, self._qd)
        if reason is not None:
            self._set_fault("fault_state_limits", reason)
            return self._no_torque(now_ns, "fault", f"fault: {self._fault}")
        braked = self._braked_reason(now_ns)
        if braked is not None:
            return self._brake(now_ns, braked)
        self._epoch_brake_until_ns = None

        sample, entry = self._desired(now_ns)
        q_d, qd_d, qdd_d = sample
        q, qd = self._q, self._qd
        # feedforward_torque of one row, as it computes it (RNEA with armature, then + damping qd_d), without
        # its batch bookkeeping (tests/unit/test_driver_core.py checks that the two agree bit for bit)
        tau_ff = pin.rnea(self.arm.model, self._pool.getData(0), q_d, qd_d, qdd_d) + self._damping * qd_d
        tau_req = tau_ff + self._kp * (q_d - q) + self._kd * (qd_d - qd)
        if not _all_finite(tau_req):  # cannot happen with checked inputs; never send it if it does
            self._set_fault("fault_control", "control law produced a non-finite torque")
            return self._no_torque(now_ns, "fault", f"fault: {self._fault}")
        tau, saturated = clamp_torque(tau_req, self._tau_max, self._tau_min)
        c["commands"] += 1
        if saturated.any():
            c["saturated_ticks"] += 1
            for j in np.flatnonzero(saturated):
                c[self._sat_keys[j]] += 1
        if entry is not None:
            state, why, seq = "active", f"tracking trajectory {entry.seq}", entry.seq
        else:
            state, why, seq = "holding", self._hold.reason, None
        return Command(now_ns, tau, state, self._with_refusal(why), dict(c), q.copy(), qd.copy(),
                       np.array(q_d), np.array(qd_d), tau_req, saturated, seq)

    # ---- status --------------------------------------------------------------------------------------
    @property
    def state(self) -> str:
        """The driver state (one of WAM_STATES) as of the last tick, updated by faults and resets."""
        return self._state_and_reason()[0]

    @property
    def counters(self) -> dict[str, int]:
        return dict(self._counters)

    def status(self, now_ns: int) -> WamStatus:
        """A WamStatus stamped now_ns, e.g. to publish right after a refusal without waiting for a tick."""
        state, reason = self._state_and_reason()
        return WamStatus(stamp_ns=now_ns, state=state, reason=self._with_refusal(reason), counters=self.counters)

    def _state_and_reason(self) -> tuple[str, str]:
        if self._fault is not None:
            return "fault", f"fault: {self._fault}"
        if self._state_stamp_ns is None or self._last_tick_ns is None:
            return "idle", "waiting for the first arm state and tick"
        braked = self._braked_reason(self._last_tick_ns)
        if braked is not None:
            return "braked", braked
        if self._hold is not None:
            return "holding", self._hold.reason
        if self._entries:
            return "active", f"tracking trajectory {self._entries[0].seq}"
        return "holding", "holding"

    # ---- internals -----------------------------------------------------------------------------------
    def _desired(self, now_ns: int) -> tuple[JointSample, _Entry | None]:
        """Desired (q, qd, qdd) at now_ns and the plan entry it comes from (None: holding)."""
        entries = self._entries
        while len(entries) > 1 and entries[1].from_ns <= now_ns:
            entries.pop(0)
        if entries and entries[0].from_ns <= now_ns:
            entry = entries[0]
            if not entry.started:
                refused = self._recheck(entry, now_ns)
                if refused:
                    entries.clear()
                else:
                    entry.started = True
            if entries:
                sample = entry.sample(now_ns)
                if sample is not None:
                    self._hold = None
                    return sample, entry
                entries.pop(0)
                self._counters["completed"] += 1
                reason = f"holding: trajectory {entry.seq} ended at {entry.end_ns} ns"
                if self._hold is None:
                    # Hold from where the plan ended (its desired state), not from the measured state: the
                    # command stays continuous, and a planner that continues from its own last plan splices
                    # onto exactly this hold (the one _reference_at predicts).
                    q_end, qd_end, _ = evaluate(entry.traj, entry.end_ns)
                    self._hold = self._make_hold(entry.end_ns, q_end, qd_end, reason)
                    self._counters["holds"] += 1
                else:  # it ended between two ticks without ever running: keep holding, smoothly
                    self._hold.reason = reason
        if self._hold is None:
            what = "no trajectory yet" if self._counters["accepted"] == 0 else "no trajectory covers now"
            self._start_hold(now_ns, f"holding: {what}")
        return self._hold.at(now_ns), None

    def _recheck(self, entry: _Entry, now_ns: int) -> bool:
        """At an entry's first tick: if it was joined to a predicted hold, check it against the real one."""
        if not entry.recheck or self._hold is None:
            return False
        q_ref, qd_ref, _ = self._hold.at(now_ns)
        sample = evaluate(entry.traj, now_ns)
        if sample is None:
            return False  # ran out already; the caller handles it as finished
        jump = self._splice_jump(sample[0], sample[1], q_ref, qd_ref)
        if jump is None:
            return False
        self._refuse("at_start", entry.seq, f"jump when it started at {now_ns} ns: {jump} vs the hold")
        return True

    def _start_hold(self, now_ns: int, reason: str) -> None:
        self._hold = self._make_hold(now_ns, self._q, self._qd, reason)
        self._counters["holds"] += 1

    def _make_hold(self, t0_ns: int, q: np.ndarray, qd: np.ndarray, reason: str) -> _Hold:
        """Quintic from (q, qd, 0) to rest at q + qd T / 2 (inside the limits), peak deceleration capped."""
        cfg = self.config
        T = max(cfg.hold_min_duration_s, 1.5 * float(np.abs(qd).max()) / cfg.hold_decel_rad_s2)
        T = round(T * 1e9) / 1e9
        lo, hi = np.minimum(q, self._hold_lo), np.maximum(q, self._hold_hi)
        q_target = np.clip(q + qd * T / 2, lo, hi)
        zero = np.zeros(N_JOINTS)
        coeffs = quintic_coeffs(q, qd, zero, q_target, zero, zero, T)
        return _Hold(t0_ns, coeffs, round(T * 1e9), q_target, reason)

    def _reference_at(self, t_s: int, now_ns: int) -> tuple[np.ndarray, np.ndarray, bool, str]:
        """What would be commanded at t_s without a new trajectory: (q, qd, is it a prediction, what)."""
        eff = None
        for e in self._entries:
            if e.from_ns <= t_s:
                eff = e
        if eff is not None:
            sample = evaluate(eff.traj, t_s)
            if sample is not None:
                return sample[0], sample[1], False, f"trajectory {eff.seq}"
            q_end, qd_end, _ = evaluate(eff.traj, eff.end_ns)
            hold = self._make_hold(eff.end_ns, q_end, qd_end, "")
            q, qd, _ = hold.at(t_s)
            return q, qd, True, f"the hold after trajectory {eff.seq}"
        if self._hold is not None:
            q, qd, _ = self._hold.at(t_s)
            return q, qd, False, "the hold"
        hold = self._make_hold(max(now_ns, self._state_stamp_ns), self._q, self._qd, "")
        q, qd, _ = hold.at(t_s)
        return q, qd, True, "the hold at the measured state"

    def _splice_jump(self, q_new: np.ndarray, qd_new: np.ndarray, q_ref: np.ndarray,
                     qd_ref: np.ndarray) -> str | None:
        dq, dqd = np.abs(q_new - q_ref), np.abs(qd_new - qd_ref)
        tol_q, tol_qd = self.config.splice_q_tol_rad, self.config.splice_qd_tol_rad_s
        if (dq > tol_q).any():
            j = int(np.argmax(dq))
            return f"joint {j + 1} position differs by {dq[j]:.2e} rad (tolerance {tol_q:g} rad)"
        if (dqd > tol_qd).any():
            j = int(np.argmax(dqd))
            return f"joint {j + 1} velocity differs by {dqd[j]:.2e} rad/s (tolerance {tol_qd:g} rad/s)"
        return None

    def _refuse(self, kind: str, seq: int | None, reason: str) -> Verdict:
        self._counters[f"refused_{kind}"] += 1
        text = f"refused trajectory {seq if seq is not None else '?'}: {reason}"
        self._refusal = text
        return Verdict(False, _truncate(text), seq)

    @property
    def fault_kind(self) -> str | None:
        """The counter name of the present fault ('fault_state_timeout', 'fault_state_limits', ...), or None."""
        return self._fault_kind if self._fault is not None else None

    def _set_fault(self, counter: str, reason: str) -> None:
        self._counters["faults"] += 1
        self._counters[counter] += 1
        self._fault = reason
        self._fault_kind = counter
        self._entries.clear()
        self._hold = None
        self._pending = None

    def _with_refusal(self, reason: str) -> str:
        return _truncate(reason if self._refusal is None else f"{reason}; last: {self._refusal}")

    def _brake(self, now_ns: int, reason: str) -> Command:
        """A tick on the brakes: no torque, the plan dropped (a hold at the measured position follows)."""
        c = self._counters
        c["braked_ticks"] += 1
        self._entries.clear()
        self._hold = None
        if self._pending is not None:
            self._refuse("braked", self._pending.seq, reason)
            self._pending = None
        q = self._q.copy()
        return Command(now_ns, None, "braked", self._with_refusal(reason), dict(c), q, self._qd.copy(),
                       q.copy(), np.zeros(N_JOINTS))

    def _no_torque(self, now_ns: int, state: str, reason: str) -> Command:
        has_state = self._state_stamp_ns is not None
        return Command(now_ns, None, state, self._with_refusal(reason), dict(self._counters),
                       self._q.copy() if has_state else None, self._qd.copy() if has_state else None)
