"""Simulated WAM pucks over an ideal arm, on python-can's virtual bus in one process (tests of the barrett
backend and its conformance).

The arm is the fake backend's physics (Pinocchio ABA, the driver's own model); the pucks are sim_bridge's
(sim_bridge/pucks.py), served in a thread on a private virtual channel; the backend under test talks to them
over a second bus on that channel, exactly as it talks to SocketCAN. `advance()` lets one control period pass
with the torque the pucks apply (the arm's brakes hold it when they idle) and hands the pucks the new tick.
"""

from __future__ import annotations

import itertools
import threading
import time

import can
import numpy as np

from interfaces.messages import ArmState, JointTorque
from services.arm_model import ArmModel, load_arm_model
from services.wam_driver.backends.barrett import BarrettBackend
from services.wam_driver.backends.fake import FakeBackend
from services.wam_driver.config import BarrettConfig, DriverConfig
from sim_bridge.pucks import PuckBus, PuckServer

_channels = itertools.count()
ARM = load_arm_model()



def drive_arm(arm: FakeBackend, tau: np.ndarray | None) -> None:
    """Give the fake arm the pucks' joint torque [N m], or hold it where it is when they give none (idle
    motors: the arm on its brakes)."""
    if tau is None:
        if arm.state == "active":
            arm.deactivate()
        arm.set_state(arm.read().q, np.zeros(7))
    else:
        if arm.state == "open":
            arm.activate()
        arm.write(tau)

class PuckRig:
    """Pucks + arm + a host bus for the backend; close() when done."""

    def __init__(self, lockstep: bool = False, arm: ArmModel = ARM, asleep: bool = True,
                 auto_activate: bool = True) -> None:
        self.channel = f"barrett-rig-{next(_channels)}-{id(self)}"
        self.arm = FakeBackend(DriverConfig(), arm=arm)
        self.arm.open()
        self.pucks = PuckBus(asleep=asleep, auto_activate=auto_activate)
        self.answers: list[JointTorque] = []
        self.lockstep = lockstep
        self.server = PuckServer(self.pucks, self.answers.append, lockstep)
        self.puck_bus = can.Bus(interface="virtual", channel=self.channel)
        self.host_bus = can.Bus(interface="virtual", channel=self.channel)
        self.seq = 0
        self._thread = threading.Thread(target=self.server.serve, args=(self.puck_bus,), daemon=True)
        self._thread.start()
        assert self.server.connected.wait(5.0), "the puck thread did not start"
        self.publish()

    def publish(self) -> None:
        """Hand the pucks the arm's state as control tick `seq`."""
        r = self.arm.read()
        self.server.tick(ArmState(stamp_ns=r.stamp_ns, seq=self.seq, q=r.q, qd=r.qd, tau_applied=np.zeros(7)))

    def step(self) -> None:
        """One control period of the arm under the pucks' torque (braked when they idle), then the next tick.
        Lockstep: under the answer to this tick, waited for (as sim_bridge waits), so runs repeat exactly."""
        tau = self.pucks.joint_torque()
        if self.lockstep:
            deadline = time.monotonic() + 5.0
            while not any(a.seq == self.seq for a in self.answers):
                assert time.monotonic() < deadline, f"no answer to tick {self.seq}"
                time.sleep(0.0005)
            answer = next(a for a in self.answers if a.seq == self.seq)
            tau = None if answer.brake else np.asarray(answer.tau)
        drive_arm(self.arm, tau)
        self.arm.advance()
        self.seq += 1
        self.publish()

    def backend(self, lockstep: bool = False, service=None, **barrett) -> BarrettBackend:
        barrett.setdefault("reply_timeout_ms", 500.0)  # generous: the test machine is shared
        config = DriverConfig(backend="barrett", barrett=BarrettConfig(
            interface="virtual", channel=self.channel, wake_wait_s=0.0, **barrett))
        return BarrettBackend(config, bus=self.host_bus, lockstep=lockstep, service=service)

    def close(self) -> None:
        self.server.stop()
        self._thread.join(2.0)
        self.puck_bus.shutdown()
        self.host_bus.shutdown()


def advance(rig: PuckRig, backend: BarrettBackend) -> None:
    """The conformance suite's control period: the arm steps, the backend reads the new tick."""
    rig.step()
    assert backend.wait_for_state(2.0), "no positions from the simulated pucks within 2 s"
