"""The fault suite: the four services as real processes in lockstep, each killed with SIGKILL mid-stroke (after
the planner has sent a hitting trajectory, with the arm moving), then restarted by hand with the same command
line. From the bus only: the arm holds within 20 ms of sim time (the ArmStates that sim_bridge publishes: joint
velocities ~0), the others report the loss (SimStatus, WamStatus, PlannerStatus), and after the restart the
stack returns balls again.

The 20 ms are counted from the moment the killed process stopped answering, as lockstep can know it: the sim
time since which sim_bridge's SimStatus names it missing (its token went, seen at the tick sim_bridge was
preparing, or it left a request unanswered). The world may run up to a frame period plus the decision latency
past the kill's last arm state before a request goes unanswered, so the figure from that state is reported
too, not bounded. One stack serves every case, in the order planner, vision, driver, sim_bridge
(docs/architecture.md, "Faults")."""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import pytest

from interfaces import keys

from .bus_harness import REPO, Processes, free_port, session_when_up, wait_alive, write_config

#: The arm is held when no joint moves faster than this [rad/s] (on the brakes the velocities are 0; the
#: driver's active hold after a return leaves a little).
HELD_RAD_S = 0.05
#: ... and stays held this long of sim time [ns].
HELD_FOR_NS = 100_000_000
#: The bound of the issue: kill to held, in sim time [ns].
HOLD_WITHIN_NS = 20_000_000
#: A stroke: a hitting trajectory has been sent and some joint moves faster than this [rad/s].
STROKE_RAD_S = 0.3

#: sim_bridge.answer_timeout_s of the suite's stack [s] (wall): how long a silent participant is waited for.
ANSWER_TIMEOUT_S = 4.0

MODULES = {"sim_bridge": "sim_bridge", "wam_driver": "services.wam_driver", "vision": "services.vision",
           "planner": "services.planner"}


def deployment(tmp_path, port: int):
    """configs/sim.toml's world and services, on a private bus, in lockstep."""
    text = (REPO / "configs" / "sim.toml").read_text()
    tables = text[text.index("[sim_bridge]"):]
    tables = tables.replace('mode = "realtime"', 'mode = "lockstep"', 1)
    tables = tables.replace("[sim_bridge]\n", f"[sim_bridge]\nanswer_timeout_s = {ANSWER_TIMEOUT_S}\n", 1)
    tables = re.sub(r"serve_period_s = [0-9.]+", "serve_period_s = 1.5", tables, count=1)
    return write_config(tmp_path, port, tables)


