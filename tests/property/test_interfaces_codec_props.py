"""Round trip of every message, and fuzzing: decode only ever succeeds or raises DecodeError."""

from __future__ import annotations

import math
import re
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from interfaces import keys
from interfaces.codec import INT64_MAX, NAME_RE, DecodeError, Message, encode
from interfaces.messages import (
    CONTIGUITY_NS,
    ENCODINGS,
    MAX_SEGMENTS,
    MESSAGES,
    OUTCOMES,
    STAGES,
    TRUTH_BATCH_TICKS,
    WAM_STATES,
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
    TrajectorySegment,
    WamState,
    WamStatus,
)

FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])

ns = st.integers(0, INT64_MAX)
small_ns = st.integers(0, 2**62)
finite = st.floats(allow_nan=False, allow_infinity=False)
names = st.from_regex(NAME_RE, fullmatch=True)


def arr(*shape: int) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, shape, elements=finite)


def text(max_bytes: int) -> st.SearchStrategy[str]:
    return st.text(max_size=max_bytes // 4)  # at most 4 bytes of UTF-8 per character


def optional(strategy: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    return st.none() | strategy


@st.composite
def rotations(draw: st.DrawFn) -> np.ndarray:
    w, x, y, z = draw(st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda v: sum(c * c for c in v) > 0.01))
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@st.composite
def camera_frames(draw: st.DrawFn) -> CameraFrame:
    width, height = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    encoding = draw(st.sampled_from(tuple(ENCODINGS)))
    n = width * height * ENCODINGS[encoding]
    return CameraFrame(stamp_ns=draw(ns), camera=draw(names), seq=draw(ns), width=width, height=height,
                       encoding=encoding, data=draw(st.binary(min_size=n, max_size=n)))


@st.composite
def calibrations(draw: st.DrawFn) -> CameraCalibration:
    fx, fy = draw(st.floats(1, 1e4)), draw(st.floats(1, 1e4))
    s, cx, cy = draw(st.floats(-10, 10)), draw(st.floats(0, 2000)), draw(st.floats(0, 2000))
    return CameraCalibration(stamp_ns=draw(ns), camera=draw(names), width=draw(st.integers(1, 8192)),
                             height=draw(st.integers(1, 8192)), K=[[fx, s, cx], [0, fy, cy], [0, 0, 1]],
                             dist=draw(arr(5)), R_CW=draw(rotations()), t_CW=draw(arr(3)))


@st.composite
def outcomes(draw: st.DrawFn) -> Outcome:
    outcome = draw(st.sampled_from(OUTCOMES))
    p_WL, contact = draw(optional(arr(3))), draw(optional(ns))
    if outcome == "returned":
        p_WL, contact = draw(arr(3)), draw(ns)
    return Outcome(stamp_ns=draw(ns), ball_id=draw(ns), outcome=outcome, p_WL=p_WL, contact_time_ns=contact,
                   detail=draw(text(256)))


@st.composite
def serves(draw: st.DrawFn) -> ServeCommand:
    common = {"stamp_ns": draw(ns), "ball_id": draw(ns)}
    if draw(st.booleans()):
        return ServeCommand(**common, mode="launcher", seed=draw(optional(ns)), p0_WB=None, v0_WB=None,
                            w0_WB=None)
    return ServeCommand(**common, mode="state", seed=None, p0_WB=draw(arr(3)), v0_WB=draw(arr(3)),
                        w0_WB=draw(arr(3)))


@st.composite
def observations(draw: st.DrawFn) -> BallObservation:
    residuals = draw(st.dictionaries(names, st.floats(0, 1e6), min_size=1, max_size=16))
    if draw(st.booleans()):
        return BallObservation(stamp_ns=draw(ns), seq=draw(ns), p_WB=None, n_cameras=0, residuals_px={})
    return BallObservation(stamp_ns=draw(ns), seq=draw(ns), p_WB=draw(arr(3)), n_cameras=len(residuals),
                           residuals_px=residuals)


@st.composite
def planner_statuses(draw: st.DrawFn) -> PlannerStatus:
    hit = draw(st.booleans())
    goal = draw(st.booleans())
    return PlannerStatus(stamp_ns=draw(ns), obs_seq=draw(optional(ns)), stage=draw(st.sampled_from(STAGES)),
                         track_id=draw(optional(ns)), p_WH=draw(arr(3)) if hit else None,
                         hit_time_ns=draw(ns) if hit else None,
                         goal_bounce_xy_W=draw(arr(2)) if goal else None,
                         goal_net_z_W=draw(finite) if goal else None,
                         trajectory_seq=draw(optional(ns)), reason=draw(text(256)))


@st.composite
def truth_batches(draw: st.DrawFn) -> BallTruthBatch:
    n = draw(st.integers(1, TRUTH_BATCH_TICKS))

    def rows() -> np.ndarray:
        a = draw(arr(TRUTH_BATCH_TICKS, 3))
        a[n:] = 0.0  # the rows past count are zero
        return a

    return BallTruthBatch(stamp_ns=draw(ns), period_ns=draw(st.integers(1, INT64_MAX)), count=n, ball_id=draw(ns),
                          in_play=draw(st.booleans()), p_WB=rows(), v_WB=rows(), w_WB=rows())


@st.composite
def trajectories(draw: st.DrawFn) -> JointTrajectory:
    t0 = draw(small_ns)
    segments = []
    for _ in range(draw(st.integers(1, MAX_SEGMENTS))):
        seg = TrajectorySegment(t0_ns=t0, duration_s=draw(st.floats(1e-6, 600)), coeffs=draw(arr(6, 7)))
        segments.append(seg)
        t0 = seg.end_ns + draw(st.integers(-CONTIGUITY_NS, CONTIGUITY_NS))
    return JointTrajectory(stamp_ns=draw(ns), seq=draw(ns), segments=segments)


STRATEGIES: dict[type[Message], st.SearchStrategy[Message]] = {
    Clock: st.builds(Clock, stamp_ns=ns),
    CameraFrame: camera_frames(),
    CameraCalibration: calibrations(),
    ArmState: st.builds(ArmState, stamp_ns=ns, seq=ns, q=arr(7), qd=arr(7), tau_applied=arr(7), epoch=ns),
    JointTorque: st.builds(JointTorque, stamp_ns=ns, seq=ns, tau=arr(7), brake=st.booleans()),
    BallTruth: st.builds(BallTruth, stamp_ns=ns, ball_id=ns, p_WB=arr(3), v_WB=arr(3), w_WB=arr(3),
                         in_play=st.booleans()),
    BallTruthBatch: truth_batches(),
    Outcome: outcomes(),
    ServeCommand: serves(),
    BallObservation: observations(),
    PlannerStatus: planner_statuses(),
    JointTrajectory: trajectories(),
    WamState: st.builds(WamState, stamp_ns=ns, q=arr(7), qd=arr(7), tau=arr(7), q_desired=arr(7),
                        tracking_error=arr(7)),
    WamStatus: st.builds(WamStatus, stamp_ns=ns, state=st.sampled_from(WAM_STATES), reason=text(256),
                         counters=st.dictionaries(names, ns, max_size=64)),
    LockstepTick: st.builds(LockstepTick, stamp_ns=ns, seq=ns, trajectory_seq=st.none() | ns),
    SimStatus: st.builds(SimStatus, stamp_ns=ns, epoch=ns, missing=st.dictionaries(names, ns, max_size=16),
                         reason=text(256), counters=st.dictionaries(names, ns, max_size=64)),
    ServiceCounters: st.builds(ServiceCounters, stamp_ns=ns, service=names,
                               counters=st.dictionaries(names, ns, max_size=32)),
}

CONCRETE_KEYS = [t.key.replace("*", "cam0") for t in keys.TOPICS]


def key_of(msg: Message) -> str:
    """The concrete key a message is published on (per-name keys use the message's own name)."""
    topic = next(t for t in keys.TOPICS if t.message is type(msg))
    return topic.key.replace("*", getattr(msg, topic.name_field)) if topic.name_field else topic.key


def test_every_message_has_a_strategy() -> None:
    assert set(STRATEGIES) == set(MESSAGES)


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
@FAST
@given(data=st.data())
def test_round_trip(cls: type[Message], data: st.DataObject) -> None:
    msg = data.draw(STRATEGIES[cls])
    payload = encode(msg)
    decoded = keys.decode(key_of(msg), payload)
    assert type(decoded) is cls
    assert decoded == msg
    assert encode(decoded) == payload


def _decode_only_decode_error(key: str, payload: bytes) -> None:
    try:
        keys.decode(key, payload)
    except DecodeError as e:
        assert e.reason and str(e) == e.reason


@settings(max_examples=300, deadline=None)
@given(key=st.sampled_from(CONCRETE_KEYS), payload=st.binary(max_size=300))
def test_arbitrary_bytes_raise_only_decode_error(key: str, payload: bytes) -> None:
    _decode_only_decode_error(key, payload)


scalars = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8)
           | st.binary(max_size=8))
