"""Every Zenoh key expression of the stack, in one table, and decoding by key.

A '*' in a key stands for exactly one chunk: a camera name or a service name (NAME_RE). Subscribers may
use the key with the '*' as is; publishers build the concrete key with the helpers below.
"""

from __future__ import annotations

from dataclasses import dataclass

from interfaces.codec import NAME_RE, DecodeError, Message, decode_as
from interfaces.messages import (
    ArmState,
    BallObservation,
    BallTruth,
    BallTruthBatch,
    CameraCalibration,
    CameraFrame,
    Clock,
    JointTorque,
    JointTrajectory,
    LockstepTick,
    Outcome,
    PlannerStatus,
    ServeCommand,
    ServiceCounters,
    SimStatus,
    WamState,
    WamStatus,
)

CLOCK = "tt/clock"
SIM_CAMERA_FRAME = "tt/sim/camera/*/frame"
SIM_CAMERA_CALIBRATION = "tt/sim/camera/*/calibration"
SIM_BALL_TRUTH = "tt/sim/ball/truth"
SIM_BALL_TRUTH_BATCH = "tt/sim/ball/truth_batch"
SIM_OUTCOME = "tt/sim/outcome"
SIM_SERVE = "tt/sim/serve"
SIM_WAM_STATE = "tt/sim/wam/state"
SIM_WAM_TORQUE = "tt/sim/wam/torque"
SIM_LOCKSTEP_TICK = "tt/sim/lockstep/tick"
SIM_STATUS = "tt/sim/status"
VISION_BALL = "tt/vision/ball"
PLANNER_STATUS = "tt/planner/status"
PLANNER_TRAJECTORY = "tt/planner/trajectory"
WAM_STATE = "tt/wam/state"
WAM_STATUS = "tt/wam/status"
ADMIN_COUNTERS = "tt/admin/*/counters"
ALIVE = "tt/alive/*"
"""Liveliness tokens (no payload, so not in TOPICS): each service declares tt/alive/<service>."""


@dataclass(frozen=True)
class Topic:
    """One key: what travels on it and how often (who publishes and who listens: interfaces.graph)."""

    key: str
    message: type[Message]
    rate_hz: float | None
    """Nominal rate; None for event-driven keys."""
    description: str
    name_field: str = ""
    """Message field that must equal the '*' chunk of the key (the camera or service name)."""


TOPICS: tuple[Topic, ...] = (
    Topic(CLOCK, Clock, 500.0,
          "sim time, one per control tick (the tools and recordings follow the run by it)"),
    Topic(SIM_CAMERA_FRAME, CameraFrame, 60.0,
          "rendered image of camera <name>", name_field="camera"),
    Topic(SIM_CAMERA_CALIBRATION, CameraCalibration, 1.0,
          "calibration of camera <name>, republished at 1 Hz so late subscribers get it",
          name_field="camera"),
    Topic(SIM_BALL_TRUTH, BallTruth, 500.0,
          "ground-truth ball state, one per control tick (for scoring and plots, never for the planner)"),
    Topic(SIM_BALL_TRUTH_BATCH, BallTruthBatch, 50.0,
          "the same ground truth, up to ten ticks a message (for listeners that want every tick: tt bench)"),
    Topic(SIM_OUTCOME, Outcome, None,
          "the referee's verdict, once per ball"),
    Topic(SIM_SERVE, ServeCommand, None,
          "serve a ball (launcher draw or explicit state), once per ball"),
    Topic(SIM_WAM_STATE, ArmState, 500.0,
          "measured state of the simulated arm, one per control tick: the tick the driver answers"),
    Topic(SIM_LOCKSTEP_TICK, LockstepTick, 500.0,
          "lockstep only: the trajectory the driver must hold before it answers the tick of the same seq"),
    Topic(SIM_WAM_TORQUE, JointTorque, 500.0,
          "torque command for the simulated arm, one answer per ArmState tick"),
    Topic(SIM_STATUS, SimStatus, 1.0,
          "sim_bridge's status: the services it is missing and its counters, at 1 Hz and on every change"),
    Topic(VISION_BALL, BallObservation, 60.0,
          "triangulated ball or 'not seen', one per frame set"),
    Topic(PLANNER_STATUS, PlannerStatus, 60.0,
          "stage and plan, one per observation (after any trajectory it triggers)"),
    Topic(PLANNER_TRAJECTORY, JointTrajectory, None,
          "joint trajectory, whenever the planner plans or re-plans"),
    Topic(WAM_STATE, WamState, 500.0,
          "the driver's measured and desired joint state, every control tick"),
    Topic(WAM_STATUS, WamStatus, 10.0,
          "driver state and counters, at 10 Hz and on every state change"),
    Topic(ADMIN_COUNTERS, ServiceCounters, None,
          "queryable: a get on it replies with the service's counters", name_field="service"),
)


def _named(pattern: str, name: str) -> str:
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise ValueError(f"{name!r} is not a valid name (1-64 of A-Z a-z 0-9 _ -)")
    return pattern.replace("*", name)


def camera_frame_key(camera: str) -> str:
    """tt/sim/camera/<camera>/frame"""
    return _named(SIM_CAMERA_FRAME, camera)


def camera_calibration_key(camera: str) -> str:
    """tt/sim/camera/<camera>/calibration"""
    return _named(SIM_CAMERA_CALIBRATION, camera)


def admin_counters_key(service: str) -> str:
    """tt/admin/<service>/counters (a queryable)"""
    return _named(ADMIN_COUNTERS, service)


def alive_key(service: str) -> str:
    """tt/alive/<service> (a liveliness token)"""
    return _named(ALIVE, service)


def _matches(pattern: str, key: str) -> bool:
    p, k = pattern.split("/"), key.split("/")
    return len(p) == len(k) and all(a == b or (a == "*" and b) for a, b in zip(p, k, strict=True))


_BY_KEY = {t.key: t for t in TOPICS}


def topic_for(key: str) -> Topic:
    """The table entry for a concrete key (or for a table key itself); KeyError if there is none."""
    key = str(key)  # accepts a zenoh.KeyExpr
    if key in _BY_KEY:
        return _BY_KEY[key]
    for topic in TOPICS:
        if _matches(topic.key, key):
            return topic
    raise KeyError(f"{key!r} is not a key of interfaces.keys.TOPICS")


def message_type(key: str) -> type[Message]:
    """The message type that travels on `key`; KeyError if the key is not in the table."""
    return topic_for(key).message


def decode(key: str, payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload received on `key`: type from the table, full validation; raises only DecodeError.

    For per-name keys the message's name field must agree with the key (a frame of camera 'left' on
    tt/sim/camera/right/frame is refused).
    """
    key = str(key)
    try:
        topic = topic_for(key)
    except KeyError:
        raise DecodeError(f"key {key[:80]!r}: not a key of interfaces.keys.TOPICS") from None
    msg = decode_as(topic.message, payload)
    if topic.name_field:
        chunk = key.split("/")[topic.key.split("/").index("*")]
        value = getattr(msg, topic.name_field)
        if chunk != "*" and value != chunk:
            raise DecodeError(f"{msg.TYPE}.{topic.name_field}: {value!r} does not match the key's {chunk!r}")
    return msg
