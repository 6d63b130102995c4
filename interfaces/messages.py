"""Every message that crosses a process boundary, with the unit and frame of every field.

Conventions (docs/interfaces.md, docs/architecture.md): SI units, radians, world frame W (origin at the centre
of the table's surface, z up, y towards the opponent, x to the robot's forehand), joint vectors of the
7-DoF WAM ordered joint 1..7. `stamp_ns` is the time of what a message describes, in integer ns: sim
time in simulation, wall-clock time in the lab.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from interfaces.codec import INT64_MAX, FieldError, Message, Struct, schema, spec

N_JOINTS = 7
"""Joints of the WAM, joint 1 (base) to joint 7 (wrist); every joint vector has this length."""
CONTROL_PERIOD_NS = 2_000_000
"""One control tick [ns]: the arm's state and torques at 500 Hz, as libbarrett runs the real WAM."""
ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1}
"""Image encoding -> bytes per pixel."""
MAX_FRAME_BYTES = 1920 * 1080 * 3
OUTCOMES = ("returned", "missed", "net", "out", "own_side", "double_hit", "hit_arm", "volley", "bad_serve")
"""Referee classes, as sim_bridge/referee.py defines them: returned (racket touched it, it crossed the net
plane, first bounce after that on the opponent's court), missed (never touched), net (hit the net and did
not get over), out (crossed, first bounce off the table or none), own_side (first bounce after the hit on
the robot's court), double_hit (touched twice before the next bounce), hit_arm (touched the arm before
the racket), volley (hit before it bounced on the robot's court), bad_serve (the launcher's fault)."""
STAGES = ("awaiting", "preparation", "hitting", "finishing")
WAM_STATES = ("idle", "active", "holding", "braked", "fault")
"""Driver states: idle (no arm state yet), active (tracking a trajectory), holding (no trajectory covers now),
braked (no torque, the brakes hold the arm: a required service is missing, or a new epoch began), fault."""
SERVE_MODES = ("launcher", "state")
MAX_SEGMENTS = 16
MAX_SEGMENT_S = 600.0
CONTIGUITY_NS = 1000
"""Segments of a trajectory must start where the previous one ends, within this tolerance [ns]."""
ROTATION_TOL = 1e-6


def stamp(doc: str) -> Any:
    return spec("int", doc, unit="ns")


def joints(doc: str, unit: str) -> Any:
    return spec("array", doc, unit=unit, shape=(N_JOINTS,))


def vec3(doc: str, unit: str, *, frame: str = "W", optional: bool = False) -> Any:
    return spec("array", doc, unit=unit, frame=frame, shape=(3,), optional=optional)


def _both_or_neither(msg: Struct, a: str, b: str) -> None:
    if (getattr(msg, a) is None) != (getattr(msg, b) is None):
        raise FieldError(b, f"must be nil exactly when {a} is nil")


@schema
class Clock(Message):
    """The simulator's clock, so that every service runs on sim time (as ROS use_sim_time)."""

    stamp_ns: int = stamp("current sim time")


@schema
class CameraFrame(Message):
    """One camera image as raw pixels with a small header."""

    stamp_ns: int = stamp("capture time")
    camera: str = spec("name", "camera name, the <name> in tt/sim/camera/<name>/frame")
    seq: int = spec("int", "frame number of this camera, counting from 0")
    width: int = spec("int", "image width", unit="px", lo=1, hi=8192)
    height: int = spec("int", "image height", unit="px", lo=1, hi=8192)
    encoding: str = spec("str", "pixel layout: rgb8 or bgr8 (3 bytes per pixel), mono8 (1)",
                         choices=tuple(ENCODINGS))
    data: bytes = spec("bytes", "pixels, row-major from the top-left, no padding: "
                                "height*width*channels bytes", max_len=MAX_FRAME_BYTES)

    MAX_BYTES = MAX_FRAME_BYTES + 1024

    def _check(self) -> None:
        channels = ENCODINGS[self.encoding]
        expected = self.width * self.height * channels
        if len(self.data) != expected:
            raise FieldError("data", f"{len(self.data)} bytes, but width*height*channels = "
                                       f"{self.width}*{self.height}*{channels} = {expected}")

    def image(self) -> np.ndarray:
        """A read-only (height, width, 3) uint8 view of the pixels ((height, width) for mono8)."""
        shape = (self.height, self.width) if self.encoding == "mono8" else (self.height, self.width, 3)
        return np.frombuffer(self.data, dtype=np.uint8).reshape(shape)


