"""`barrett`: the real 7-DoF WAM over its CAN bus, speaking the pucks' protocol (interfaces/barrett_can.py).

The WAM is a CAN bus (1 Mbit/s) of seven motor pucks and a safety module. This backend is the host, as
libbarrett's LowLevelWam is, written in Python on python-can:

- `open()`: opens the bus (`[wam_driver.barrett]`: SocketCAN `can0` by default; `unix` for the simulated pucks
  of sim_bridge on a private socket; `virtual` in one process), finds pucks 1..7 and the safety module, wakes
  the sleeping ones, checks their role and firmware, reads CTS and IPNM (the transmission's puck units),
  checks that the WAM is zeroed, sets the safety module's velocity limit if configured, idles the motors,
  and (realtime) reads the first positions.
- `activate()`: needs the safety module ACTIVE (Shift-activate on the pendant), puts every puck in torque
  mode and checks that each one is.
- every control tick, `wait_for_state()` asks the WAM group for its motor positions, converts them to
  joint angles (m2jp, counts per revolution), differentiates them for the velocities (libbarrett's 180 rad/s
  low-pass, wam7w.conf) and asks the safety module for its mode; `write(tau)` sends the joint torques as
  motor currents (IPNM m2jp^T tau, saturated and floored) in the two packed torque groups and returns the
  torque those currents make; `brake()` idles the motors.
- faults: a puck that does not answer, a puck not in torque mode, the safety module leaving ACTIVE
  (E-stop, or idled on a velocity or torque fault: the pendant's PEN says which) raise BarrettFaultError
  with the reason, after idling the motors; the driver then stops commanding (docs/hardware.md).

Lockstep (only against the simulated pucks): the pucks answer the n-th position request with control tick n
of the simulated world, and the backend takes the tick's time and the trajectory it must hold from tick n's
LockstepTick over the bus, as the sim backend does; so a seed gives the same run bit for bit. Realtime stamps
are the wall clock at the request, as the lab's cameras use.
"""

from __future__ import annotations

import contextlib
import ctypes.util  # noqa: F401 -- kept: older tests patch it
import importlib.util
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from interfaces import barrett_can as bc
from interfaces.messages import CONTROL_PERIOD_NS, N_JOINTS
from services.wam_driver.backends.base import Backend, BackendError, BackendUnavailableError

if TYPE_CHECKING:
    from interfaces.messages import LockstepTick
    from runtime.service import Service
    from services.wam_driver.config import DriverConfig


class BarrettFaultError(BackendError):
    """The arm left torque control: a puck stopped answering, E-stop, a safety fault. `kind` says which."""

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(f"barrett fault ({kind}): {reason}")
        self.kind = kind
        self.reason = reason


