"""The wam_driver process: the driver core between the planner's trajectories and an arm backend.

Loop: wait for the arm's next state (the backend is clocked by the arm), take in the trajectories that
arrived, tick the core, write its torque, publish WamState every tick and WamStatus at 10 Hz and on every
change. If no state comes for `state_timeout_ns` of wall time (realtime), the core is ticked at the
extrapolated time, its state watchdog trips, and no torque is sent; when states come back (a stall, not a
dead simulator) the core is reset and holds where the arm is. Other faults latch until a restart. When the
backend names a trajectory that must be in force before a state is answered (`Backend.command_barrier`: a
lockstep simulation does, a real arm never), the loop waits for it and takes in no later one yet.
"""

from __future__ import annotations

import threading
import time
from collections import deque

from interfaces import keys
from interfaces.messages import JointTrajectory
from runtime.deployment import build
from runtime.service import Service, run_node
from services.wam_driver.backends import BackendError, create_backend
from services.wam_driver.config import DriverConfig
from services.wam_driver.core import DriverCore

STATUS_PERIOD_TICKS = 50  # 10 Hz at 500 Hz


class DriverNode:
    def __init__(self, config: DriverConfig, service: Service, lockstep: bool) -> None:
        self.config = config
        self.service = service
        self.lockstep = lockstep
        self.core = DriverCore(config)
        self.backend = create_backend(config, service=service, lockstep=lockstep)
        self._trajectories: deque[JointTrajectory] = deque()  # received, not yet taken in (seq order)
        self._received_seq = -1
        self._received = threading.Condition()
        self._pub_state = service.publisher(keys.WAM_STATE)
        self._pub_status = service.publisher(keys.WAM_STATUS, block=True)
        service.subscribe(keys.PLANNER_TRAJECTORY, self._on_trajectory)

    def _on_trajectory(self, _key: str, msg: JointTrajectory) -> None:
        with self._received:
            self._trajectories.append(msg)
            self._received_seq = max(self._received_seq, msg.seq)
            self._received.notify_all()

    def _take_trajectories(self, up_to_seq: int | None) -> list[JointTrajectory]:
        """The trajectories received and not yet taken in; with a barrier, only those up to its seq: a
        trajectory the planner made from a frame set that is not due yet waits for the tick that names it,
        exactly as the in-process harness hands it over (runtime/lockstep.py)."""
        with self._received:
            taken = []
            while self._trajectories and (up_to_seq is None or self._trajectories[0].seq <= up_to_seq):
                taken.append(self._trajectories.popleft())
            return taken

    def _wait_for_trajectory(self, seq: int, timeout_s: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._received:
            while self._received_seq < seq:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.service.stopping.is_set():
                    return False
                self._received.wait(min(remaining, 0.1))
        return True

    def run(self) -> None:
        backend, core, service = self.backend, self.core, self.service
        backend.open()
        backend.activate()
        service.ready(backend=backend.name, mode="lockstep" if self.lockstep else "realtime")
        timeout_s = 5.0 if self.lockstep else self.config.state_timeout_ns / 1e9
        last_stamp, last_wall, ticks, last_state = None, time.monotonic_ns(), 0, ""
        try:
            while not service.stopping.is_set():
                fresh = backend.wait_for_state(timeout_s)
                barrier: int | None = None
                if fresh:
                    if core.fault_kind == "fault_state_timeout":
                        # the arm's state stream stalled and came back: re-arm and hold where the arm is
                        core.reset()
                        service.count("stale_state_recoveries")
                        service.warning("arm state is back after a stall: holding")
                    reading = backend.read()
                    last_stamp, last_wall = reading.stamp_ns, time.monotonic_ns()
                    core.on_state(reading.stamp_ns, reading.q, reading.qd)
                    now_ns = reading.stamp_ns
                    barrier = backend.command_barrier()
                    if barrier is not None and not self._wait_for_trajectory(barrier):
                        service.warning("lockstep: trajectory never arrived", seq=barrier)
                elif last_stamp is None or self.lockstep:
                    continue  # nothing to answer
                else:  # realtime and the arm went silent: let the state watchdog judge at the wall-clock time
                    now_ns = last_stamp + time.monotonic_ns() - last_wall
                for msg in self._take_trajectories(barrier):
                    verdict = core.on_trajectory(msg, now_ns)
                    if not verdict.accepted:
                        service.warning("trajectory refused", seq=msg.seq, reason=verdict.reason)
                command = core.tick(now_ns)
                sent = None
                if fresh:
                    if command.tau is not None:
                        sent = backend.write(command.tau)
                    else:
                        backend.brake()  # answer the tick: nothing to command, the arm holds on its brakes
                state_msg = command.wam_state(sent)
                if state_msg is not None:
                    self._pub_state.put(state_msg)
                ticks += 1
                if command.state != last_state or ticks % STATUS_PERIOD_TICKS == 0:
                    if command.state != last_state:
                        service.info("state", state=command.state, reason=command.reason)
                    self._pub_status.put(command.wam_status())
                    last_state = command.state
        finally:
            backend.close()


def main(argv: list[str] | None = None) -> int:
    return run_node("services.wam_driver", __doc__, argv,
                    lambda doc: build(doc, "wam_driver", DriverConfig.from_toml), DriverNode, errors=(BackendError,))