@schema
class CameraCalibration(Message):
    """Pinhole model of one camera, OpenCV convention: pixel ~ K (R_CW p_W + t_CW), then distortion."""

    stamp_ns: int = stamp("time from which the calibration holds")
    camera: str = spec("name", "camera name, the <name> in tt/sim/camera/<name>/calibration")
    width: int = spec("int", "image width the calibration is for", unit="px", lo=1, hi=8192)
    height: int = spec("int", "image height the calibration is for", unit="px", lo=1, hi=8192)
    K: np.ndarray = spec("array", "intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]", unit="px",
                         frame="C->image", shape=(3, 3))
    dist: np.ndarray = spec("array", "distortion (k1, k2, p1, p2, k3), OpenCV order", unit="1", shape=(5,))
    R_CW: np.ndarray = spec("array", "rotation from W to the camera frame C (x right, y down, z along the "
                                     "optical axis): p_C = R_CW p_W + t_CW", unit="1", frame="W->C",
                            shape=(3, 3))
    t_CW: np.ndarray = vec3("position of the origin of W in C", "m", frame="C")

    def _check(self) -> None:
        K = self.K
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise FieldError("K", "focal lengths K[0][0] and K[1][1] must be positive")
        if abs(K[1, 0]) > 1e-9 or np.abs(K[2] - (0.0, 0.0, 1.0)).max() > 1e-9:
            raise FieldError("K", "must be upper triangular with last row (0, 0, 1); is it transposed?")
        R = self.R_CW
        if (np.abs(R).max() > 1 + ROTATION_TOL  # first, so that R.T @ R cannot overflow
                or np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOL or np.linalg.det(R) <= 0):
            raise FieldError("R_CW", f"not a rotation (orthonormal, det +1, tolerance {ROTATION_TOL})")


@schema
class ArmState(Message):
    """The simulated arm's measured joint state, published by sim_bridge once per control tick."""

    stamp_ns: int = stamp("measurement time of this control tick")
    seq: int = spec("int", "control tick number, +1 per tick; JointTorque.seq answers it")
    q: np.ndarray = joints("joint angles", "rad")
    qd: np.ndarray = joints("joint velocities", "rad/s")
    tau_applied: np.ndarray = joints("joint torques applied over the step that ended at stamp_ns", "N m")
    epoch: int = spec("int", "id of the world the state comes from: it changes when the world restarts (sim_bridge "
                             "sets it once at start, from the wall-clock start time in ns), so that a clock that "
                             "starts again at 0 is a new epoch and not time going backwards", default=0)


@schema
class LockstepTick(Message):
    """Lockstep only: what the driver must hold before it answers control tick `seq` of the simulated arm.

    sim_bridge publishes one per tick, beside the tick's ArmState (which is the arm's physical state and
    nothing else). Only the sim backend reads it; a real arm has no such barrier.
    """

    stamp_ns: int = stamp("time of the control tick (the ArmState's stamp)")
    seq: int = spec("int", "control tick number, the ArmState's seq")
    trajectory_seq: int | None = spec("int", "seq of the latest JointTrajectory the planner has acknowledged for "
                                      "frame sets that take effect by this tick; the driver answers the tick "
                                      "only once it holds that trajectory. nil when there is none", optional=True)


@schema
class JointTorque(Message):
    """Torque command from wam_driver to the simulated arm; one answer per ArmState tick."""

    stamp_ns: int = stamp("stamp_ns of the ArmState this command answers")
    seq: int = spec("int", "seq of the ArmState this command answers")
    tau: np.ndarray = joints("joint torques to apply from this tick to the next", "N m")
    brake: bool = spec("bool", "true: apply no torque this period and hold the joints with the brakes (the "
                               "driver has nothing to command: idle or fault); tau is then ignored")


@schema
class BallTruth(Message):
    """Ground truth of the simulated ball, for the referee, plots and tests (never for the planner)."""

    stamp_ns: int = stamp("sim time of the state")
    ball_id: int = spec("int", "ball_id of the ServeCommand that put this ball in play")
    p_WB: np.ndarray = vec3("ball centre position", "m")
    v_WB: np.ndarray = vec3("ball velocity", "m/s")
    w_WB: np.ndarray = vec3("ball angular velocity", "rad/s")
    in_play: bool = spec("bool", "true from the serve until the referee's Outcome")


