"""sim_bridge as a real process in lockstep, with this test acting as the driver over Zenoh."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from interfaces import keys
from interfaces.codec import encode
from interfaces.messages import JointTorque

from .bus_harness import Processes, free_port, session, wait_alive, write_config

SIM_SECONDS = 2.0


def run_lockstep(tmp_path, seed: int) -> dict:
    port = free_port()
    cfg = write_config(tmp_path, port, f"""
[sim_bridge]
mode = "lockstep"
seed = {seed}
camera_width = 160
camera_height = 120
serve_period_s = 1.0
first_serve_s = 0.2
duration_s = {SIM_SECONDS}
wait_for = ["wam_driver"]
""")
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session(port, "wam_driver")  # this test plays the driver: its identity on a secured bus
    watcher = session(port)  # and watches the rest as the operator's tools do
    got = {"states": [], "frames": [], "truth": [], "batches": []}
    lock = threading.Lock()
    pub = s.declare_publisher(keys.SIM_WAM_TORQUE)

    def on_state(sample):
        msg = keys.decode(str(sample.key_expr), sample.payload.to_bytes())
        with lock:
            got["states"].append((msg.seq, msg.stamp_ns))
        # the driver's answer: gravity is not compensated here, a plain damping torque is enough
        pub.put(encode(JointTorque(stamp_ns=msg.stamp_ns, seq=msg.seq, tau=-0.5 * np.asarray(msg.qd),
                                       brake=False)))

    def on_frame(sample):
        msg = keys.decode(str(sample.key_expr), sample.payload.to_bytes())
        with lock:
            got["frames"].append((msg.camera, msg.seq, msg.stamp_ns))

    def on_truth(sample):
        msg = keys.decode(str(sample.key_expr), sample.payload.to_bytes())
        with lock:
            got["truth"].append((msg.stamp_ns, *msg.p_WB, *msg.v_WB))

    def on_batch(sample):
        msg = keys.decode(str(sample.key_expr), sample.payload.to_bytes())
        with lock:
            got["batches"].append(msg)

    token = s.liveliness().declare_token("tt/alive/wam_driver")  # this test plays the driver
    subs = [s.declare_subscriber(keys.SIM_LOCKSTEP_TICK, lambda _sample: None),  # a lockstep driver listens to it
            s.declare_subscriber(keys.SIM_WAM_STATE, on_state),
            watcher.declare_subscriber(keys.SIM_CAMERA_FRAME, on_frame),
            watcher.declare_subscriber(keys.SIM_BALL_TRUTH, on_truth),
            watcher.declare_subscriber(keys.SIM_BALL_TRUTH_BATCH, on_batch)]
    try:
        wait_alive(s, "router")
        time.sleep(0.3)
        proc = procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
        rc = proc.wait(120)
        assert rc == 0, procs.log("sim_bridge")
        time.sleep(0.3)
    finally:
        for sub in subs:
            sub.undeclare()
        token.undeclare()
        s.close()
        watcher.close()
        procs.stop_all()
    return got


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return [run_lockstep(tmp_path_factory.mktemp(f"run{i}"), seed=5) for i in range(2)]


def test_every_tick_is_answered_and_state_comes_at_the_control_rate(runs):
    states = runs[0]["states"]
    n_ticks = int(SIM_SECONDS / 0.002)
    assert [seq for seq, _ in states] == list(range(n_ticks))
    assert [stamp for _, stamp in states] == [k * 2_000_000 for k in range(n_ticks)]


def test_frames_at_60_hz_of_sim_time(runs):
    frames = runs[0]["frames"]
    for camera in ("cam_left", "cam_right"):
        stamps = [t for c, _, t in frames if c == camera]
        assert len(stamps) == 121  # frames 0..120: the last is captured at t = 2 s, in the last step
        periods = np.diff(stamps) / 1e9
        assert np.all(np.abs(periods - 1 / 60) < 0.0006)


def test_two_lockstep_runs_with_the_same_seed_give_identical_ball_truth(runs):
    a, b = (np.array(r["truth"]) for r in runs)
    assert len(a) == int(SIM_SECONDS / 0.002)
    assert np.ptp(a[:, 2]) > 1.0  # a ball really flew
    np.testing.assert_array_equal(a, b)


def test_the_truth_batches_carry_every_ticks_ball_truth_bit_for_bit(runs):
    """tt/sim/ball/truth_batch (tt bench's listener): the same values as the per-tick tt/sim/ball/truth, every
    tick once and in order, ten ticks a message or fewer where a ball comes into play or goes."""
    batches = runs[0]["batches"]
    ticks = [(t.stamp_ns, *t.p_WB, *t.v_WB) for b in batches for t in b.ticks()]
    assert ticks == runs[0]["truth"]
    assert len(batches) < len(ticks) / 8  # mostly full batches
    assert any(b.in_play and b.count == 1 for b in batches)  # a serve's first tick goes out at once
    for b, after in zip(batches, [*batches[1:], None], strict=True):  # a short batch: a serve, a change, the end
        assert (b.count == 10 or (b.in_play and b.count == 1) or after is None
                or (after.ball_id, after.in_play) != (b.ball_id, b.in_play)), (b.stamp_ns, b.count)


def test_a_silent_driver_is_named_braked_for_and_waited_for_again_once_it_answers(tmp_path):
    """The driver (this test) answers ticks 0-99, is silent for ticks 100-299 while holding its token, then
    answers again: sim_bridge names it after answer_timeout_s, steps on with the arm on its brakes, reports it
    on tt/sim/status, and waits for it again from its first answer on."""
    port = free_port()
    cfg = write_config(tmp_path, port, """
[sim_bridge]
mode = "lockstep"
render = false
duration_s = 1.0
wait_for = ["wam_driver"]
answer_timeout_s = 1.0
""")
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session(port, "wam_driver")  # this test plays the driver: its identity on a secured bus
    watcher = session(port)
    states, statuses = [], []
    pub = s.declare_publisher(keys.SIM_WAM_TORQUE)

    def on_state(sample):
        msg = keys.decode(str(sample.key_expr), sample.payload.to_bytes())
        states.append((msg.seq, float(np.max(np.abs(msg.qd)))))
        if not 100 <= msg.seq < 300:
            pub.put(encode(JointTorque(stamp_ns=msg.stamp_ns, seq=msg.seq, tau=np.full(7, 0.5), brake=False)))

    token = s.liveliness().declare_token("tt/alive/wam_driver")
    subs = [s.declare_subscriber(keys.SIM_LOCKSTEP_TICK, lambda _sample: None),
            s.declare_subscriber(keys.SIM_WAM_STATE, on_state),
            watcher.declare_subscriber(keys.SIM_STATUS, lambda sample: statuses.append(
                keys.decode(str(sample.key_expr), sample.payload.to_bytes())))]
    try:
        wait_alive(s, "router")
        time.sleep(0.3)
        proc = procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
        rc = proc.wait(120)
        log = procs.log("sim_bridge")
        assert rc == 0, log  # it carried on to the end of its run instead of exiting
        time.sleep(0.3)
    finally:
        for sub in subs:
            sub.undeclare()
        token.undeclare()
        s.close()
        watcher.close()
        procs.stop_all()
    assert [seq for seq, _ in states] == list(range(500))  # every tick went out
    assert "wam_driver did not answer tick 100 within 1 s (alive)" in log
    assert "wam_driver answers again" in log
    named = [m for m in statuses if "wam_driver" in m.missing]
    assert named and "did not answer tick 100" in named[0].reason and named[0].counters["answer_timeouts"] == 1
    braked = [qd for seq, qd in states if 110 <= seq <= 300]
    assert max(braked) == 0.0  # on the brakes while nobody answered: no joint moves
    assert max(qd for seq, qd in states if seq > 320) > 0.05  # the driver's torques act again
    assert "wam_driver" not in statuses[-1].missing  # counted again at the end (vision, planner never came)
