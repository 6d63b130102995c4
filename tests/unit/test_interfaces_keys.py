"""The key table: complete, consistent, and decode by key."""

from __future__ import annotations

import pytest

from interfaces import keys
from interfaces.codec import DecodeError, Message, encode
from interfaces.messages import MESSAGES, ArmState, CameraCalibration, CameraFrame, Clock, ServiceCounters

CONTRACT_KEYS = {  # docs/interfaces.md: the streams, the calibrations, the lockstep tick and the counters queryable
    "tt/clock", "tt/sim/camera/*/frame", "tt/sim/camera/*/calibration", "tt/sim/ball/truth", "tt/sim/ball/truth_batch",
    "tt/sim/outcome",
    "tt/sim/serve", "tt/sim/wam/state", "tt/sim/lockstep/tick", "tt/sim/wam/torque", "tt/vision/ball",
    "tt/planner/status", "tt/planner/trajectory", "tt/wam/state", "tt/wam/status", "tt/admin/*/counters",
    "tt/sim/status",
}


def frame(camera: str) -> CameraFrame:
    return CameraFrame(stamp_ns=1, camera=camera, seq=0, width=1, height=1, encoding="mono8", data=b"\x00")


def test_table_has_the_contract_keys_each_with_a_message_type() -> None:
    assert {t.key for t in keys.TOPICS} == CONTRACT_KEYS
    assert len({t.key for t in keys.TOPICS}) == len(keys.TOPICS)
    for t in keys.TOPICS:
        assert isinstance(t.message, type) and issubclass(t.message, Message), t.key
        assert t.description
        assert t.rate_hz is None or t.rate_hz > 0
        if "*" in t.key:
            assert t.name_field in {f.name for f in t.message.FIELDS}, t.key
    assert {t.message for t in keys.TOPICS} == set(MESSAGES)
    assert keys.ALIVE == "tt/alive/*"


def test_key_helpers() -> None:
    assert keys.camera_frame_key("left") == "tt/sim/camera/left/frame"
    assert keys.camera_calibration_key("cam_2") == "tt/sim/camera/cam_2/calibration"
    assert keys.admin_counters_key("vision") == "tt/admin/vision/counters"
    assert keys.alive_key("planner") == "tt/alive/planner"
    for bad in ("", "a/b", "*", "**", "x" * 65, "a b"):
        with pytest.raises(ValueError, match="not a valid name"):
            keys.camera_frame_key(bad)


def test_lookup_of_concrete_and_wildcard_keys() -> None:
    assert keys.message_type("tt/sim/camera/left/frame") is CameraFrame
    assert keys.message_type("tt/sim/camera/*/calibration") is CameraCalibration
    assert keys.message_type("tt/admin/planner/counters") is ServiceCounters
    assert keys.message_type("tt/clock") is Clock
    assert keys.topic_for(keys.SIM_WAM_STATE).message is ArmState
    for unknown in ("tt/nope", "tt/sim/camera/left", "tt/sim/camera/a/b/frame", "tt/admin//counters", "tt/clock/x"):
        with pytest.raises(KeyError):
            keys.topic_for(unknown)


def test_decode_by_key() -> None:
    assert keys.decode("tt/sim/camera/left/frame", encode(frame("left"))) == frame("left")
    assert keys.decode(keys.SIM_CAMERA_FRAME, encode(frame("left"))) == frame("left")
    with pytest.raises(DecodeError, match="^CameraFrame.camera: 'left' does not match the key's 'right'"):
        keys.decode("tt/sim/camera/right/frame", encode(frame("left")))
    with pytest.raises(DecodeError, match="^ServiceCounters.service: 'vision' does not match the key's 'planner'"):
        keys.decode("tt/admin/planner/counters", encode(ServiceCounters(stamp_ns=0, service="vision", counters={})))
    with pytest.raises(DecodeError, match="^key 'tt/nope': not a key"):
        keys.decode("tt/nope", b"")
    with pytest.raises(DecodeError, match="^ArmState.type: expected 'ArmState', got 'Clock'"):
        keys.decode("tt/sim/wam/state", encode(Clock(stamp_ns=0)))


def test_decode_accepts_a_key_expression_object() -> None:
    class KeyExpr:  # stands in for zenoh.KeyExpr, which converts with str()
        def __str__(self) -> str:
            return "tt/clock"

    assert keys.decode(KeyExpr(), encode(Clock(stamp_ns=3))) == Clock(stamp_ns=3)  # type: ignore[arg-type]