TRUTH_BATCH_TICKS = 10
"""Control ticks of ball truth in one BallTruthBatch at most: 50 messages a second instead of 500."""


# Why batches: a listener that wants every tick (tt bench's scoring) pays for a message per tick, ~0.1 ms of CPU
# at both ends on a 2-core machine. One ball and one in_play state per batch: a batch ends after
# TRUTH_BATCH_TICKS ticks, before a tick of another ball or in_play state, and right after the first tick of a
# ball in play, so that a listener hears of a serve at once (sim_bridge.node.TruthBatcher).
@schema
class BallTruthBatch(Message):
    """BallTruth of `count` consecutive control ticks of one ball (rows count.. of the arrays are zero)."""

    stamp_ns: int = stamp("sim time of the first tick; tick k of the batch is at stamp_ns + k period_ns")
    period_ns: int = spec("int", "time between two ticks", unit="ns", lo=1)
    count: int = spec("int", "ticks in the batch", lo=1, hi=TRUTH_BATCH_TICKS)
    ball_id: int = spec("int", "ball_id of the ServeCommand that put this ball in play")
    in_play: bool = spec("bool", "true from the serve until the referee's Outcome")
    p_WB: np.ndarray = spec("array", "ball centre position, tick by tick", unit="m", frame="W",
                            shape=(TRUTH_BATCH_TICKS, 3))
    v_WB: np.ndarray = spec("array", "ball velocity, tick by tick", unit="m/s", frame="W",
                            shape=(TRUTH_BATCH_TICKS, 3))
    w_WB: np.ndarray = spec("array", "ball angular velocity, tick by tick", unit="rad/s", frame="W",
                            shape=(TRUTH_BATCH_TICKS, 3))

    def _check(self) -> None:
        for name in ("p_WB", "v_WB", "w_WB"):
            if np.any(getattr(self, name)[self.count:]):
                raise FieldError(name, f"rows {self.count}.. must be zero (count is {self.count})")

    def ticks(self) -> list[BallTruth]:
        """The batch as the BallTruth of each of its ticks, in order."""
        return [BallTruth(self.stamp_ns + k * self.period_ns, self.ball_id, self.p_WB[k], self.v_WB[k],
                          self.w_WB[k], self.in_play) for k in range(self.count)]


@schema
class Outcome(Message):
    """The referee's verdict on one ball."""

    stamp_ns: int = stamp("time the referee decided")
    ball_id: int = spec("int", "ball_id of the ServeCommand")
    outcome: str = spec("str", "the referee's class (meanings: interfaces.messages.OUTCOMES)",
                        choices=OUTCOMES)
    p_WL: np.ndarray | None = vec3("ball centre at its first bounce after the decisive event; nil if none",
                                   "m", optional=True)
    contact_time_ns: int | None = spec("int", "time of the first racket contact; nil if never touched",
                                       unit="ns", optional=True)
    detail: str = spec("str", "how the referee decided, for logs (e.g. 'time limit')", max_len=256)

    def _check(self) -> None:
        if self.outcome == "returned" and (self.p_WL is None or self.contact_time_ns is None):
            raise FieldError("outcome", "'returned' needs a landing point p_WL and a contact_time_ns")


@schema
class ServeCommand(Message):
    """Serve one ball: either a draw from the launcher protocol or an explicit initial state."""

    stamp_ns: int = stamp("earliest release time: the ball leaves at the first sim step at or after it")
    ball_id: int = spec("int", "id of this ball; BallTruth and Outcome carry it")
    mode: str = spec("str", "'launcher': draw from the launcher protocol; 'state': release p0/v0/w0",
                     choices=SERVE_MODES)
    seed: int | None = spec("int", "launcher mode: seed of this draw, nil for the launcher's next seeded "
                                   "draw; state mode: nil", optional=True)
    p0_WB: np.ndarray | None = vec3("initial ball position (state mode; nil in launcher mode)", "m",
                                    optional=True)
    v0_WB: np.ndarray | None = vec3("initial ball velocity (state mode; nil in launcher mode)", "m/s",
                                    optional=True)
    w0_WB: np.ndarray | None = vec3("initial ball angular velocity (state mode; nil in launcher mode)",
                                    "rad/s", optional=True)

    def _check(self) -> None:
        state = ("p0_WB", "v0_WB", "w0_WB")
        if self.mode == "state":
            for name in state:
                if getattr(self, name) is None:
                    raise FieldError(name, "required in mode 'state'")
            if self.seed is not None:
                raise FieldError("seed", "must be nil in mode 'state'")
        else:
            for name in state:
                if getattr(self, name) is not None:
                    raise FieldError(name, "must be nil in mode 'launcher'")