objects = st.recursive(scalars, lambda inner: st.lists(inner, max_size=8)
                       | st.dictionaries(st.text(max_size=8) | st.binary(max_size=4), inner, max_size=6),
                       max_leaves=20)


@settings(max_examples=200, deadline=None)
@given(key=st.sampled_from(CONCRETE_KEYS), obj=objects)
def test_arbitrary_msgpack_objects_raise_only_decode_error(key: str, obj: Any) -> None:
    _decode_only_decode_error(key, msgpack.packb(obj, use_bin_type=True))


@settings(max_examples=150, deadline=None)
@given(data=st.data(), cls=st.sampled_from(MESSAGES))
def test_right_header_with_arbitrary_fields_raise_only_decode_error(data: st.DataObject,
                                                                     cls: type[Message]) -> None:
    """Gets past the type and version checks, so the field validation itself is fuzzed."""
    wire = {"v": cls.VERSION, "type": cls.TYPE}
    for f in cls.FIELDS:
        if data.draw(st.integers(0, 9)) > 0:
            wire[f.name] = data.draw(objects)
    topic = next(t for t in keys.TOPICS if t.message is cls)
    _decode_only_decode_error(topic.key, msgpack.packb(wire, use_bin_type=True))


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
@FAST
@given(data=st.data())
def test_mutated_field_is_refused_and_named(cls: type[Message], data: st.DataObject) -> None:
    msg = data.draw(STRATEGIES[cls])
    wire = {"v": msg.VERSION, "type": msg.TYPE, **msg.to_wire()}
    f = data.draw(st.sampled_from(cls.FIELDS))
    action = data.draw(st.sampled_from(["wrong_type", "delete", "nan", "arbitrary"]))
    if action == "wrong_type":
        wire[f.name] = "wrong" if f.kind in ("int", "float", "bool") else 12345
    elif action == "delete":
        del wire[f.name]
    elif action == "nan" and f.kind == "array" and wire[f.name] is not None:
        flat = np.asarray(wire[f.name], dtype=np.float64).ravel()
        flat[data.draw(st.integers(0, flat.size - 1))] = data.draw(st.sampled_from([math.nan, math.inf]))
        wire[f.name] = flat.reshape(f.shape).tolist()
    else:
        wire[f.name] = data.draw(objects)
    payload = msgpack.packb(wire, use_bin_type=True)
    try:
        keys.decode(key_of(msg), payload)
    except DecodeError as e:
        field_names = "|".join(re.escape(g.name) for g in cls.FIELDS)
        assert re.match(rf"{cls.TYPE}\.({field_names})[.\[:]", e.reason), e.reason
        if action in ("wrong_type", "delete") or (action == "nan" and f.kind == "array"):
            assert e.reason.startswith(f"{cls.TYPE}.{f.name}"), e.reason
    else:
        assert action in ("arbitrary", "nan"), f"{action} on {f.name} was accepted"
