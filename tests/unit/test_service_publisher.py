"""runtime.service's bus costs: a publisher that nobody listens to neither encodes nor puts (and still counts),
and starts putting the moment a subscriber appears; a direct subscriber (on the network thread) gets every
message, decoded and counted as the default one does. Real Zenoh sessions on a loopback port, no router."""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import numpy as np
import pytest
import zenoh

from interfaces import codec, keys
from interfaces.messages import JointTorque
from runtime import service as service_module
from runtime.bus_config import BusConfig
from runtime.service import Service, counter_name
from tests.integration.bus_harness import free_port


def _session(listen: str | None = None, connect: str | None = None) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    conf.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
    return zenoh.open(conf)


@pytest.fixture
def pair():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a, b = _session(listen=endpoint), _session(connect=endpoint)
    yield a, b
    b.close()
    a.close()


def _wait(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_nobody_listening_no_encoding_then_a_subscriber_gets_every_put(pair, monkeypatch):
    a, b = pair
    encoded: list[Any] = []
    real_encode = codec.encode
    monkeypatch.setattr(service_module, "encode", lambda m: encoded.append(m) or real_encode(m))
    sender = Service("sim_bridge", BusConfig(), session=a)
    pub = sender.publisher(keys.SIM_WAM_TORQUE)
    msg = JointTorque(stamp_ns=1, seq=1, tau=np.zeros(7), brake=True)
    assert not pub.wanted()
    for _ in range(10):
        pub.put(msg)
    assert encoded == []  # nobody matched: nothing encoded, nothing sent
    assert sender.counters()[counter_name(keys.SIM_WAM_TORQUE, "out")] == 10  # but published, as before

    got: list[int] = []
    receiver = Service("wam_driver", BusConfig(), session=b)
    receiver.subscribe(keys.SIM_WAM_TORQUE, lambda _k, m: got.append(m.seq))
    # the put asks Zenoh's matching status itself when the listener has not said so yet: nothing is lost
    # once Zenoh knows of the subscriber, whatever the listener's thread does
    assert _wait(lambda: bool(a.declare_publisher(keys.SIM_WAM_TORQUE).matching_status.matching))
    for seq in range(2, 12):
        pub.put(JointTorque(stamp_ns=seq, seq=seq, tau=np.zeros(7), brake=True))
    assert _wait(lambda: len(got) == 10)
    assert got == list(range(2, 12)) and len(encoded) == 10
    assert _wait(pub.wanted)  # the listener's view, for callers that would rather not build a message


def test_a_direct_subscriber_runs_on_the_network_thread_and_counts_as_the_default_one(pair):
    a, b = pair
    receiver = Service("wam_driver", BusConfig(), session=b)
    threads: set[int] = set()
    got: list[int] = []

    def on_msg(_key: str, m: JointTorque) -> None:
        threads.add(threading.get_ident())
        got.append(m.seq)

    receiver.subscribe(keys.SIM_WAM_TORQUE, on_msg, direct=True)
    pub = a.declare_publisher(keys.SIM_WAM_TORQUE)
    assert _wait(lambda: bool(pub.matching_status.matching))
    for seq in range(200):
        pub.put(codec.encode(JointTorque(stamp_ns=seq, seq=seq, tau=np.zeros(7), brake=False)))
    pub.put(b"\xc1 not msgpack")
    assert _wait(lambda: len(got) == 200 and receiver.counters().get(
        counter_name(keys.SIM_WAM_TORQUE, "decode_errors")) == 1)
    assert got == list(range(200))
    assert receiver.counters()[counter_name(keys.SIM_WAM_TORQUE, "in")] == 200
    assert threading.get_ident() not in threads and threads <= service_module._KEPT_THREAD_STATES


def test_direct_payloads_run_on_the_network_thread_in_order_and_are_counted(pair):
    """subscribe_payloads(direct=True) (vision's camera frames): every payload, in order, handed over by the
    network thread that received it, counted as received; a frame-sized one arrives whole."""
    a, b = pair
    receiver = Service("vision", BusConfig(), session=b)
    threads: set[int] = set()
    got: list[bytes] = []

    def on_payload(key: str, payload: bytes) -> None:
        threads.add(threading.get_ident())
        got.append(payload)

    receiver.subscribe_payloads(keys.camera_frame_key("cam_left"), on_payload, direct=True)
    # blocking, as lockstep's frames: a loaded machine must not drop a put of this test's burst
    pub = a.declare_publisher(keys.camera_frame_key("cam_left"), congestion_control=zenoh.CongestionControl.BLOCK)
    assert _wait(lambda: bool(pub.matching_status.matching))
    frame = bytes(range(256)) * 900  # 230 KB, as a 320x240 rgb8 image
    for k in range(50):
        pub.put(b"%d" % k)
    pub.put(frame)
    assert _wait(lambda: len(got) == 51)
    assert got[:50] == [b"%d" % k for k in range(50)] and got[50] == frame
    assert receiver.counters()[counter_name(keys.camera_frame_key("cam_left"), "in")] == 51
    assert threading.get_ident() not in threads and threads <= service_module._KEPT_THREAD_STATES


def test_a_ring_subscription_keeps_the_newest_payloads_until_taken_and_counts_them(pair):
    """Service.subscribe_ring (the planner's 500 Hz arm states): no handler runs per message; take() gives what
    came since the last take, oldest first, at most `capacity` of the newest, and counts them as received."""
    a, b = pair
    receiver = Service("planner", BusConfig(), session=b)
    ring = receiver.subscribe_ring(keys.WAM_STATE, capacity=50)
    pub = a.declare_publisher(keys.WAM_STATE)
    assert _wait(lambda: bool(pub.matching_status.matching))
    assert ring.take() == []
    for k in range(30):
        pub.put(b"%d" % k)
    got: list[bytes] = []
    assert _wait(lambda: got.extend(ring.take()) or len(got) == 30)
    assert got == [b"%d" % k for k in range(30)] and ring.take() == []
    marks: list[int] = []
    receiver.subscribe(keys.SIM_WAM_TORQUE, lambda _k, m: marks.append(m.seq))
    mark = a.declare_publisher(keys.SIM_WAM_TORQUE)
    assert _wait(lambda: bool(mark.matching_status.matching))
    for k in range(30, 200):  # more than the ring holds before the next take: the oldest are dropped
        pub.put(b"%d" % k)
    # a message on another key after them, over the same link: once it is in, so are they
    mark.put(codec.encode(JointTorque(stamp_ns=1, seq=1, tau=np.zeros(7), brake=True)))
    assert _wait(lambda: marks == [1])
    assert ring.take() == [b"%d" % k for k in range(150, 200)]
    assert receiver.counters()[counter_name(keys.WAM_STATE, "in")] == 30 + 50


def test_freeze_heap_takes_the_start_up_heap_out_of_the_collectors_passes():
    """What run_node does before a node runs: afterwards a full collection has nothing of the start-up heap to
    scan (it took ~80 ms per pass in a service, enough to stall the realtime world loop)."""
    import gc

    from runtime.service import freeze_heap

    keep = [[i] for i in range(10_000)]  # a heap to freeze
    assert len(gc.get_objects()) > 10_000
    try:
        freeze_heap()
        assert gc.get_freeze_count() > 10_000
        assert len(gc.get_objects()) < 1_000  # what a full pass now scans
    finally:
        gc.unfreeze()
    assert keep
