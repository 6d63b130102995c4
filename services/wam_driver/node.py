"""The wam_driver process: the driver core between the planner's trajectories and an arm backend.

Loop: wait for the arm's next state (the backend is clocked by the arm), take in the trajectories that
arrived, tick the core, write its torque (or engage the brakes), publish WamState every tick and WamStatus
at 10 Hz and on every change. In realtime, a backend that can push its states (`Backend.push_states`: the
sim backend) has each one answered on the bus thread that received it, the same pass (`_step`) without a
hand-off to the loop thread (a wake-up and a GIL exchange per tick); the loop thread then only watches for
a silent arm (`state_timeout_ns`) and ticks the core's watchdog then, as the waiting loop does.

- Trajectories: the bus thread keeps only the newest `queue_length` payloads (undecoded: a flood costs no
  decoding); the loop decodes them into the core's queue, of the same length, and each tick the core
  checks them within `check_budget_per_tick`, so a flood cannot stall the loop. When the backend
  names a trajectory that must be in force before a state is answered (`Backend.command_barrier`: a
  lockstep simulation does, a real arm never), the loop takes in those up to it, without the budget, and
  waits until that trajectory is *accepted*: a refused or undecodable one is not the planner's answer
  (a refused seq is remembered, REFUSED_SEQS_KEPT of them, until a new epoch or a planner's return, and a
  tick that names one is answered at once, on the hold or the brakes).
- Peers: a liveliness subscriber on tt/alive/* tells which of `required_peers` are on the bus; while one
  is missing the core brakes (logged once per change, counted, named in WamStatus). In lockstep the first
  tick waits (up to PEER_WAIT_S) for them instead, so that a run does not depend on who joined first.
- States: the core judges each (a new epoch, a stamp going back); a dropped state is not answered in
  realtime and answered on the brakes in lockstep. If no state comes for `state_timeout_ns` of wall time
  (realtime), the core is ticked at the extrapolated time, its state watchdog trips, and no torque is
  sent; when states come back (a stall, not a dead simulator) the core is reset and holds where the arm is.
- WamStatus counters: the core's, plus the decode errors of the driver's subscriptions (per key) and the
  trajectory payloads received (`tt_planner_trajectory_in`): each of those was decoded and judged, or a
  decode error, or dropped undecoded because newer ones came (`dropped_superseded`); in realtime also
  `loop_max_us`, the longest tick's work (state read to answer sent), and `loop_overruns`, the ticks whose
  work took longer than a control period.
- A backend that refuses to open (the lab without an arm) is reported as a WamStatus fault naming what is
  missing before the process exits with a one-line error.
- Frame -> trajectory (realtime): as a trajectory is taken in (decoded into the core's queue) the node takes
  sim time now as the newest arm state's stamp plus the wall time since that state arrived, and publishes
  one WamStatus naming the trajectory (`trajectory_seq`) with `trajectory_latency_ns` = now - its stamp_ns
  (the capture time of the frame it was planned from); `tt bench --mode realtime` reports median and p99.
  Not in lockstep, where sim time does not follow the wall clock.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import deque

from interfaces import keys
from interfaces.codec import DecodeError, FlatCodec
from interfaces.messages import JointTrajectory, WamState, WamStatus
from runtime.deployment import build
from runtime.service import LivelinessWatch, Service, counter_name, run_node
from services.wam_driver.backends import BackendError, create_backend
from services.wam_driver.config import DriverConfig
from services.wam_driver.core import REASON_MAX_BYTES, DriverCore, Verdict

#: WamState, 500 Hz: packed from the tick's values (interfaces.codec.FlatCodec: encode's bytes, the same checks)
WAM_STATE = FlatCodec(WamState)
STATUS_PERIOD_TICKS = 50  # 10 Hz at 500 Hz
#: Lockstep: wall time the first tick waits for the required peers' tokens before it brakes instead [s].
PEER_WAIT_S = 10.0
#: Lockstep: with no tick coming, the loop looks at the peers' tokens this often [s] (wall), so that a lost
#: sim_bridge, which sends no more ticks, is still named in a WamStatus.
PEER_POLL_S = 0.05
#: Lockstep: wall time to wait for the trajectory a barrier names [s] (sim_bridge gives up on the driver
#: after its own answer_timeout_s and steps on without it).
BARRIER_WAIT_S = 30.0
#: Lockstep: refused trajectory seqs remembered (the newest), so that a tick naming one is answered at once.
REFUSED_SEQS_KEPT = 256
#: Realtime: trajectory payloads decoded per tick at most (~0.2 ms each); the newest wait in the inbox.
DECODES_PER_TICK = 1
#: The keys the driver subscribes to: their decode errors go into WamStatus.
DECODE_KEYS = (keys.PLANNER_TRAJECTORY, keys.SIM_WAM_STATE, keys.SIM_LOCKSTEP_TICK)
#: A backend that did not open: its fault status is repeated this long before the process exits [s], so
#: that a subscriber that is still connecting sees it.
OPEN_FAULT_LINGER_S = 1.0


class PeerWatch(LivelinessWatch):
    """Which of the required services hold their liveliness token (runtime's LivelinessWatch)."""

    def __init__(self, service: Service, required: tuple[str, ...]) -> None:
        self.required = required
        super().__init__(service.session, service)

    def missing(self) -> tuple[str, ...]:
        present = self.present()
        return tuple(p for p in self.required if self.watching and p not in present)


class DriverNode:
    def __init__(self, config: DriverConfig, service: Service, lockstep: bool) -> None:
        self.config = config
        self.service = service
        self.lockstep = lockstep
        self.core = DriverCore(config)
        self.backend = create_backend(config, service=service, lockstep=lockstep)
        # payloads received, not yet decoded and handed to the core; the newest queue_length (older: superseded)
        self._inbox: deque[bytes] = deque()
        self._arrived = threading.Condition()
        self._inbox_dropped = 0
        self._pub_state = service.publisher(keys.WAM_STATE)
        self._pub_status = service.publisher(keys.WAM_STATUS, block=True)
        self._decode_counters = (counter_name(keys.PLANNER_TRAJECTORY, "in"),
                                 *(counter_name(k, "decode_errors") for k in DECODE_KEYS))
        self._peers: PeerWatch | None = None
        self._loop_max_us = 0
        self._missing: tuple[str, ...] = ()
        self._trajectory_decode_errors = counter_name(keys.PLANNER_TRAJECTORY, "decode_errors")
        #: lockstep: trajectory seqs refused (this epoch, this planner), the newest REFUSED_SEQS_KEPT; a dict
        #: for its order
        self._refused_seqs: dict[int, None] = {}
        # the loop's state between passes (_step): the newest arm state's stamp [ns] and monotonic arrival [ns]
        self._last_stamp: int | None = None
        self._last_wall = time.monotonic_ns()
        self._ticks, self._last_state = 0, ""
        self._first_tick, self._last_epoch = True, None
        #: realtime with pushed states: one pass at a time (the bus thread's, or the watchdog's)
        self._step_lock = threading.Lock()
        self._pushed_error: Exception | None = None  #: what ended a pushed pass; the loop thread raises it
        #: realtime: (seq, frame -> trajectory latency [ns]) of the trajectories taken in since the last status
        self._taken_in: list[tuple[int, int]] = []
        service.subscribe_payloads(keys.PLANNER_TRAJECTORY, self._on_trajectory_payload)

    # ---- trajectories --------------------------------------------------------------------------------
    def _on_trajectory_payload(self, _key: str, payload: bytes) -> None:
        """The bus thread only keeps the newest payloads: a flood costs no decoding (~0.2 ms each, under the
        GIL the control loop needs); the loop decodes the few that are left."""
        with self._arrived:
            self._inbox.append(payload)
            while len(self._inbox) > self.config.queue_length:
                self._inbox.popleft()
                self._inbox_dropped += 1
            self._arrived.notify_all()

    def _hand_over(self, limit: int | None) -> None:
        """Decode what arrived, oldest first, at most `limit` payloads (the rest wait for the next tick), into
        the core's queue; decode errors are counted per key and logged, rate-limited."""
        with self._arrived:
            n = len(self._inbox) if limit is None else min(limit, len(self._inbox))
            arrived = [self._inbox.popleft() for _ in range(n)]
            dropped, self._inbox_dropped = self._inbox_dropped, 0
        if dropped:
            self.core.count_superseded(dropped)
            self.service.warning_limited("trajectory_dropped", "trajectories dropped: newer ones superseded them",
                                         count=dropped)
        for payload in arrived:
            try:
                msg = keys.decode(keys.PLANNER_TRAJECTORY, payload)
            except DecodeError as exc:
                self.service.count(self._trajectory_decode_errors)
                self.service.warning_limited(self._trajectory_decode_errors, "dropped a malformed message",
                                             key=keys.PLANNER_TRAJECTORY, reason=exc.reason)
                continue
            assert isinstance(msg, JointTrajectory)
            if not self.lockstep and self._last_stamp is not None:  # sim time now, from the newest state's stamp
                now_ns = self._last_stamp + time.monotonic_ns() - self._last_wall
                self._taken_in.append((msg.seq, now_ns - msg.stamp_ns))
            for seq in self.core.submit(msg):
                self.service.warning_limited("trajectory_dropped", "trajectory dropped: newer ones superseded it",
                                             seq=seq)

    def _take_in(self, now_ns: int, up_to_seq: int | None) -> list[Verdict]:
        if not self._inbox and not self._inbox_dropped and not self.core.queued:
            return []  # the common tick: nothing arrived, nothing queued (no lock taken for it)
        self._hand_over(None if up_to_seq is not None else DECODES_PER_TICK)
        verdicts = self.core.take_in(now_ns, up_to_seq, limited=up_to_seq is None)
        for v in verdicts:
            if not v.accepted:
                kind = v.reason.split(":", 1)[0] if v.seq is None else "trajectory_refused"
                self.service.warning_limited(kind, "trajectory refused", seq=v.seq, reason=v.reason)
        return verdicts

    def _wait_for_accepted(self, seq: int, now_ns: int) -> bool:
        """Lockstep: take in the trajectories up to `seq` until `seq` itself is accepted. No wait while the
        core cannot accept any (fault, brakes): its answer then is the brakes. A refused `seq` is
        remembered: it will never be accepted, so every tick that names it is answered at once (a wait per
        tick would stall lockstep until sim_bridge gives up on the driver)."""
        deadline = time.monotonic() + BARRIER_WAIT_S
        while True:
            for v in self._take_in(now_ns, seq):
                if v.seq is not None and not v.accepted:
                    self._remember_refused(v.seq)
            if self.core.last_accepted_seq == seq:
                return True
            if self.core.fault_kind is not None or self.core.missing_peers:
                return False
            if seq in self._refused_seqs:
                self.service.count("barrier_refused")
                return False
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self.service.stopping.is_set():
                self.service.count("barrier_not_accepted")
                self.service.warning_limited("barrier", "lockstep: the trajectory the tick names was not accepted; "
                                                        "answering without it", seq=seq)
                return False
            with self._arrived:
                if not self._inbox:
                    self._arrived.wait(min(remaining, 0.1))

    def _remember_refused(self, seq: int) -> None:
        self._refused_seqs[seq] = None
        while len(self._refused_seqs) > REFUSED_SEQS_KEPT:
            del self._refused_seqs[next(iter(self._refused_seqs))]

    # ---- peers ---------------------------------------------------------------------------------------
    def _update_peers(self, first_tick: bool, force: bool = False) -> None:
        peers = self._peers
        assert peers is not None
        if not (first_tick or force or peers.changed.is_set()):
            return  # no token came or went since the last look: the core has the missing ones already
        peers.changed.clear()  # before reading them: a change after this sets it again
        missing = peers.missing()
        if missing and first_tick and self.lockstep:  # do not brake for who has not joined yet: wait for them
            deadline = time.monotonic() + PEER_WAIT_S
            while missing and time.monotonic() < deadline and not self.service.stopping.is_set():
                peers.changed.wait(0.05)
                peers.changed.clear()
                missing = peers.missing()
        if missing != self._missing:
            gone = sorted(set(missing) - set(self._missing))
            back = sorted(set(self._missing) - set(missing))
            if gone:
                self.service.warning("brakes on: required services not on the bus", missing=",".join(missing))
            if back and not missing:
                self.service.info("every required service is back: holding where the arm is", back=",".join(back))
            if "planner" in back:  # a restarted planner numbers its trajectories anew
                self._refused_seqs.clear()
            self._missing = missing
        self.core.set_missing_peers(missing)

    def _peers_between_ticks(self, last_stamp_ns: int | None) -> None:
        """Lockstep, no tick to answer: when a required peer went or came back meanwhile, take it in and say
        so in a WamStatus stamped with the last tick's time. Without this a dead sim_bridge, which sends no
        ticks, would be named by no one on the driver's side."""
        peers = self._peers
        assert peers is not None
        if not peers.changed.is_set():
            return
        peers.changed.clear()
        if peers.missing() == self._missing:
            return
        self._update_peers(False, force=True)
        status = self.core.status(0 if last_stamp_ns is None else last_stamp_ns)
        self._pub_status.put(dataclasses.replace(status, counters={**status.counters, **self._extra_counters()}))
        self.service.info("state", state=status.state, reason=status.reason)

    # ---- status --------------------------------------------------------------------------------------
    def _time_tick(self, work_ns: int) -> None:
        """Realtime: the longest tick's work and the ticks whose work took longer than a control period."""
        self._loop_max_us = max(self._loop_max_us, work_ns // 1000)
        if work_ns > self.config.control_period_ns:
            self.service.count("loop_overruns")

    def _extra_counters(self) -> dict[str, int]:
        counters = self.service.counters()
        extra = {name: counters.get(name, 0) for name in self._decode_counters}
        extra["loop_overruns"] = counters.get("loop_overruns", 0)
        extra["loop_max_us"] = self._loop_max_us
        return extra

    def _publish_backend_fault(self, what: str, exc: BackendError) -> None:
        """The backend did not open or faulted (a silent puck, E-stop): say so on the bus (state fault, the
        reason) for a while before the process exits, so that the operator's tools see why."""
        reason = f"backend {self.backend.name} {what}: {exc}"
        reason = reason.encode()[:REASON_MAX_BYTES].decode(errors="ignore")
        deadline = time.monotonic() + OPEN_FAULT_LINGER_S
        while True:
            self._pub_status.put(WamStatus(stamp_ns=time.time_ns(), state="fault", reason=reason,
                                           counters={**self.core.counters, **self._extra_counters()}))
            if time.monotonic() >= deadline or self.service.stopping.is_set():
                return
            time.sleep(0.1)

    # ---- the loop ------------------------------------------------------------------------------------
    def run(self) -> None:
        backend, core, service = self.backend, self.core, self.service
        try:
            backend.open()
        except BackendError as exc:
            self._publish_backend_fault("did not open", exc)
            raise
        backend.activate()
        self._peers = PeerWatch(service, self.config.required_peers)
        self._missing = self._peers.missing()
        core.set_missing_peers(self._missing)  # the brakes are on until they are there
        service.ready(backend=backend.name, mode="lockstep" if self.lockstep else "realtime",
                      required_peers=",".join(self.config.required_peers) or "none")
        try:
            if not self.lockstep and backend.push_states(self._on_pushed_state):
                self._watch_pushed()
            else:
                timeout_s = PEER_POLL_S if self.lockstep else self.config.state_timeout_ns / 1e9
                while not service.stopping.is_set():
                    self._step(backend.wait_for_state(timeout_s))
        except BackendError as exc:
            backend.close()  # idle the arm first, then tell
            self._publish_backend_fault("faulted", exc)
            raise
        finally:
            backend.push_states(None)
            self._peers.close()
            backend.close()

    def _on_pushed_state(self) -> None:
        """Realtime, on the bus thread that received the arm's state: answer it there (no hand-off to another
        thread, which cost a wake-up and a GIL exchange per tick). That thread has the process's realtime
        priority: run_node sets it before the session, whose threads inherit it."""
        with self._step_lock:
            if self._pushed_error is not None or self.service.stopping.is_set():
                return
            try:
                if self.backend.wait_for_state(0.0):  # not already answered (the first one, by _watch_pushed)
                    self._step(True)
            except Exception as exc:  # noqa: BLE001 -- raised again in the loop thread, which ends the run as before
                self._pushed_error = exc

    def _watch_pushed(self) -> None:
        """Realtime with pushed states: the loop thread only watches. When no state has come for
        `state_timeout_ns` of wall time it ticks the core at the extrapolated time (its state watchdog trips),
        as the waiting loop does after its wait_for_state timed out, and then every state_timeout_ns."""
        timeout_ns = self.config.state_timeout_ns
        with self._step_lock:
            if self.backend.wait_for_state(0.0):  # a state that came before the callback was in place
                self._step(True)
        wait_ns, silent_since = timeout_ns, time.monotonic_ns()
        while not self.service.stopping.wait(wait_ns / 1e9):
            with self._step_lock:
                if self._pushed_error is not None:
                    raise self._pushed_error
                now = time.monotonic_ns()
                quiet_ns = now - max(self._last_wall, silent_since)
                if quiet_ns < timeout_ns:
                    wait_ns = timeout_ns - quiet_ns
                    continue
                if self._last_stamp is not None:
                    self._step(False)
                silent_since, wait_ns = time.monotonic_ns(), timeout_ns

    def _step(self, fresh: bool) -> None:
        """One pass of the loop: answer the arm's new state (fresh), or, without one, look at the peers
        (lockstep) or let the state watchdog judge at the wall-clock time (realtime)."""
        backend, core, service = self.backend, self.core, self.service
        work_started = time.perf_counter_ns()
        barrier: int | None = None
        if fresh:
            if core.fault_kind == "fault_state_timeout":
                # the arm's state stream stalled and came back: re-arm and hold where the arm is
                core.reset()
                service.count("stale_state_recoveries")
                service.warning("arm state is back after a stall: holding")
            reading = backend.read()
            epoch = backend.epoch()
            taken = core.on_state(reading.stamp_ns, reading.q, reading.qd, epoch)
            if taken and epoch != self._last_epoch:
                if self._last_epoch is not None:
                    service.warning("a new epoch of the world: brakes, then holding", epoch=epoch)
                    self._refused_seqs.clear()
                self._last_epoch = epoch
            if not taken and core.fault_kind is None:
                service.warning_limited("state_dropped", "arm state dropped (malformed, or older than the "
                                        "last one)", stamp_ns=reading.stamp_ns)
                if self.lockstep:
                    backend.brake()  # lockstep waits for an answer to every tick
                return
            self._last_stamp, self._last_wall = reading.stamp_ns, time.monotonic_ns()
            now_ns = reading.stamp_ns
            self._update_peers(self._first_tick)
            self._first_tick = False
            barrier = backend.command_barrier()
            if barrier is not None:
                if barrier >= 0:
                    self._wait_for_accepted(barrier, now_ns)
                else:
                    self._take_in(now_ns, barrier)
        elif self.lockstep:
            self._peers_between_ticks(self._last_stamp)
            return  # nothing to answer
        elif self._last_stamp is None:
            return  # nothing to answer
        else:  # realtime and the arm went silent: let the state watchdog judge at the wall-clock time
            now_ns = self._last_stamp + time.monotonic_ns() - self._last_wall
            self._update_peers(False, force=True)
        if barrier is None:
            self._take_in(now_ns, None)
        command = core.tick(now_ns)
        sent = None
        if fresh:
            if command.tau is not None:
                sent = backend.write(command.tau)
            else:
                backend.brake()  # nothing to command (idle, braked, fault): the arm holds on its brakes
            if barrier is None:  # realtime: the tick's work, state read to answer sent
                self._time_tick(time.perf_counter_ns() - work_started)
        state_values = command.wam_state_values(sent)
        if state_values is not None:  # command.wam_state(sent), packed without building it
            self._pub_state.put_packed(WAM_STATE, *state_values)
        self._ticks += 1
        if command.state != self._last_state or self._ticks % STATUS_PERIOD_TICKS == 0:
            if command.state != self._last_state:
                service.info("state", state=command.state, reason=command.reason)
            self._pub_status.put(command.wam_status(self._extra_counters()))
            self._last_state = command.state
        if self._taken_in:  # one status per trajectory taken in, naming it and its frame -> trajectory latency
            status = command.wam_status(self._extra_counters())
            for seq, latency_ns in self._taken_in:
                self._pub_status.put(dataclasses.replace(status, trajectory_seq=seq, trajectory_latency_ns=latency_ns))
            self._taken_in.clear()


def main(argv: list[str] | None = None) -> int:
    return run_node("services.wam_driver", __doc__, argv,
                    lambda doc: build(doc, "wam_driver", DriverConfig.from_toml), DriverNode, errors=(BackendError,))