@dataclass
class Bus:
    """What the test hears, with the wall time it heard it (time.monotonic)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    #: ArmState payloads, decoded only when asked: a slow subscriber would hold sim_bridge back (its lockstep
    #: traffic does not drop) and lag behind the sim time it measures
    states: list[bytes] = field(default_factory=list)
    statuses: dict[str, list[tuple[float, Any]]] = field(default_factory=lambda: {"sim": [], "wam": [], "planner": []})
    outcomes: list[tuple[float, Any]] = field(default_factory=list)
    hitting_at: float = 0.0  # wall time of the newest planner status in stage "hitting"

    def on(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if key == keys.SIM_WAM_STATE:
            payload = sample.payload.to_bytes()
            with self.lock:
                self.states.append(payload)
            return
        msg = keys.decode(key, sample.payload.to_bytes())
        now = time.monotonic()
        with self.lock:
            if key == keys.SIM_OUTCOME:
                self.outcomes.append((now, msg))
            elif key == keys.SIM_STATUS:
                self.statuses["sim"].append((now, msg))
            elif key == keys.WAM_STATUS:
                self.statuses["wam"].append((now, msg))
            elif key == keys.PLANNER_STATUS:
                self.statuses["planner"].append((now, msg))
                if msg.stage == "hitting" and msg.obs_seq is not None:
                    self.hitting_at = now

    @staticmethod
    def _state(payload: bytes) -> tuple[int, int, float]:
        """(epoch, stamp_ns, max |qd| [rad/s]) of an ArmState."""
        msg = keys.decode(keys.SIM_WAM_STATE, payload)
        return msg.epoch, msg.stamp_ns, float(max(abs(x) for x in msg.qd))

    def newest_state(self) -> tuple[int, int, float] | None:
        with self.lock:
            payload = self.states[-1] if self.states else None
        return None if payload is None else self._state(payload)

    def states_from(self, n: int) -> list[tuple[int, int, float]]:
        with self.lock:
            payloads = self.states[n:]
        return [self._state(p) for p in payloads]

    def returned_since(self, t: float) -> list[Any]:
        with self.lock:
            return [m for at, m in self.outcomes if at > t and m.outcome == "returned"]

    def served_since(self, t: float) -> list[Any]:
        with self.lock:
            return [m for at, m in self.outcomes if at > t and m.outcome != "bad_serve"]


def wait_until(what: str, ready, timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = ready()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"gave up after {timeout_s} s waiting for {what}")


@dataclass
class Stack:
    procs: Processes
    cfg: Any
    bus: Bus

    def start(self, name: str) -> None:
        log = self.procs.tmp_path / f"{name}.log"
        if name in self.procs.procs and log.exists():  # a restart: keep the dead process's log
            log.rename(log.with_suffix(f".{len(list(log.parent.glob(name + '.*.log')))}.log"))
        self.procs.start(name, MODULES[name], "--config", str(self.cfg))

    def kill(self, name: str) -> float:
        """SIGKILL `name` (a process this test started); the wall time just before."""
        proc = self.procs.procs[name]
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        return killed_at


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("faults")
    port = free_port()
    cfg = deployment(tmp_path, port)
    procs = Processes(tmp_path)
    bus = Bus()
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session_when_up(port)
    subs = [s.declare_subscriber(k, bus.on) for k in (keys.SIM_WAM_STATE, keys.SIM_OUTCOME, keys.SIM_STATUS,
                                                       keys.WAM_STATUS, keys.PLANNER_STATUS)]
    the_stack = Stack(procs, cfg, bus)
    try:
        wait_alive(s, "router")
        for name in ("sim_bridge", "wam_driver", "vision", "planner"):
            the_stack.start(name)
        for name in ("sim_bridge", "wam_driver", "vision", "planner"):
            wait_alive(s, name, timeout=120)
        yield the_stack
    finally:
        for sub in subs:
            sub.undeclare()
        s.close()
        procs.stop_all()


@dataclass
class Fault:
    """What one kill and restart showed."""

    killed: str
    kill_sim_ns: int
    first_state: int  # index in Bus.states of the newest state at the kill
    killed_at: float  # wall time (monotonic) of the kill
    held_after_ns: int | None = None  # sim time from the kill's newest arm state to the arm held [ns]
    missing_since_ns: int | None = None  # sim time since which sim_bridge names it missing [ns]
    held_after_missing_ns: int | None = None  # sim time from missing_since_ns to the arm held [ns]
    still_after_ns: int | None = None  # sim time from the kill's newest arm state to the first with qd == 0 [ns]
    reports: dict[str, str] = field(default_factory=dict)
    returned: int = 0
    served: int = 0


def kill_mid_stroke(stack: Stack, name: str) -> Fault:
    """Kill `name` once a hitting trajectory is out and the arm moves."""
    bus = stack.bus
    start = time.monotonic()
    wait_until("the stack returning a ball", lambda: bus.returned_since(0.0), 180)
    wait_until("a stroke", lambda: bus.hitting_at > start and (bus.newest_state() or (0, 0, 0.0))[2] > STROKE_RAD_S,
               120)
    with bus.lock:
        n = len(bus.states)
    epoch, t_kill, _ = bus.newest_state()
    killed_at = stack.kill(name)
    return Fault(name, t_kill, first_state=n - 1, killed_at=killed_at)


def held_at(bus: Bus, fault: Fault, epoch: int) -> int | None:
    """Sim time [ns] of the first state after the kill from which the arm stays held for HELD_FOR_NS, or None."""
    t_kill = fault.kill_sim_ns
    after = [(t, qd) for e, t, qd in bus.states_from(fault.first_state) if e == epoch and t >= t_kill]
    for i, (t, _) in enumerate(after):
        window = [qd for tt, qd in after[i:] if tt <= t + HELD_FOR_NS]
        if after[-1][0] >= t + HELD_FOR_NS and max(window) < HELD_RAD_S:
            return t
    return None


def still_at(bus: Bus, fault: Fault, epoch: int) -> int | None:
    """Sim time [ns] of the first state after the kill with every joint velocity exactly 0 (the brakes), or None."""
    return next((t for e, t, qd in bus.states_from(fault.first_state) if e == epoch and t >= fault.kill_sim_ns
                 and qd == 0.0), None)


def missing_since(bus: Bus, since: float, name: str, epoch: int) -> int | None:
    """The sim time [ns] since which the first SimStatus of `epoch` heard after wall time `since` names `name`
    missing, or None."""
    with bus.lock:
        for at, m in bus.statuses["sim"]:
            if at > since and m.epoch == epoch and name in m.missing:
                return m.missing[name]
    return None


def summary(fault: Fault) -> str:
    """One line per case, for the report (grep 'FAULT')."""
    def ms(ns: int | None) -> str:
        return "none" if ns is None else f"{ns / 1e6:.1f}"
    who = ",".join(k for k, v in fault.reports.items() if v) or "nobody"
    return (f"FAULT {fault.killed}: held {ms(fault.held_after_missing_ns)} ms after stopped answering (since "
            f"{ms(fault.missing_since_ns)} ms), {ms(fault.held_after_ns)} ms after the kill's last state "
            f"({fault.kill_sim_ns / 1e6:.1f} ms), qd = 0 {ms(fault.still_after_ns)} ms after it; reported by "
            f"{who}; restart -> first returned ball after {fault.served} served")


def recover(stack: Stack, fault: Fault, name: str) -> None:
    """Restart `name` by hand (the same command line) and wait for a returned ball."""
    restarted = time.monotonic()
    stack.start(name)
    returned = wait_until(f"a returned ball after restarting {name}", lambda: stack.bus.returned_since(restarted),
                          100)
    fault.returned = len(returned)
    fault.served = len(stack.bus.served_since(restarted))


def reported(bus: Bus, which: str, since: float, name: str, timeout_s: float) -> str | None:
    """The first status of `which` since `since` that names `name` as missing, within timeout_s, with the
    wall time it took; None when none did."""
    def naming() -> str | None:
        for at, m in bus.statuses[which]:
            if at > since and (name in m.missing if which == "sim" else name in m.reason):
                sim = f", at sim time {m.stamp_ns / 1e9:.3f} s" if which == "sim" else ""
                return f"{m.reason!r} after {at - since:.3f} s{sim}"
        return None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with bus.lock:
            found = naming()
        if found:
            return found
        time.sleep(0.01)
    return None


RESULTS: list[Fault] = []


def test_a_silent_vision_is_named_and_waited_for_again_when_it_answers(stack):
    """vision alive (its token held) but stopped (SIGSTOP): sim_bridge waits answer_timeout_s for the planner's
    answer to a frame set, then names vision, not the planner (which says it has no observation), carries on,
    and waits for them again once vision goes on (SIGCONT) and the stack returns balls."""
    bus = stack.bus
    wait_until("the stack returning a ball", lambda: bus.returned_since(0.0), 180)
    vision = stack.procs.procs["vision"]
    stopped_at = time.monotonic()
    os.kill(vision.pid, signal.SIGSTOP)  # a process this test started
    try:
        named = reported(bus, "sim", stopped_at, "vision", ANSWER_TIMEOUT_S + 10)
    finally:
        os.kill(vision.pid, signal.SIGCONT)
    going_on = time.monotonic()
    with bus.lock:
        blamed_planner = [m for at, m in bus.statuses["sim"] if at > stopped_at and "planner" in m.missing]
    returned = wait_until("a returned ball after vision went on", lambda: bus.returned_since(going_on), 100)
    print(f"silent vision: {named}; statuses naming the planner: {len(blamed_planner)}; returned {len(returned)}")
    assert named is not None and "did not answer frame set" in named
    assert not blamed_planner


@pytest.mark.parametrize("name", ["planner", "vision", "wam_driver"])
def test_a_killed_service_is_survived_and_a_restart_returns_balls(stack, name):
    bus = stack.bus
    fault = kill_mid_stroke(stack, name)
    killed_at = fault.killed_at
    epoch = bus.newest_state()[0]
    fault.reports["sim_bridge"] = reported(bus, "sim", killed_at, name, 5.0)
    if name != "wam_driver":
        fault.reports["wam_driver"] = reported(bus, "wam", killed_at, name, 5.0)
    if name == "vision":
        fault.reports["planner"] = reported(bus, "planner", killed_at, "vision", 5.0)
    wait_until("sim time to go on", lambda: bus.newest_state()[1] > fault.kill_sim_ns + 2 * HELD_FOR_NS, 30)
    t_held = held_at(bus, fault, epoch)
    fault.missing_since_ns = missing_since(bus, killed_at, name, epoch)
    t_still = still_at(bus, fault, epoch)
    fault.still_after_ns = None if t_still is None else t_still - fault.kill_sim_ns
    if t_held is not None:
        fault.held_after_ns = t_held - fault.kill_sim_ns
        if fault.missing_since_ns is not None:
            fault.held_after_missing_ns = t_held - fault.missing_since_ns
    RESULTS.append(fault)
    recover(stack, fault, name)
    print(f"fault {fault}")
    print(summary(fault))
    assert fault.held_after_missing_ns is not None and fault.held_after_missing_ns <= HOLD_WITHIN_NS, fault
    assert all(fault.reports.values()), fault.reports  # everyone named it
    assert fault.returned >= 1


def test_a_killed_sim_bridge_is_noticed_within_a_second_and_a_restart_is_a_new_epoch(stack):
    bus = stack.bus
    fault = kill_mid_stroke(stack, "sim_bridge")
    killed_at = fault.killed_at
    old_epoch = bus.newest_state()[0]
    fault.reports["wam_driver"] = reported(bus, "wam", killed_at, "sim_bridge", 1.0)
    fault.reports["planner"] = reported(bus, "planner", killed_at, "sim_bridge", 1.0)
    RESULTS.append(fault)
    recover(stack, fault, "sim_bridge")
    new_epoch = bus.newest_state()[0]
    print(f"fault {fault}")
    print(summary(fault))
    assert all(fault.reports.values()), fault.reports  # each noticed it within a second
    assert new_epoch != old_epoch
    assert fault.returned >= 1
