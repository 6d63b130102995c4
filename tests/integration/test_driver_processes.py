"""The driver as a real process against sim_bridge: it holds the arm, follows a trajectory, holds when
the trajectory publisher dies mid-stroke, and faults (no torque after it) when sim_bridge dies."""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh

from interfaces import keys
from services.arm_model import load_arm_model

from .bus_harness import Processes, free_port, session, wait_alive, write_config

CONFIG = """
[sim_bridge]
mode = "realtime"
render = false

[wam_driver]
backend = "sim"
state_timeout_ns = 15_000_000
"""


class Recorder:
    def __init__(self, s: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.states, self.statuses, self.torques, self.arm = [], [], [], []
        for key, sink in ((keys.WAM_STATE, self.states), (keys.WAM_STATUS, self.statuses),
                          (keys.SIM_WAM_TORQUE, self.torques), (keys.SIM_WAM_STATE, self.arm)):
            s.declare_subscriber(key, self._sink(sink))

    def _sink(self, sink: list):
        def on(sample):
            msg = keys.decode(str(sample.key_expr), sample.payload.to_bytes())
            with self.lock:
                sink.append((time.monotonic(), msg))
        return on


def start_stack(tmp_path, port):
    cfg = write_config(tmp_path, port, CONFIG)
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session(port)
    wait_alive(s, "router")
    rec = Recorder(s)
    procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
    wait_alive(s, "sim_bridge")
    procs.start("wam_driver", "services.wam_driver", "--config", str(cfg))
    wait_alive(s, "wam_driver")
    return procs, s, rec


def test_driver_holds_then_follows_a_stroke_and_holds_when_the_planner_dies(tmp_path):
    port = free_port()
    procs, s, rec = start_stack(tmp_path, port)
    arm = load_arm_model()
    try:
        time.sleep(1.0)
        with rec.lock:
            assert rec.statuses and rec.statuses[-1][1].state == "holding"
        # a stand-in planner process publishes one stroke and is killed in the middle of it
        planner = procs.start("fake_planner", "tests.integration.publish_once", str(port))
        deadline = time.monotonic() + 20
        while "published" not in procs.log("fake_planner") and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3 + 0.8)  # into the stroke
        planner.kill()
        planner.wait()
        time.sleep(2.0)  # the stroke runs out; the driver must hold
        with rec.lock:
            states = [m for _, m in rec.statuses]
            q = np.array([m.q for _, m in rec.states])
            err = np.array([m.tracking_error for _, m in rec.states])
        assert "active" in [m.state for m in states]
        assert states[-1].state == "holding"
        assert np.all(q >= arm.q_min) and np.all(q <= arm.q_max)
        assert np.abs(err).max() < 0.05
    finally:
        s.close()
        procs.stop_all()


def test_sim_bridge_killed_gives_a_fault_within_20_ms_and_no_torque_after(tmp_path):
    procs, s, rec = start_stack(tmp_path, free_port())
    try:
        time.sleep(1.0)
        procs.procs["sim_bridge"].kill()  # the process this test started
        procs.procs["sim_bridge"].wait()
        time.sleep(1.0)
        with rec.lock:
            last_arm, last_state = rec.arm[-1]
            faults = [(t, m) for t, m in rec.statuses if m.state == "fault" and t > last_arm]
            torques = list(rec.torques)
        assert faults, "no fault status"
        assert faults[0][0] - last_arm < 0.020 + 0.005  # 20 ms, plus the status's own transport
        # The answer to the last state may still be in flight at the kill; nothing after it is sent:
        assert all(m.seq <= last_state.seq for _, m in torques)
        assert [t for t, _ in torques if t > faults[0][0] + 0.005] == []
        assert "state" in faults[0][1].reason.lower()
    finally:
        s.close()
        procs.stop_all()