@schema
class BallObservation(Message):
    """Vision's answer to one frame set: the triangulated ball, or an explicit 'not seen' (p_WB nil)."""

    stamp_ns: int = stamp("capture time of the frame set")
    seq: int = spec("int", "seq of the frame set (the CameraFrame.seq shared by its frames)")
    p_WB: np.ndarray | None = vec3("triangulated ball centre; nil when the ball was not seen", "m",
                                   optional=True)
    n_cameras: int = spec("int", "number of cameras whose detection went into p_WB (0 when not seen)",
                          hi=16)
    residuals_px: dict[str, float] = spec("map", "camera name -> reprojection error of p_WB in that camera",
                                          unit="px", item="float", lo=0.0, max_len=16)

    def _check(self) -> None:
        if (self.p_WB is None) != (self.n_cameras == 0):
            raise FieldError("n_cameras", "must be 0 exactly when p_WB is nil")
        if len(self.residuals_px) != self.n_cameras:
            raise FieldError("residuals_px", f"{len(self.residuals_px)} entries, expected n_cameras = "
                                               f"{self.n_cameras}")


@schema
class PlannerStatus(Message):
    """The planner's stage and plan; in lockstep, its answer to one BallObservation."""

    stamp_ns: int = stamp("stamp_ns of the observation this status answers (or of the latest one)")
    obs_seq: int | None = spec("int", "seq of the BallObservation answered; nil if none yet", optional=True)
    stage: str = spec("str", "movement stage of the paper's model", choices=STAGES)
    track_id: int | None = spec("int", "the planner's own count of tracked balls (it never sees the sim's "
                                       "ball_id); nil before the first ball", optional=True)
    p_WH: np.ndarray | None = vec3("virtual hitting point; nil if none planned", "m", optional=True)
    hit_time_ns: int | None = spec("int", "predicted time of the hit; nil exactly when p_WH is nil",
                                   unit="ns", optional=True)
    goal_bounce_xy_W: np.ndarray | None = spec(
        "array", "goal bounce point (x_b, y_b) on the opponent's court; nil if no goal", unit="m", frame="W",
        shape=(2,), optional=True)
    goal_net_z_W: float | None = spec("float", "goal net-crossing height z_n; nil exactly when "
                                               "goal_bounce_xy_W is nil", unit="m", frame="W", optional=True)
    trajectory_seq: int | None = spec("int", "seq of the latest JointTrajectory sent (before this status); "
                                             "nil if none yet", optional=True)
    reason: str = spec("str", "why the planner is in this stage or did what it did, for logs", max_len=256)

    def _check(self) -> None:
        _both_or_neither(self, "p_WH", "hit_time_ns")
        _both_or_neither(self, "goal_bounce_xy_W", "goal_net_z_W")


@schema
class TrajectorySegment(Struct):
    """One quintic in joint space: q(t) = sum_j coeffs[j] (t - t0)^j, t in seconds, t0 = t0_ns."""

    t0_ns: int = spec("int", "absolute start time", unit="ns")
    duration_s: float = spec("float", "duration", unit="s", lo=1e-6, hi=MAX_SEGMENT_S)
    coeffs: np.ndarray = spec("array", "coeffs[j] = a_j, j = 0..5, one column per joint", unit="rad/s^j",
                              shape=(6, N_JOINTS))

    @property
    def end_ns(self) -> int:
        """Absolute end time [ns]: integer start plus the rounded duration, so no float ns sums."""
        return self.t0_ns + round(self.duration_s * 1e9)


@schema
class JointTrajectory(Message):
    """Planner -> driver: contiguous quintic segments with absolute times; replaces any earlier one."""

    stamp_ns: int = stamp("stamp_ns of the observation the plan is based on")
    seq: int = spec("int", "trajectory number, +1 per trajectory sent")
    segments: tuple[TrajectorySegment, ...] = spec(
        "list", f"1 to {MAX_SEGMENTS} segments, each starting where the previous ends (within "
                f"{CONTIGUITY_NS} ns)", item=TrajectorySegment, min_len=1, max_len=MAX_SEGMENTS)

    MAX_BYTES = 16384

    def _check(self) -> None:
        for i in range(1, len(self.segments)):
            gap = self.segments[i].t0_ns - self.segments[i - 1].end_ns
            if abs(gap) > CONTIGUITY_NS:
                raise FieldError(f"segments[{i}].t0_ns", f"starts {gap} ns after the end of segment "
                                                         f"{i - 1} (tolerance {CONTIGUITY_NS} ns)")
        if self.segments[-1].end_ns > 2**63 - 1:
            raise FieldError(f"segments[{len(self.segments) - 1}].duration_s", "ends after 2^63 - 1 ns")


