"""Faults at the simulated pucks reach a real driver process through the barrett backend: the driver process
runs realtime against pucks served from this test over the private Unix socket (the arm: the fake backend's
physics, stepped here at 500 Hz of wall time). A puck that stops answering, a safety velocity fault and
E-stop each idle the arm and stop the driver with the reason in its log and on the bus (WamStatus): the
safety faults at once (the safety module idles the motors, the driver sees it at its next tick), a silent
puck after the reply timeout (500 ms here, where the pucks share this busy test process; 1.5 ms on the
WAM). The unit tests (tests/unit/test_barrett_backend.py) show each one seen in the first tick after it."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from interfaces import keys
from interfaces.messages import ArmState, WamStatus
from services.arm_model import load_arm_model
from services.wam_driver.backends.fake import FakeBackend
from services.wam_driver.config import DriverConfig
from sim_bridge.pucks import PuckBus, PuckServer, serve_unix
from tests.unit.barrett_rig import drive_arm

from .bus_harness import Processes, free_port, session_when_up, wait_alive, write_config

ARM = load_arm_model()


class _Arm:
    """The fake arm under the pucks' torque, stepped every 2 ms of wall time in a thread."""

    def __init__(self, server: PuckServer) -> None:
        self.server = server
        self.arm = FakeBackend(DriverConfig(), arm=ARM)
        self.arm.open()
        self.stop = threading.Event()
        self.seq = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        """Each step covers the wall time since the last, so the arm's time is the wall clock's (a stalled
        thread steps longer, never catches up with many quick steps)."""
        last_ns = time.monotonic_ns()
        while not self.stop.is_set():
            time.sleep(0.002)
            now_ns = time.monotonic_ns()
            dt_ns, last_ns = min(now_ns - last_ns, 20_000_000), now_ns
            drive_arm(self.arm, self.server.pucks.joint_torque())
            self.arm.advance(dt_ns)
            r = self.arm.read()
            self.server.tick(ArmState(stamp_ns=r.stamp_ns, seq=self.seq, q=r.q, qd=r.qd, tau_applied=np.zeros(7)))
            self.seq += 1


@pytest.fixture
def driver_on_pucks(tmp_path):
    pucks_dir = tmp_path / "pucks"
    server = PuckServer(PuckBus(), lambda _msg: None, lockstep=False)
    serve_unix(server, str(pucks_dir))
    arm = _Arm(server)
    port = free_port()
    # state_timeout: the driver waits this long for positions; the pucks share this busy test process
    cfg = write_config(tmp_path, port, f'[wam_driver]\nbackend = "barrett"\nrequired_peers = []\n'
                                       f'state_timeout_ns = 1_000_000_000\n'
                                       f'[wam_driver.barrett]\ninterface = "unix"\nchannel = "{pucks_dir}"\n'
                                       f'wake_wait_s = 0.0\nreply_timeout_ms = 500.0\n')
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    probe = None
    try:
        probe = session_when_up(port)
        procs.start("wam_driver", "services.wam_driver", "--config", str(cfg), "--run-mode", "realtime")
        wait_alive(probe, "wam_driver")
        deadline = time.monotonic() + 20
        while not all(p.mode == 2 for p in server.pucks.pucks.values()):  # torque mode: the driver is in control
            assert time.monotonic() < deadline, procs.log("wam_driver")[-2000:]
            time.sleep(0.01)
        time.sleep(0.3)  # holding
        statuses: list[WamStatus] = []
        probe.declare_subscriber(keys.WAM_STATUS, lambda sample: statuses.append(
            keys.decode(str(sample.key_expr), sample.payload.to_bytes())))
        yield server, procs, statuses
    finally:
        arm.stop.set()
        arm.thread.join(2.0)
        if probe is not None:
            probe.close()
        procs.stop_all()
        server.stop()
        server.listener.close()


@pytest.mark.parametrize("fault, kind, words", [
    (lambda p: p.silence(3), "no_answer", "puck 3 did not answer"),
    (lambda p: p.velocity_fault(3.0), "velocity", "velocity fault"),
    (PuckBus.estop, "estop", "E-stop"),
])
def test_a_fault_at_the_pucks_idles_the_arm_and_stops_the_driver(driver_on_pucks, fault, kind, words):
    server, procs, statuses = driver_on_pucks
    reached = [i for i in server.pucks.pucks if i != 3]
    t0 = time.monotonic()
    server.inject(fault)
    while not all(server.pucks.pucks[i].mode == 0 for i in reached):  # every puck it reaches is idle
        assert time.monotonic() - t0 < 1.0, "the arm was not idled within 1 s"
        time.sleep(0.0005)
    idle_ms = (time.monotonic() - t0) * 1e3
    proc = procs.procs["wam_driver"]
    proc.wait(10)
    log = procs.log("wam_driver")
    assert proc.returncode == 1, log[-2000:]
    assert f"barrett fault ({kind})" in log and words in log, log[-2000:]
    faults = [m for m in list(statuses) if m.state == "fault"]
    assert faults and "faulted" in faults[-1].reason and words in faults[-1].reason, \
        "the driver reports the fault's reason on the bus before it exits"
    # the driver asks every tick: it sees the fault in the first tick after it, plus the reply timeout
    # (500 ms here: the pucks share this busy process) for a silent puck; the safety module itself idles the
    # arm on E-stop and velocity faults
    assert idle_ms < 1000, idle_ms
    print(f"{kind}: arm idle {idle_ms:.1f} ms after the fault")