class BarrettBackend(Backend):
    """The WAM's pucks on a CAN bus; see the module docstring."""

    name = "barrett"
    needs_bus = True  # lockstep against simulated pucks takes each tick's time and barrier from the bus

    def __init__(self, config: DriverConfig, *, service: Service | None = None, lockstep: bool = False,
                 bus: Any = None, can_interface: str | None = None, clock: Callable[[], int] = time.time_ns) -> None:
        """bus: an open python-can bus to use instead of opening one (tests); can_interface: old name of
        `[wam_driver.barrett] channel`; clock: realtime stamps [ns] (the wall clock; a simulation's own clock
        when one process steps both, as `tt wam-check --simulated` does)."""
        super().__init__()
        if config.control_period_ns != CONTROL_PERIOD_NS:
            raise ValueError(f"barrett backend: the WAM's pucks run at 500 Hz; control_period_ns must be "
                             f"{CONTROL_PERIOD_NS}, got {config.control_period_ns}")
        self.config = config.barrett
        self.channel = can_interface or self.config.channel
        self._service = service
        self._lockstep = bool(lockstep)
        if self._lockstep and service is None:
            raise ValueError("barrett backend: lockstep needs the node's bus service (its ticks come over the bus)")
        self._given_bus = bus
        self._clock = clock
        self._bus: Any = None
        self.transmission: bc.Transmission | None = None
        self._cond = threading.Condition()
        self._ticks: dict[int, tuple[int, int | None]] = {}  # lockstep: tick seq -> (stamp_ns, trajectory seq)
        self._requests = 0  # position requests sent (lockstep: the next one is answered with tick `_requests`)
        self._pending = False  # a position request is out and not fully answered
        self._tick_pending = False  # lockstep: positions are in, their LockstepTick is not yet
        self._reading: tuple[int, np.ndarray, np.ndarray] | None = None
        self._counts: dict[int, int] = {}  # the pending request's replies: puck id -> motor position [counts]
        self._pending_q = np.zeros(N_JOINTS)  # lockstep: joint angles [rad] waiting for their tick's stamp
        self._request_wall_ns = 0
        self._barrier: int | None = None
        self._braked = True  # the motors idle (after open, and after brake())
        self.fault: BarrettFaultError | None = None
        self.counters = {"position_requests": 0, "torque_packets": 0, "saturated_currents": 0, "faults": 0}

    # ---- what this machine has ------------------------------------------------------------------------------------
    def missing(self) -> list[str]:
        """What this machine lacks for talking to the WAM (empty when everything is there)."""
        missing = []
        if importlib.util.find_spec("can") is None:
            missing.append("the python-can package (not installed; the pucks' protocol is spoken directly, "
                           "libbarrett is not needed)")
        if self._given_bus is None and self.config.interface == "socketcan" and not Path(
                "/sys/class/net", self.channel).exists():
            missing.append(f"the WAM's CAN interface {self.channel!r} (no SocketCAN device /sys/class/net/"
                           f"{self.channel}; `ip link set {self.channel} up type can bitrate 1000000`, or set "
                           "[wam_driver.barrett] channel)")
        return missing

    # ---- lifecycle -------------------------------------------------------------------------------------------
    def _open(self) -> None:
        missing = self.missing()
        if missing:
            raise BackendUnavailableError("barrett backend cannot open: missing " + "; ".join(missing)
                                          + ". It then drives the pucks in torque mode at 500 Hz (docs/hardware.md).")
        self._bus = self._given_bus if self._given_bus is not None else self._open_bus()
        try:
            if self._lockstep:
                from interfaces import keys

                self._service.subscribe(keys.SIM_LOCKSTEP_TICK, self._on_tick)
            self._discover()
            if not self._lockstep:
                self._request_positions()
                if not self._collect_positions(self.config.reply_timeout_ms / 1e3):
                    raise BackendUnavailableError("barrett backend: the pucks did not send their positions")
        except BaseException:
            self._close()
            raise

    def _open_bus(self) -> Any:
        import can

        try:
            if self.config.interface == "unix":
                from runtime.can_unix import UnixCanBus

                return UnixCanBus(channel=self.channel)
            return can.Bus(interface=self.config.interface, channel=self.channel)
        except (OSError, can.CanError, ValueError) as exc:
            raise BackendUnavailableError(f"barrett backend: cannot open CAN {self.config.interface} "
                                          f"{self.channel!r}: {exc}") from None

    def _discover(self) -> None:
        """Find, wake and identify the pucks; build the transmission from their CTS and IPNM."""
        stat_id = bc.property_id("monitor", "STAT")
        asleep = []
        for puck in (*bc.WAM_PUCK_IDS, bc.SAFETY_MODULE_ID):
            stat = self._get(puck, stat_id, "monitor", attempts=3)
            if stat is None:
                what = "the safety module" if puck == bc.SAFETY_MODULE_ID else f"puck {puck}"
                raise BackendUnavailableError(f"barrett backend: no answer from {what} (CAN id {puck}) on "
                                              f"{self.config.interface} {self.channel!r}: is the WAM powered?")
            if stat == bc.STATUS_RESET:
                asleep.append(puck)
        for puck in asleep:  # wake them one by one, as libbarrett does (puck-inl.h:54-70)
            self._set(puck, stat_id, bc.STATUS_READY)
            time.sleep(0.002)
        if asleep:
            time.sleep(self.config.wake_wait_s)
            for puck in asleep:
                if self._get(puck, stat_id, "monitor", attempts=3) != bc.STATUS_READY:
                    raise BackendUnavailableError(f"barrett backend: puck {puck} did not wake up")
        cts, ipnm = [], []
        for puck in bc.WAM_PUCK_IDS:
            role, vers = self._get_checked(puck, "motor", "ROLE"), self._get_checked(puck, "motor", "VERS")
            if role & bc.ROLE_MASK != bc.ROLE_TATER:
                raise BackendUnavailableError(f"barrett backend: puck {puck} has ROLE {role}, not a WAM motor puck")
            reason = bc.check_firmware("motor", vers, puck)
            if reason:
                raise BackendUnavailableError(f"barrett backend: {reason}")
            cts.append(self._get_checked(puck, "motor", "CTS"))
            ipnm.append(self._get_checked(puck, "motor", "IPNM"))
        self.transmission = bc.Transmission(bc.WAM7_J2MP, tuple(cts), tuple(ipnm))
        sm = bc.SAFETY_MODULE_ID
        vers = self._get_checked(sm, "safety", "VERS")
        reason = bc.check_firmware("safety", vers, sm)
        if reason:
            raise BackendUnavailableError(f"barrett backend: {reason}")
        if self.config.require_zeroed and self._get_checked(sm, "safety", "ZERO") != 1:
            raise BackendUnavailableError("barrett backend: the WAM is not zeroed (the safety module's ZERO is 0): "
                                          "zero it with libbarrett's tools first (docs/hardware.md)")
        if self.config.velocity_limit_m_s > 0:  # fault and warning limits, as libbarrett sets them
            limit = self.config.velocity_limit_m_s
            self._set(sm, bc.property_id("safety", "VL2"), int(limit * bc.VELOCITY_LIMIT_SCALE))
            self._set(sm, bc.property_id("safety", "VL1"), int(0.9 * limit * bc.VELOCITY_LIMIT_SCALE))
        self._set(bc.BGRP_WAM, bc.property_id("motor", "MODE"), bc.MODE_IDLE)
        self._braked = True

    def _activate(self) -> None:
        deadline = time.monotonic() + self.config.activate_wait_s
        while (mode := self._safety_mode()) != bc.SAFETY_ACTIVE:
            if time.monotonic() >= deadline:
                raise BackendUnavailableError(f"barrett backend: the safety module is in "
                                              f"{bc.SAFETY_MODE_NAMES.get(mode, mode)}: press Shift-activate on the "
                                              "pendant (a fault shows on it)")
            time.sleep(0.05)
        self._torque_mode()

    def _deactivate(self) -> None:
        self._idle_motors()

    def _close(self) -> None:
        if self._bus is not None:
            with contextlib.suppress(Exception):  # closing must not fail on a dead bus
                self._idle_motors()
            if self._given_bus is None:
                self._bus.shutdown()
        self._bus = None

    # ---- the control tick ----------------------------------------------------------------------------------------
    def wait_for_state(self, timeout_s: float) -> bool:
        """Ask for and collect the next positions; False if none came within timeout_s (lockstep: the world is
        slow; the request stays out). Raises BarrettFaultError on a missing puck or a safety fault."""
        self._require("wait_for_state", "open", "active")
        if self.fault is not None:
            raise self.fault
        if not self._pending and not self._tick_pending:
            self._request_positions()
        if self._pending:
            first = timeout_s if self._lockstep else min(timeout_s, self.config.reply_timeout_ms / 1e3)
            if not self._collect_positions(first):
                return False
            self._tick_pending = self._lockstep
        if self._tick_pending:  # lockstep: the positions' time and barrier come with their tick
            if self._wait_for_tick(self._requests - 1, timeout_s) is None:
                return False  # asked again, it waits for the same tick (no new request)
            self._tick_pending = False
        if self.state == "active":
            self._check_safety()
        return True

    def _read(self) -> tuple[int, np.ndarray, np.ndarray]:
        assert self._reading is not None  # open() (realtime) or wait_for_state() collected positions
        return self._reading

    def command_barrier(self) -> int | None:
        if not self._lockstep:
            return None
        return -1 if self._barrier is None else self._barrier

    def _write(self, tau: np.ndarray) -> np.ndarray:
        assert self.transmission is not None
        if self._braked:
            self._torque_mode()
        currents = self.transmission.tau_to_currents(tau)
        raw = self.transmission.m2jp.T @ tau * np.asarray(self.transmission.ipnm, dtype=float)
        self.counters["saturated_currents"] += int(np.count_nonzero(np.abs(raw) > bc.MAX_PUCK_TORQUE))
        torque_id = bc.property_id("motor", "T")
        for group, ids in bc.TORQUE_GROUPS:
            self._send(group, bc.pack_torques(torque_id, [int(currents[i - 1]) for i in ids]))
            self.counters["torque_packets"] += 1
        return self.transmission.currents_to_tau(currents)

    def _brake(self) -> None:
        if not self._braked:
            self._idle_motors()

    # ---- positions ---------------------------------------------------------------------------------------------
    def _request_positions(self) -> None:
        self._drain()
        self._send(bc.BGRP_WAM, bc.get_request(bc.property_id("motor", "P")))
        self._request_wall_ns = self._clock()
        self._requests += 1
        self._pending = True
        self._counts = {}
        self.counters["position_requests"] += 1

    def _collect_positions(self, first_timeout_s: float) -> bool:
        """Collect the pending request's 7 replies. False if none came in first_timeout_s; a fault if only
        some came (the others then had `reply_timeout_ms` to follow)."""
        grace_s = self.config.reply_timeout_ms / 1e3
        deadline = time.monotonic() + first_timeout_s
        want = set(bc.WAM_PUCK_IDS)
        while set(self._counts) != want:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                if not self._counts:
                    if self._lockstep:
                        return False
                    self._raise_fault("no_answer", f"no puck answered the position request within "
                                                   f"{first_timeout_s * 1e3:g} ms")
                silent = sorted(want - set(self._counts))
                self._raise_fault("no_answer", f"puck{'s' if len(silent) > 1 else ''} "
                                               f"{', '.join(map(str, silent))} did not answer the position request "
                                               f"(tick {self._requests - 1}) within {grace_s * 1e3:g} ms of the others")
            msg = self._bus.recv(remaining)
            if msg is None:
                continue
            sender, to = bc.decode_id(msg.arbitration_id)
            if to == bc.FGRP_MOTOR_POSITION and sender in want:
                counts = bc.parse_position(bytes(msg.data))
                if counts is not None:
                    if not self._counts:
                        deadline = time.monotonic() + grace_s
                    self._counts[sender] = counts
        self._pending = False
        counts = np.array([self._counts[i] for i in bc.WAM_PUCK_IDS], dtype=np.int64)
        assert self.transmission is not None
        q = self.transmission.counts_to_q(counts)
        if self._lockstep:
            self._pending_q = q  # its stamp comes with the tick, in wait_for_state
            return True
        self._update(self._request_wall_ns, q)
        return True

    def _update(self, stamp_ns: int, q: np.ndarray) -> None:
        """New joint angles q [rad] at stamp_ns: the velocity by difference, low-passed at velocity_cutoff_rad_s."""
        previous = self._reading
        if previous is None or stamp_ns <= previous[0]:
            qd = np.zeros(N_JOINTS) if previous is None else previous[2]
        else:
            dt = (stamp_ns - previous[0]) / 1e9
            raw = (q - previous[1]) / dt
            cutoff = self.config.velocity_cutoff_rad_s
            alpha = 1.0 if cutoff <= 0 else dt * cutoff / (1.0 + dt * cutoff)
            qd = previous[2] + alpha * (raw - previous[2])
        self._reading = (int(stamp_ns), q, qd)

    # ---- lockstep ticks -----------------------------------------------------------------------------------------
    def _on_tick(self, _key: str, msg: LockstepTick) -> None:
        with self._cond:
            self._ticks[msg.seq] = (msg.stamp_ns, msg.trajectory_seq)
            self._cond.notify_all()

    def _wait_for_tick(self, seq: int, timeout_s: float) -> tuple[int, int | None] | None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while seq not in self._ticks:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(min(remaining, 0.1))
            stamp_ns, barrier = self._ticks.pop(seq)
            for old in [k for k in self._ticks if k < seq]:
                del self._ticks[old]
        self._barrier = barrier
        self._update(stamp_ns, self._pending_q)
        return stamp_ns, barrier

    # ---- the safety module and modes -------------------------------------------------------------------------
    def _safety_mode(self) -> int:
        mode = self._get(bc.SAFETY_MODULE_ID, bc.property_id("safety", "MODE"), "safety")
        if mode is None:
            self._raise_fault("no_answer", "the safety module did not answer")
        return mode

    def _check_safety(self) -> None:
        mode = self._safety_mode()
        if mode == bc.SAFETY_ACTIVE:
            return
        if mode == bc.SAFETY_ESTOP:
            self._raise_fault("estop", "E-stop: the safety module cut the motors")
        pen = self._get(bc.SAFETY_MODULE_ID, bc.property_id("safety", "PEN"), "safety")
        faults = bc.pen_faults(pen) if pen is not None else []
        what = f"{' and '.join(faults)} fault" if faults else "idled"
        kind = faults[0] if faults else "idle"
        self._raise_fault(kind, f"the safety module left Shift-activate ({what}; the pendant shows it)")

    def _torque_mode(self) -> None:
        mode_id = bc.property_id("motor", "MODE")
        self._set(bc.BGRP_WAM, mode_id, bc.MODE_TORQUE)
        for puck in bc.WAM_PUCK_IDS:
            mode = self._get(puck, mode_id, "motor")
            if mode != bc.MODE_TORQUE:
                self._raise_fault("mode", f"puck {puck} is in MODE {mode}, not torque ({bc.MODE_TORQUE}) after "
                                          "the switch to torque mode")
        self._braked = False

    def _idle_motors(self) -> None:
        self._set(bc.BGRP_WAM, bc.property_id("motor", "MODE"), bc.MODE_IDLE)
        self._braked = True

    def _raise_fault(self, kind: str, reason: str) -> None:
        self.fault = BarrettFaultError(kind, reason)
        self.counters["faults"] += 1
        with contextlib.suppress(Exception):  # the fault is what matters
            self._idle_motors()
        if self._service is not None:
            self._service.count(f"barrett_fault_{kind}")
            self._service.log.error(str(self.fault))
        raise self.fault

    # ---- frames ------------------------------------------------------------------------------------------------
    def _send(self, to: int, data: bytes) -> None:
        import can

        try:
            self._bus.send(can.Message(arbitration_id=bc.host_to(to), data=data, is_extended_id=False))
        except can.CanError as exc:
            raise BarrettFaultError("bus", f"CAN send failed: {exc}") from None

    def _drain(self) -> None:
        """Drop frames that came after their request's time (late replies of an earlier tick)."""
        while self._bus.recv(0) is not None:
            pass

    def _get(self, puck: int, prop_id: int, kind: str, timeout_s: float | None = None, attempts: int = 1) -> int | None:
        """One property of one puck, or None if it does not answer in time (asked `attempts` times)."""
        limit = max(self.config.reply_timeout_ms / 1e3, 0.05) if timeout_s is None else timeout_s
        for _ in range(attempts):
            self._drain()
            self._send(puck, bc.get_request(prop_id))
            deadline = time.monotonic() + limit
            while (remaining := deadline - time.monotonic()) > 0:
                msg = self._bus.recv(remaining)
                if msg is None:
                    continue
                sender, to = bc.decode_id(msg.arbitration_id)
                if sender == puck and to == bc.FGRP_OTHER:
                    parsed = bc.parse_set(bytes(msg.data))
                    if parsed is not None and parsed[0] == prop_id:
                        return parsed[1]
        return None

    def _get_checked(self, puck: int, kind: str, name: str) -> int:
        value = self._get(puck, bc.property_id(kind, name), kind, attempts=3)
        if value is None:
            raise BackendUnavailableError(f"barrett backend: puck {puck} did not answer {name}")
        return value

    def _set(self, to: int, prop_id: int, value: int) -> None:
        self._send(to, bc.set_request(prop_id, value))


def tau_resolution(transmission: bc.Transmission) -> np.ndarray:
    """The joint torque [N m] of one puck current unit on each joint's own motor(s): how finely write() sends."""
    return np.abs(transmission.j2mp.T) @ (1.0 / np.asarray(transmission.ipnm, dtype=float))