@schema
class WamState(Message):
    """The driver's view of the arm, every control tick."""

    stamp_ns: int = stamp("time of the control tick")
    q: np.ndarray = joints("measured joint angles", "rad")
    qd: np.ndarray = joints("measured joint velocities", "rad/s")
    tau: np.ndarray = joints("commanded joint torques sent to the backend", "N m")
    q_desired: np.ndarray = joints("trajectory joint angles at stamp_ns", "rad")
    tracking_error: np.ndarray = joints("q_desired - q", "rad")


@schema
class WamStatus(Message):
    """The driver's lifecycle state and health counters."""

    stamp_ns: int = stamp("time of the status")
    state: str = spec("str", "driver lifecycle state", choices=WAM_STATES)
    reason: str = spec("str", "why the driver is in this state (the fault, for a fault)", max_len=256)
    counters: dict[str, int] = spec("map", "counter name -> count since start: ticks, refusals by kind "
                                           "(refused_*), dropped trajectories, brakes and peer losses, "
                                           "epochs, faults by kind, clamps, and <key>_decode_errors of the "
                                           "driver's subscriptions", item="int", max_len=64)
    trajectory_seq: int | None = spec("int", "realtime, on the status published when the driver takes a trajectory "
                                             "in (decoded and queued for its checks): that trajectory's seq; nil on "
                                             "every other status", optional=True, default=None)
    trajectory_latency_ns: int | None = spec(
        "int", "with trajectory_seq: the sim time when the driver took it in (the newest arm state's stamp plus the "
               "wall time since that state arrived) minus its stamp_ns, the capture time of the frame it was "
               "planned from: frame -> trajectory at the driver. nil otherwise, and in lockstep, where sim time "
               "does not follow the wall clock", unit="ns", optional=True, lo=-INT64_MAX, default=None)

    MAX_BYTES = 8192

    def _check(self) -> None:
        _both_or_neither(self, "trajectory_seq", "trajectory_latency_ns")


@schema
class SimStatus(Message):
    """sim_bridge's view of the stack it steps: which services of its profile it is missing (their
    liveliness token is gone, or they did not answer in lockstep) and what it did about it."""

    stamp_ns: int = stamp("sim time of the status")
    epoch: int = spec("int", "the world's epoch, as in its ArmStates (a restarted sim_bridge starts a new one)")
    missing: dict[str, int] = spec("map", "service -> sim time since which it is missing (no liveliness token, "
                                          "or silent past sim_bridge.answer_timeout_s); empty when none is",
                                   unit="ns", item="int", max_len=16)
    reason: str = spec("str", "what is missing and what sim_bridge does about it, for logs", max_len=256)
    counters: dict[str, int] = spec("map", "counter name -> count since start (participants lost and back, "
                                           "answer timeouts, ticks braked without a driver, frame sets not "
                                           "waited for)", item="int", max_len=64)

    MAX_BYTES = 8192


@schema
class ServiceCounters(Message):
    """A service's traffic and health counters, the reply to a query on tt/admin/<service>/counters."""

    stamp_ns: int = stamp("wall-clock time of the reply (counters are not tied to sim time)")
    service: str = spec("name", "the answering service, the <service> in tt/admin/<service>/counters")
    counters: dict[str, int] = spec("map", "counter name -> count since start: <key>_in, <key>_out, "
                                           "<key>_decode_errors (the key's '/' as '_', '*' as 'any'), "
                                           "handler_errors, ...", item="int", max_len=256)

    MAX_BYTES = 32768


MESSAGES: tuple[type[Message], ...] = (
    Clock, CameraFrame, CameraCalibration, ArmState, JointTorque, BallTruth, BallTruthBatch, Outcome, ServeCommand,
    BallObservation, PlannerStatus, JointTrajectory, WamState, WamStatus, LockstepTick, ServiceCounters,
    SimStatus,
)
