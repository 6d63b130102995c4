"""The vision node's patience with an incomplete frame set: in realtime it answers from the cameras it has
after frame_set_timeout_ms of wall time (a camera may be gone); in lockstep it waits for the set to
complete, however late a loaded machine delivers the last frame, so that a run does not depend on load."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from interfaces import keys
from interfaces.codec import decode_as
from interfaces.messages import BallObservation, CameraFrame
from runtime.bus_config import BusConfig
from runtime.service import Service
from services.vision.config import VisionNodeConfig
from services.vision.node import VisionNode
from tests.unit.test_graph_nodes import RecordingSession, _calibration

TIMEOUT_MS = 30.0


def frame(camera: str, seq: int) -> CameraFrame:
    image = np.zeros((240, 320, 3), np.uint8)
    return CameraFrame(stamp_ns=seq * 16_666_667, camera=camera, seq=seq, width=320, height=240, encoding="rgb8",
                       data=image.tobytes())


def answers(session: RecordingSession) -> list[BallObservation]:
    pub = next(d for d in session.declarations if d.kind == "publisher" and d.key == keys.VISION_BALL)
    return [decode_as(BallObservation, p) for p in pub.puts]


@pytest.mark.parametrize("lockstep", [False, True])
def test_an_incomplete_frame_set_is_answered_late_only_in_realtime(lockstep):
    session = RecordingSession()
    service = Service("vision", BusConfig(), session=session)
    config = VisionNodeConfig(frame_set_timeout_ms=TIMEOUT_MS)
    node = VisionNode(config, service, lockstep)
    thread = threading.Thread(target=node.run, daemon=True)
    thread.start()
    try:
        for i, camera in enumerate(config.cameras):
            key = keys.camera_calibration_key(camera)
            session.wait_for(lambda k=key: bool(session.subscribers_of(k)), "the calibration subscriber",
                             thread.is_alive)
            session.deliver(key, _calibration(camera, 0.5 * i))
        first, second = config.cameras[:2]
        session.wait_for(lambda: bool(session.subscribers_of(keys.camera_frame_key(first))), "the frame subscriber",
                         thread.is_alive)
        session.deliver(keys.camera_frame_key(first), frame(first, 0))
        time.sleep(10 * TIMEOUT_MS / 1e3)  # the second camera's frame is late by ten timeouts
        early = answers(session)
        session.deliver(keys.camera_frame_key(second), frame(second, 0))
        deadline = time.monotonic() + 5.0
        while not answers(session) and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        service.stopping.set()
        thread.join(5.0)
        service.close()
    assert [a.seq for a in answers(session)] == [0]  # one answer per frame set, either way
    if lockstep:
        assert early == []  # it waited for the late frame
    else:
        assert [a.seq for a in early] == [0]  # answered from one camera after the timeout
