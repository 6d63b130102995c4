"""`tt replay`: which recorded keys it plays, the recorded timing (and --rate), recorded order as fast as the
bus goes, and lockstep pacing by the receivers' answers, on a real Zenoh session (one process, no router)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from interfaces import keys
from interfaces.codec import encode
from interfaces.messages import ArmState, BallObservation, PlannerStatus
from runtime.bus import open_session
from runtime.bus_config import BusConfig
from tt.recording import Recorder
from tt.replay import ANSWERS, Answers, ReplayError, realtime_delay_s, recorded_topics, replay, select_topics

TICK_NS = 2_000_000


def arm(k: int) -> bytes:
    z7 = np.zeros(7)
    return encode(ArmState(stamp_ns=k * TICK_NS, seq=k, q=z7, qd=z7, tau_applied=z7))


def observation(seq: int) -> bytes:
    return encode(BallObservation(stamp_ns=seq * 16_666_667, seq=seq, p_WB=None, n_cameras=0, residuals_px={}))


def status(obs_seq: int) -> bytes:
    return encode(PlannerStatus(stamp_ns=0, obs_seq=obs_seq, stage="awaiting", track_id=None, p_WH=None,
                                hit_time_ns=None, goal_bounce_xy_W=None, goal_net_z_W=None, trajectory_seq=None,
                                reason=""))


def recording(tmp_path, items: list[tuple[str, bytes, int]]):
    """A recording of (key, payload, log_time [ns]) in this order."""
    rec = Recorder(tmp_path / "r.mcap")
    rec.open_all()
    for key, payload, log_ns in items:
        rec.on_payload(key, payload, log_time_ns=log_ns)
    rec.close()
    return rec.path


@pytest.fixture
def session():
    # alone: puts reach its own subscribers
    s = open_session(BusConfig(mode="peer", connect=(), listen=(), auth="none"), "tt")
    yield s
    s.close()


class Listener:
    """What arrives on some keys, with the wall time of arrival."""

    def __init__(self, session, key_exprs) -> None:
        self.got: list[tuple[str, bytes, float]] = []
        self._lock = threading.Lock()
        for key in key_exprs:  # on the delivering thread: across keys in the order of arrival
            session.declare_subscriber(key, zenoh.handlers.Callback(self._on, indirect=False))

    def _on(self, sample) -> None:
        with self._lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))


def test_key_selection_over_the_recorded_keys(tmp_path):
    path = recording(tmp_path, [(keys.WAM_STATE, b"a", 1), ("tt/sim/camera/cam_left/frame", b"b", 2),
                                (keys.VISION_BALL, b"c", 3), ("tt/sim/camera/cam_right/frame", b"d", 4)])
    recorded = recorded_topics(path)
    assert recorded == [keys.WAM_STATE, "tt/sim/camera/cam_left/frame", keys.VISION_BALL,
                        "tt/sim/camera/cam_right/frame"]
    assert select_topics(recorded, None) == recorded
    assert select_topics(recorded, ["tt/sim/camera/*/frame"]) == ["tt/sim/camera/cam_left/frame",
                                                                  "tt/sim/camera/cam_right/frame"]
    assert select_topics(recorded, ["*/ball", keys.WAM_STATE]) == [keys.WAM_STATE, keys.VISION_BALL]
    with pytest.raises(ValueError, match="selects none of the recorded keys"):
        select_topics(recorded, ["tt/planner/*"])


def test_realtime_delay():
    assert realtime_delay_s(3_000_000_000, 1_000_000_000, 10_000_000_000, 10_500_000_000, 1.0) == 1.5
    assert realtime_delay_s(3_000_000_000, 1_000_000_000, 10_000_000_000, 10_500_000_000, 4.0) == 0.0
    assert realtime_delay_s(1_000_000_000, 1_000_000_000, 10_000_000_000, 10_500_000_000, 1.0) < 0


@pytest.mark.parametrize("rate", [1.0, 2.0])
def test_realtime_keeps_the_recorded_gaps_divided_by_the_rate(tmp_path, session, rate):
    log_ns = [0, 100_000_000, 150_000_000, 400_000_000]  # gaps 100, 50, 250 ms
    path = recording(tmp_path, [(keys.SIM_WAM_STATE, arm(k), 1_000_000_000 + t) for k, t in enumerate(log_ns)])
    listener = Listener(session, [keys.SIM_WAM_STATE])
    sent = replay(path, [keys.SIM_WAM_STATE], session, "realtime", rate=rate, wait_s=2.0, say=lambda _: None)
    assert sent[keys.SIM_WAM_STATE] == 4
    assert [p for _, p, _ in listener.got] == [arm(k) for k in range(4)]  # the bytes as recorded
    arrived_ms = [1e3 * (t - listener.got[0][2]) for _, _, t in listener.got]
    for got, recorded in zip(arrived_ms, log_ns, strict=True):  # never early; late by the machine's noise only
        assert recorded / 1e6 / rate - 5 <= got <= recorded / 1e6 / rate + 60


def test_asap_plays_in_recorded_order_without_the_gaps(tmp_path, session):
    items = [(keys.SIM_WAM_STATE if k % 3 else keys.VISION_BALL, arm(k) if k % 3 else observation(k),
              k * 500_000_000) for k in range(30)]  # 15 s of recorded time
    path = recording(tmp_path, items)
    listener = Listener(session, [keys.SIM_WAM_STATE, keys.VISION_BALL])
    started = time.monotonic()
    sent = replay(path, [keys.SIM_WAM_STATE, keys.VISION_BALL], session, "asap", wait_s=2.0, say=lambda _: None)
    assert time.monotonic() - started < 5.0
    assert sum(sent.values()) == 30
    assert [(k, p) for k, p, _ in listener.got] == [(k, p) for k, p, _ in items]


def test_lockstep_waits_for_each_answer_before_the_next_message_on_the_key(tmp_path, session):
    items = []
    for n in range(5):  # an observation, then four driver states, as a lockstep run records them
        items.append((keys.VISION_BALL, observation(n), 10 * n))
        items += [(keys.WAM_STATE, arm(8 * n + i), 10 * n + 1 + i) for i in range(4)]
    path = recording(tmp_path, items)
    token = session.liveliness().declare_token(keys.alive_key("planner"))  # a planner is on the bus
    answered: list[int] = []
    order: list[str] = []
    status_pub = session.declare_publisher(keys.PLANNER_STATUS)

    def planner(sample) -> None:  # answers each observation 50 ms later, from its own thread
        seq = keys.decode(str(sample.key_expr), sample.payload.to_bytes()).seq
        order.append(f"obs {seq}")

        def answer() -> None:
            time.sleep(0.05)
            answered.append(seq)
            order.append(f"status {seq}")
            status_pub.put(status(seq))

        threading.Thread(target=answer).start()

    # on the publishing thread (a local put delivers at once): `order` is the order of the replay's puts
    session.declare_subscriber(keys.VISION_BALL, zenoh.handlers.Callback(planner, indirect=False))
    session.declare_subscriber(keys.WAM_STATE, zenoh.handlers.Callback(lambda s: order.append("state"),
                                                                       indirect=False))
    said: list[str] = []
    sent = replay(path, [keys.VISION_BALL, keys.WAM_STATE], session, "lockstep", wait_s=2.0, say=said.append)
    token.undeclare()
    assert sent[keys.VISION_BALL] == 5 and sent[keys.WAM_STATE] == 20
    assert answered == [0, 1, 2, 3, 4]  # it returned only after the last answer
    for n in range(1, 5):  # no observation before the answer to the one before it
        assert order.index(f"status {n - 1}") < order.index(f"obs {n}")
    # the states were not held back with the observations: all of them in the recorded order
    assert [o for o in order if not o.startswith("status")] == [item for n in range(5)
                                                                for item in (f"obs {n}", *["state"] * 4)]
    assert any("paced by tt/planner/status (planner) for tt/vision/ball" in line for line in said)


def test_lockstep_paces_nothing_without_an_answering_service_or_when_the_answers_are_replayed(tmp_path, session):
    path = recording(tmp_path, [(keys.VISION_BALL, observation(n), n) for n in range(3)]
                     + [(keys.PLANNER_STATUS, status(n), 10 + n) for n in range(3)])
    said: list[str] = []
    assert replay(path, [keys.VISION_BALL], session, "lockstep", wait_s=0.0, say=said.append)[keys.VISION_BALL] == 3
    token = session.liveliness().declare_token(keys.alive_key("planner"))
    sent = replay(path, [keys.VISION_BALL, keys.PLANNER_STATUS], session, "lockstep", wait_s=0.0, say=said.append)
    token.undeclare()
    assert sum(sent.values()) == 6
    assert not any("paced by" in line for line in said)


def test_an_answer_that_does_not_come_stops_the_replay_with_a_reason():
    answers = Answers()
    with pytest.raises(ReplayError, match="no answer on tt/planner/status from planner naming obs_seq 3"):
        answers.wait(ANSWERS[keys.VISION_BALL], 3, 0.2, threading.Event())
    answers.on_answer(ANSWERS[keys.VISION_BALL], keys.decode(keys.PLANNER_STATUS, status(3)))
    answers.wait(ANSWERS[keys.VISION_BALL], 3, 0.2, threading.Event())  # answered: returns at once
