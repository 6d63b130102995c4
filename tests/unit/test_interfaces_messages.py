"""Messages: construction checks, and every kind of malformed payload gives a DecodeError naming the field."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import msgpack
import numpy as np
import pytest

from interfaces import keys
from interfaces.codec import INT64_MAX, DecodeError, FieldError, FieldSpec, Message, Struct, decode_as, encode
from interfaces.messages import (
    MAX_SEGMENTS,
    MESSAGES,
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

Z7 = np.zeros(7)


def segment(t0_ns: int, duration_s: float = 0.5) -> TrajectorySegment:
    return TrajectorySegment(t0_ns=t0_ns, duration_s=duration_s, coeffs=np.ones((6, 7)))


def examples() -> dict[type[Message], Message]:
    """One valid instance of every message type."""
    msgs: list[Message] = [
        Clock(stamp_ns=1),
        CameraFrame(stamp_ns=2, camera="left", seq=3, width=4, height=2, encoding="rgb8", data=bytes(24)),
        CameraCalibration(stamp_ns=0, camera="left", width=320, height=240,
                          K=[[300, 0, 160], [0, 300, 120], [0, 0, 1]], dist=np.zeros(5), R_CW=np.eye(3),
                          t_CW=[0, 0, 3]),
        ArmState(stamp_ns=2_000_000, seq=1, q=Z7, qd=Z7, tau_applied=Z7),
        JointTorque(stamp_ns=2_000_000, seq=1, tau=np.arange(7.0), brake=False),
        BallTruth(stamp_ns=5, ball_id=1, p_WB=[0.1, 1.2, 0.3], v_WB=[0, -5, 1], w_WB=[0, 0, 0], in_play=True),
        BallTruthBatch(stamp_ns=4_000_000, period_ns=2_000_000, count=2, ball_id=1, in_play=True,
                       p_WB=[[0.1, 1.2, 0.3], [0.1, 1.19, 0.3], *[[0, 0, 0]] * 8],
                       v_WB=[[0, -5, 1], [0, -5, 1], *[[0, 0, 0]] * 8], w_WB=np.zeros((10, 3))),
        Outcome(stamp_ns=9, ball_id=1, outcome="returned", p_WL=[0.2, 0.9, 0.02], contact_time_ns=7,
                detail=""),
        ServeCommand(stamp_ns=0, ball_id=1, mode="launcher", seed=42, p0_WB=None, v0_WB=None, w0_WB=None),
        BallObservation(stamp_ns=5, seq=3, p_WB=[0.1, 1.2, 0.3], n_cameras=2,
                        residuals_px={"left": 0.4, "right": 0.7}),
        PlannerStatus(stamp_ns=5, obs_seq=3, stage="hitting", track_id=0, p_WH=[0.3, -1.8, 0.2],
                      hit_time_ns=400_000_000, goal_bounce_xy_W=[0.0, 0.9], goal_net_z_W=0.25,
                      trajectory_seq=1, reason="t_e reached"),
        JointTrajectory(stamp_ns=5, seq=1, segments=[segment(10**9), segment(10**9 + 500_000_000)]),
        WamState(stamp_ns=2, q=Z7, qd=Z7, tau=Z7, q_desired=Z7, tracking_error=Z7),
        WamStatus(stamp_ns=2, state="active", reason="", counters={"decode_errors": 0, "watchdog": 1}),
        LockstepTick(stamp_ns=5, seq=3, trajectory_seq=None),
        LockstepTick(stamp_ns=5, seq=3, trajectory_seq=7),
        ServiceCounters(stamp_ns=5, service="vision", counters={"tt_sim_camera_frame_in": 12}),
        SimStatus(stamp_ns=6, epoch=123, missing={"planner": 4}, reason="planner left the bus",
                  counters={"participants_lost": 1}),
    ]
    return {type(m): m for m in msgs}


EXAMPLES = examples()


def wire(msg: Message, **changes: Any) -> dict[str, Any]:
    return {"v": msg.VERSION, "type": msg.TYPE, **msg.to_wire(), **changes}


def without(msg: Message, name: str) -> dict[str, Any]:
    w = wire(msg)
    del w[name]
    return w


def reason(cls: type[Message], payload: Any, key: str | None = None) -> str:
    with pytest.raises(DecodeError) as info:
        if key is None:
            decode_as(cls, payload)
        else:
            keys.decode(key, payload)
    assert type(info.value) is DecodeError
    return info.value.reason


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


arm, frame, calib = EXAMPLES[ArmState], EXAMPLES[CameraFrame], EXAMPLES[CameraCalibration]
traj, seg_wire = EXAMPLES[JointTrajectory], EXAMPLES[JointTrajectory].segments[0].to_wire()
obs, status, serve = EXAMPLES[BallObservation], EXAMPLES[PlannerStatus], EXAMPLES[ServeCommand]
wstatus, outcome = EXAMPLES[WamStatus], EXAMPLES[Outcome]
nan_q = [0.0, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0]

BAD: list[tuple[str, type[Message], Any, str]] = [
    # (case, type, payload, the reason starts with)
    ("random bytes", ArmState, b"\xc1\x00\xff", "ArmState: payload: not valid msgpack"),
    ("empty payload", ArmState, b"", "ArmState: payload: not valid msgpack"),
    ("trailing bytes", ArmState, encode(arm) + b"\x00", "ArmState: payload: not valid msgpack"),
    ("not bytes", ArmState, "hello", "ArmState: payload: expected bytes, got str"),
    ("not a map", ArmState, pack([1, 2]), "ArmState: payload: expected a msgpack map, got list"),
    ("oversized payload", ArmState, bytes(ArmState.MAX_BYTES + 1),
     "ArmState: payload: 4097 bytes, more than the limit of 4096"),
    ("wrong type name", ArmState, encode(Clock(stamp_ns=1)),
     "ArmState.type: expected 'ArmState', got 'Clock'"),
    ("missing type", ArmState, pack(without(arm, "type")), "ArmState.type: missing"),
    ("missing version", ArmState, pack(without(arm, "v")), "ArmState.v: missing"),
    ("wrong version", ArmState, pack(wire(arm, v=2)), "ArmState.v: schema version 2 is not supported"),
    ("bool version", ArmState, pack(wire(arm, v=True)), "ArmState.v: expected an integer"),
    ("missing field", ArmState, pack(without(arm, "q")), "ArmState.q: missing"),
    ("unknown field", ArmState, pack(wire(arm, extra=1)), "ArmState.extra: unknown field"),
    ("nil required field", ArmState, pack(wire(arm, qd=None)), "ArmState.qd: is nil"),
    ("short array", ArmState, pack(wire(arm, q=[0.0] * 6)), "ArmState.q: expected 7 entries, got 6"),
    ("oversized array", ArmState, pack(wire(arm, q=[0.0] * 300)), "ArmState.q: expected 7 entries, got 300"),
    ("array not a list", ArmState, pack(wire(arm, q=1.0)), "ArmState.q: expected a list of 7, got float"),
    ("NaN", ArmState, pack(wire(arm, q=nan_q)), "ArmState.q[3]: not finite (nan)"),
    ("inf", ArmState, pack(wire(arm, qd=[math.inf] * 7)), "ArmState.qd[0]: not finite (inf)"),
    ("string number", ArmState, pack(wire(arm, q=["1.0"] * 7)), "ArmState.q[0]: expected a number, got str"),
    ("bool number", ArmState, pack(wire(arm, q=[True] * 7)), "ArmState.q[0]: expected a number, got bool"),
    ("negative stamp", ArmState, pack(wire(arm, stamp_ns=-1)), "ArmState.stamp_ns: -1 is outside"),
    ("float stamp", ArmState, pack(wire(arm, stamp_ns=1.0)), "ArmState.stamp_ns: expected an integer"),
    ("uint64 stamp", ArmState, pack(wire(arm, stamp_ns=2**64 - 1)),
     "ArmState.stamp_ns: 18446744073709551615 is outside"),
    ("flat matrix", CameraCalibration, pack(wire(calib, K=[1.0] * 9)),
     "CameraCalibration.K: expected 3 entries (shape (3, 3)), got 9"),
    ("matrix of numbers", CameraCalibration, pack(wire(calib, K=[1.0] * 3)),
     "CameraCalibration.K[0]: expected a list of 3, got float"),
    ("ragged matrix", CameraCalibration, pack(wire(calib, K=[[1.0, 0, 0], [0, 1.0], [0, 0, 1.0]])),
     "CameraCalibration.K[1]: expected 3 entries, got 2"),
    ("transposed K", CameraCalibration, pack(wire(calib, K=calib.K.T.tolist())),
     "CameraCalibration.K: must be upper triangular"),
    ("not a rotation", CameraCalibration, pack(wire(calib, R_CW=(2 * np.eye(3)).tolist())),
     "CameraCalibration.R_CW: not a rotation"),
    ("reflection", CameraCalibration, pack(wire(calib, R_CW=(-np.eye(3)).tolist())),
     "CameraCalibration.R_CW: not a rotation"),
    ("frame size mismatch", CameraFrame, pack(wire(frame, data=bytes(23))),
     "CameraFrame.data: 23 bytes, but width*height*channels = 4*2*3 = 24"),
    ("mono8 size mismatch", CameraFrame, pack(wire(frame, encoding="mono8")),
     "CameraFrame.data: 24 bytes, but width*height*channels = 4*2*1 = 8"),
    ("unknown encoding", CameraFrame, pack(wire(frame, encoding="yuv422")),
     "CameraFrame.encoding: 'yuv422' is not one of rgb8, bgr8, mono8"),
    ("pixels as str", CameraFrame, pack(wire(frame, data="abc")), "CameraFrame.data: expected bytes"),
    ("zero width", CameraFrame, pack(wire(frame, width=0)), "CameraFrame.width: 0 is outside [1, 8192]"),
    ("bad camera name", CameraFrame, pack(wire(frame, camera="a/b")),
     "CameraFrame.camera: 'a/b' is not a name"),
    ("oversized frame", CameraFrame, bytes(CameraFrame.MAX_BYTES + 1), "CameraFrame: payload: 6221825 bytes"),
    ("unknown outcome", Outcome, pack(wire(outcome, outcome="great")),
     "Outcome.outcome: 'great' is not one of returned"),
    ("returned without contact", Outcome, pack(wire(outcome, contact_time_ns=None)),
     "Outcome.outcome: 'returned' needs"),
    ("state serve without state", ServeCommand, pack(wire(serve, mode="state", seed=None)),
     "ServeCommand.p0_WB: required in mode 'state'"),
    ("launcher serve with state", ServeCommand, pack(wire(serve, v0_WB=[0.0, 0.0, 0.0])),
     "ServeCommand.v0_WB: must be nil in mode 'launcher'"),
    ("state serve with seed", ServeCommand,
     pack(wire(serve, mode="state", p0_WB=[0.0] * 3, v0_WB=[0.0] * 3, w0_WB=[0.0] * 3)),
     "ServeCommand.seed: must be nil in mode 'state'"),
    ("unknown serve mode", ServeCommand, pack(wire(serve, mode="random")), "ServeCommand.mode: 'random'"),
    ("gap between segments", JointTrajectory,
     pack(wire(traj, segments=[seg_wire, {**seg_wire, "t0_ns": 10**9 + 500_005_000}])),
     "JointTrajectory.segments[1].t0_ns: starts 5000 ns after the end of segment 0"),
    ("overlapping segments", JointTrajectory,
     pack(wire(traj, segments=[seg_wire, {**seg_wire, "t0_ns": 10**9}])),
     "JointTrajectory.segments[1].t0_ns: starts -500000000 ns after"),
    ("too many segments", JointTrajectory, pack(wire(traj, segments=[seg_wire] * (MAX_SEGMENTS + 1))),
     "JointTrajectory.segments: 17 entries, expected 1 to 16"),
    ("no segments", JointTrajectory, pack(wire(traj, segments=[])),
     "JointTrajectory.segments: 0 entries, expected 1 to 16"),
    ("zero duration", JointTrajectory, pack(wire(traj, segments=[{**seg_wire, "duration_s": 0.0}])),
     "JointTrajectory.segments[0].duration_s: 0.0 is outside"),
    ("NaN duration", JointTrajectory, pack(wire(traj, segments=[{**seg_wire, "duration_s": math.nan}])),
     "JointTrajectory.segments[0].duration_s: not finite"),
    ("coeffs shape", JointTrajectory, pack(wire(traj, segments=[{**seg_wire, "coeffs": [[0.0] * 7] * 5}])),
     "JointTrajectory.segments[0].coeffs: expected 6 entries (shape (6, 7)), got 5"),
    ("coeffs NaN", JointTrajectory,
     pack(wire(traj, segments=[{**seg_wire, "coeffs": [[0.0] * 7] * 5 + [nan_q]}])),
     "JointTrajectory.segments[0].coeffs[5][3]: not finite (nan)"),
    ("segment field missing", JointTrajectory,
     pack(wire(traj, segments=[{"t0_ns": 0, "duration_s": 1.0}])),
     "JointTrajectory.segments[0].coeffs: missing"),
    ("segment not a map", JointTrajectory, pack(wire(traj, segments=[[0, 1.0]])),
     "JointTrajectory.segments[0]: expected a map, got list"),
    ("counter name", WamStatus, pack(wire(wstatus, counters={"a b": 1})),
     "WamStatus.counters: key 'a b' is not a name"),
    ("negative counter", WamStatus, pack(wire(wstatus, counters={"x": -1})),
     "WamStatus.counters['x']: -1 is outside"),
    ("too many counters", WamStatus, pack(wire(wstatus, counters={f"c{i}": i for i in range(65)})),
     "WamStatus.counters: 65 entries, expected 0 to 64"),
    ("long reason", WamStatus, pack(wire(wstatus, reason="x" * 300)),
     "WamStatus.reason: 300 bytes of UTF-8, more than the limit of 256"),
    ("unknown driver state", WamStatus, pack(wire(wstatus, state="broken")), "WamStatus.state: 'broken'"),
    ("residuals vs n_cameras", BallObservation, pack(wire(obs, n_cameras=3)),
     "BallObservation.residuals_px: 2 entries, expected n_cameras = 3"),
    ("not seen with cameras", BallObservation, pack(wire(obs, p_WB=None)),
     "BallObservation.n_cameras: must be 0 exactly when p_WB is nil"),
    ("negative residual", BallObservation, pack(wire(obs, residuals_px={"left": -1.0, "right": 0.0})),
     "BallObservation.residuals_px['left']: -1.0 is outside"),
    ("hit point without time", PlannerStatus, pack(wire(status, hit_time_ns=None)),
     "PlannerStatus.hit_time_ns: must be nil exactly when p_WH is nil"),
    ("unknown stage", PlannerStatus, pack(wire(status, stage="dancing")), "PlannerStatus.stage: 'dancing'"),
]


@pytest.mark.parametrize(("case", "cls", "payload", "expected"), BAD, ids=[b[0] for b in BAD])
def test_malformed_payload_is_refused_with_a_reason(case: str, cls: type[Message], payload: Any,
                                                    expected: str) -> None:
    assert reason(cls, payload).startswith(expected)


def test_examples_cover_every_message() -> None:
    assert set(EXAMPLES) == set(MESSAGES)


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
def test_example_round_trip(cls: type[Message]) -> None:
    msg = EXAMPLES[cls]
    assert decode_as(cls, encode(msg)) == msg


def test_wire_format_is_a_plain_msgpack_map() -> None:
    raw = msgpack.unpackb(encode(arm))
    assert raw == {"v": 1, "type": "ArmState", "stamp_ns": 2_000_000, "seq": 1, "q": [0.0] * 7,
                   "qd": [0.0] * 7, "tau_applied": [0.0] * 7, "epoch": 0}
    assert msgpack.unpackb(encode(calib))["K"] == [[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]]


def test_integers_are_accepted_for_floats() -> None:
    """Some msgpack libraries (JavaScript) send 1.0 as the integer 1."""
    msg = decode_as(ArmState, pack(wire(arm, q=[1, 2, 3, 4, 5, 6, 7])))
    assert msg.q.dtype == np.float64 and msg.q[6] == 7.0


def test_construction_validates() -> None:
    with pytest.raises(FieldError, match=r"^q: expected shape \(7,\), got \(6,\)"):
        ArmState(stamp_ns=0, seq=0, q=np.zeros(6), qd=Z7, tau_applied=Z7)
    with pytest.raises(FieldError, match=r"^tau\[2\]: not finite"):
        JointTorque(stamp_ns=0, seq=0, tau=[0, 0, math.nan, 0, 0, 0, 0], brake=False)
    with pytest.raises(FieldError, match="^seq: expected an integer"):
        JointTorque(stamp_ns=0, seq=1.5, tau=Z7, brake=False)
    with pytest.raises(FieldError, match="^data: 3 bytes"):
        CameraFrame(stamp_ns=0, camera="c", seq=0, width=1, height=1, encoding="mono8", data=b"abc")


def test_messages_are_frozen_and_own_their_arrays() -> None:
    q = np.zeros(7)
    msg = ArmState(stamp_ns=0, seq=np.int64(3), q=q, qd=Z7, tau_applied=Z7)
    q[0] = 1.0
    assert msg.q[0] == 0.0 and type(msg.seq) is int
    with pytest.raises(ValueError, match="read-only"):
        msg.q[0] = 2.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        msg.seq = 4  # type: ignore[misc]
    assert msg != ArmState(stamp_ns=0, seq=3, q=Z7 + 1, qd=Z7, tau_applied=Z7)
    assert msg == ArmState(stamp_ns=0, seq=3, q=Z7, qd=Z7, tau_applied=Z7)


def test_frame_image_view() -> None:
    pixels = np.arange(2 * 4 * 3, dtype=np.uint8).reshape(2, 4, 3)
    msg = CameraFrame(stamp_ns=0, camera="c", seq=0, width=4, height=2, encoding="bgr8",
                      data=pixels.tobytes())
    np.testing.assert_array_equal(decode_as(CameraFrame, encode(msg)).image(), pixels)
    mono = CameraFrame(stamp_ns=0, camera="c", seq=0, width=4, height=2, encoding="mono8", data=bytes(8))
    assert mono.image().shape == (2, 4)
    assert "data" not in repr(msg)


def test_full_hd_frame_round_trips() -> None:
    n = 1920 * 1080 * 3
    msg = CameraFrame(stamp_ns=0, camera="c", seq=0, width=1920, height=1080, encoding="rgb8", data=bytes(n))
    assert decode_as(CameraFrame, encode(msg)) == msg


def _worst_case(cls: type[Struct]) -> dict[str, Any]:
    """The largest wire map the specs of `cls` allow, field by field."""
    out: dict[str, Any] = {}
    for f in cls.FIELDS:
        out[f.name] = _worst_value(f)
    return out


def _worst_value(f: FieldSpec) -> Any:
    match f.kind:
        case "int":
            return INT64_MAX if f.hi is None else int(f.hi)
        case "float":
            return 1.5e300
        case "bool":
            return True
        case "str":
            return max(f.choices, key=len) if f.choices else "x" * f.max_len
        case "name":
            return "n" * 64
        case "bytes":
            return bytes(f.max_len)
        case "array":
            return np.full(f.shape, 1.5e300).tolist()
        case "map":
            value = INT64_MAX if f.item == "int" else 1.5e300
            return {f"{i:064d}": value for i in range(f.max_len)}
        case "list":
            return [_worst_case(f.item)] * f.max_len
    raise AssertionError(f.kind)


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
def test_max_bytes_fits_the_largest_valid_message(cls: type[Message]) -> None:
    size = len(pack({"v": cls.VERSION, "type": cls.TYPE, **_worst_case(cls)}))
    assert size <= cls.MAX_BYTES
    if cls is not CameraFrame:
        assert 4 * max(size, 4096) >= cls.MAX_BYTES, "limit far above what the message can need"


@pytest.mark.parametrize("cls", [*MESSAGES, TrajectorySegment], ids=lambda c: c.__name__)
def test_every_field_states_its_meaning_and_unit(cls: type[Struct]) -> None:
    for f in cls.FIELDS:
        assert f.doc, f"{cls.__name__}.{f.name} has no doc"
        if f.kind in ("float", "array") or f.name.endswith("_ns"):
            assert f.unit, f"{cls.__name__}.{f.name} has no unit"
        if f.name[:2] in ("p_", "v_", "w_") or "_W" in f.name:
            assert f.frame, f"{cls.__name__}.{f.name} has no frame"


def test_decode_error_is_a_value_error_with_reason() -> None:
    err = DecodeError("ArmState.q: missing")
    assert isinstance(err, ValueError) and err.reason == str(err)
