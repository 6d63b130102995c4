"""The planner process: ball observations and the driver's state in, joint trajectories and a status per
observation out.

Every BallObservation is answered by one PlannerStatus (obs_seq = its seq), published after the
JointTrajectory it triggers, if any: that is what sim_bridge's lockstep barrier counts on.

Time: the latest known time is the newest WamState's stamp (the driver's state stream, 500 Hz, on the
sim clock in simulation and the wall clock in the lab): in realtime an observation that far behind it is
skipped as stale, and the core refuses observations from the future and starts plans no earlier than it
plus realtime_lead_ns. The planner subscribes to no clock.

The state stream costs little: its callback (Zenoh's thread) only appends the payload. The main thread,
when an observation needs a state, reads the stamps of the payloads that came in since (msgpack, no
validation) and fully decodes only the state it uses; a payload that does not decode is dropped, counted
(tt_wam_state_decode_errors) and logged (rate-limited), as the service runtime does for other keys.

Determinism: the core reads the arm's state only to start its first plan. In lockstep the node feeds it,
for an observation captured at t_f, exactly the driver's WamState of the last control tick at or before
t_f, waiting for it if it has not arrived yet (different publishers, no order between them), so the same
seed gives the same plans in every run and in the in-process harness. The driver's desired posture is
used (at rest, after its hold), since the first trajectory must splice onto what the driver commands.

Faults: with no observation for IDLE_STATUS_S of wall time the node says so in a PlannerStatus without
obs_seq, naming a missing vision or sim_bridge (no liveliness token) when one is; sim_bridge then knows
that a frame set left unanswered is vision's, not the planner's. In lockstep it does not wait for the
driver's state of a frame's tick when the driver has no token or sim_bridge's SimStatus says it steps on
without the driver (it plans from the states it has). When observation stamps go back (a restarted
sim_bridge, a new epoch of sim time), the core starts afresh, trajectory seqs going on.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
from collections import deque
from collections.abc import Callable

import msgpack
import numpy as np

from interfaces import keys
from interfaces.codec import DecodeError, decode_as
from interfaces.messages import CONTROL_PERIOD_NS, BallObservation, JointTrajectory, PlannerStatus, SimStatus, WamState
from runtime.deployment import build
from runtime.service import Service, counter_name, run_node
from services.arm_model import load_arm_model
from services.planner.config import PlannerConfig, PlannerNodeConfig, split_config
from services.planner.core import PlannerCore

#: Realtime: an observation this far behind the newest arm state is skipped (a backlog after a stall is no use).
STALE_OBSERVATION_NS = 100_000_000
#: With no observation for this long [s] (wall), a status without obs_seq says why.
IDLE_STATUS_S = 0.5
#: The services upstream of the observations, whose absence an idle status names (sim_bridge only once it
#: has been seen: the lab has none).
UPSTREAM = ("vision", "sim_bridge")
#: Lockstep: after this long [s] (wall) without the state of a frame's tick, check the driver's token.
DRIVER_CHECK_S = 0.2
#: [s] lockstep: how often a wait for a tick's state looks for it again (the ring subscription wakes nobody)
LOCKSTEP_STATE_POLL_S = 0.0005


_STATE_ERRORS = counter_name(keys.WAM_STATE, "decode_errors")


ARM_STATES_KEPT = 2000  #: 4 s of control ticks


class ArmStates:
    """The driver's recent WamStates as payloads in stamp order, decoded only when used.

    `source()` gives the payloads that came since its last call (Service.subscribe_ring's take: Zenoh keeps
    them, no Python runs per state). The reader (the main thread) takes them in with their stamps
    (take_in), and at_or_before() decodes and validates the one it returns. Stamps that go back (a restarted
    sim_bridge: a new epoch) start the buffer afresh.
    """

    def __init__(self, service: Service, source: Callable[[], list[bytes]], maxlen: int = ARM_STATES_KEPT) -> None:
        self.service = service
        self._source = source
        self._stamps: deque[int] = deque(maxlen=maxlen)
        self._items: deque[bytes | WamState] = deque(maxlen=maxlen)  # payload, or its decoded state once used

    def take_in(self) -> None:
        """Move the payloads that came since the last call into the buffer with their stamps."""
        for payload in self._source():
            try:
                stamp = msgpack.unpackb(payload).get("stamp_ns")
            except Exception:  # noqa: BLE001 -- untrusted bytes: whatever msgpack raises means "not a state"
                stamp = None
            if isinstance(stamp, bool) or not isinstance(stamp, int) or stamp < 0:
                self._drop("stamp_ns is not a non-negative integer (or the payload is not a msgpack map)")
                continue
            if self._stamps and stamp < self._stamps[-1]:
                self._stamps.clear()  # sim time went back: a restarted sim_bridge (new epoch)
                self._items.clear()
            self._stamps.append(stamp)
            self._items.append(payload)

    @property
    def newest_ns(self) -> int:
        """Stamp of the newest state taken in, -1 before the first."""
        return self._stamps[-1] if self._stamps else -1

    @property
    def oldest_ns(self) -> int | None:
        return self._stamps[0] if self._stamps else None

    def newest(self) -> WamState | None:
        while self._stamps:
            state = self._decoded(len(self._stamps) - 1)
            if state is not None:
                return state
        return None

    def at_or_before(self, t_f: int) -> WamState | None:
        """runtime.lockstep.state_at_or_before on the buffer: the state of the last control tick at or before
        t_f (the first of equal stamps), or None while no state at or after that tick has come in."""
        tick_ns = t_f - t_f % CONTROL_PERIOD_NS
        while self._stamps and self._stamps[-1] >= tick_ns:
            i = None
            for k in range(len(self._stamps) - 1, -1, -1):  # from the newest: the tick is near the end
                if self._stamps[k] <= tick_ns:
                    i = k
                    if k == 0 or self._stamps[k - 1] != self._stamps[k]:
                        break
            if i is None:
                return None
            state = self._decoded(i)
            if state is not None:
                return state
        return None

    def _decoded(self, i: int) -> WamState | None:
        """The state at index i, decoded and validated once; a bad one is dropped from the buffer (None)."""
        item = self._items[i]
        if isinstance(item, WamState):
            return item
        try:
            state = decode_as(WamState, item)
        except DecodeError as exc:
            del self._items[i]
            del self._stamps[i]
            self._drop(exc.reason)
            return None
        self._items[i] = state
        return state

    def _drop(self, reason: str) -> None:
        self.service.count(_STATE_ERRORS)
        self.service.warning_limited(_STATE_ERRORS, "dropped a malformed message", key=keys.WAM_STATE, reason=reason)


class PlannerNode:
    def __init__(self, node_config: PlannerNodeConfig, config: PlannerConfig, service: Service,
                 lockstep: bool) -> None:
        self.node_config = node_config
        self.service = service
        self.lockstep = lockstep
        if not lockstep and node_config.realtime_lead_ns > 0:
            config = dataclasses.replace(config, min_lead_ns=node_config.realtime_lead_ns)
        self.core = PlannerCore(config, load_arm_model(node_config.model_path),
                                np.random.default_rng(node_config.seed))
        self._observations: queue.Queue[BallObservation] = queue.Queue()
        # the states stay in Zenoh until an observation takes them in: 500 a second, no callback for each
        self._states = ArmStates(service, service.subscribe_ring(keys.WAM_STATE, ARM_STATES_KEPT).take)
        self._states_cond = threading.Condition()  # lockstep: a wait for a tick's state, woken by SimStatus
        self._pub_traj = service.publisher(keys.PLANNER_TRAJECTORY, block=True)
        self._pub_status = service.publisher(keys.PLANNER_STATUS, block=True)
        self._last_stage = ""
        self._last_status: PlannerStatus | None = None
        self._last_obs_ns: int | None = None  # stamp of the newest observation taken in
        self._missing: tuple[str, ...] = ()  # UPSTREAM services without a token, as the last idle status said
        self._seen: set[str] = set()
        # queued by the network thread that received it: one wake-up less between an observation and its plan
        service.subscribe(keys.VISION_BALL, lambda _k, m: self._observations.put(m), direct=True)
        self._driver_missing = False  # lockstep: sim_bridge steps on without the driver (its SimStatus)
        if lockstep:
            service.subscribe(keys.SIM_STATUS, self._on_sim_status)

    def _on_sim_status(self, _key: str, msg: SimStatus) -> None:
        self._seen.add("sim_bridge")
        with self._states_cond:
            self._driver_missing = "wam_driver" in msg.missing
            self._states_cond.notify_all()

    def _arm_state(self, t_f: int) -> tuple[WamState | None, int]:
        """The state to plan the frame at t_f from (see the module docstring), and the newest state's stamp."""
        states = self._states
        start = time.monotonic()
        deadline = start + self.node_config.arm_state_timeout_s
        check_at = start + DRIVER_CHECK_S
        with self._states_cond:
            while True:
                states.take_in()
                state = states.at_or_before(t_f)
                if state is not None or not self.lockstep:
                    return (state if state is not None else states.newest()), states.newest_ns
                oldest = states.oldest_ns
                if oldest is not None and oldest > t_f:
                    return None, states.newest_ns  # the states begin after the frame (a restarted planner)
                if self._driver_missing:  # sim_bridge steps on without the driver: no state will come
                    self.service.count("frames_without_driver_state")
                    return states.newest(), states.newest_ns
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.service.stopping.is_set():
                    self.service.warning("no driver state for the frame's tick", t_f=t_f)
                    return None, states.newest_ns
                if time.monotonic() > check_at:
                    if not self.service.is_alive("wam_driver"):
                        self.service.count("frames_without_driver_state")
                        return states.newest(), states.newest_ns
                    check_at = time.monotonic() + DRIVER_CHECK_S
                self._states_cond.wait(min(remaining, LOCKSTEP_STATE_POLL_S))

    def _note_missing(self, missing: tuple[str, ...]) -> None:
        """Log once per change which upstream services are missing and which came back."""
        for name in missing:
            if name not in self._missing:
                self.service.warning(f"{name} is missing (no liveliness token)")
        for name in self._missing:
            if name not in missing:
                self.service.info(f"{name} is back on the bus")
        self._missing = missing

    def _new_epoch(self, stamp_ns: int) -> None:
        """Observation stamps went back: sim time restarted. The old plans and track mean nothing now; the
        trajectory seqs go on, so that the driver never takes a new trajectory for an old one."""
        old = self.core
        self.core = PlannerCore(old.config, old.arm, old.rng)
        self.core._seq = old._seq  # noqa: SLF001 (the node owns its core; PlannerCore numbers from 0)
        self._last_stage = ""
        self.service.count("epochs")
        self.service.warning("sim time went back: a new epoch, the planner starts afresh", stamp_ns=stamp_ns,
                             previous_ns=self._last_obs_ns)

    def _idle_status(self) -> None:
        """No observation for IDLE_STATUS_S: say so, and which of UPSTREAM is not on the bus."""
        alive = {name for name in UPSTREAM if self.service.is_alive(name)}
        self._seen |= alive
        missing = tuple(n for n in UPSTREAM if n not in alive and (n == "vision" or n in self._seen))
        self._note_missing(missing)
        reason = (f"{' and '.join(missing)} missing (no liveliness token): no observations" if missing
                  else f"no observation from vision for {IDLE_STATUS_S:g} s or more")
        last = self._last_status
        status = (PlannerStatus(stamp_ns=0, obs_seq=None, stage="awaiting", track_id=None, p_WH=None,
                                hit_time_ns=None, goal_bounce_xy_W=None, goal_net_z_W=None, trajectory_seq=None,
                                reason=reason) if last is None else
                  dataclasses.replace(last, obs_seq=None, reason=reason))
        self._pub_status.put(status)
        self.service.count("idle_statuses")

    def run(self) -> None:
        s, core = self.service, self.core
        s.ready(mode="lockstep" if self.lockstep else "realtime")
        self._seen |= {name for name in UPSTREAM if s.is_alive(name)}
        idle_since = time.monotonic()
        while not s.stopping.is_set():
            try:
                obs = self._observations.get(timeout=0.1)
            except queue.Empty:
                if time.monotonic() - idle_since > IDLE_STATUS_S:
                    self._idle_status()
                    idle_since = time.monotonic()
                continue
            idle_since = time.monotonic()
            if self._missing:
                self._note_missing(())
            if self._last_obs_ns is not None and obs.stamp_ns < self._last_obs_ns:
                self._new_epoch(obs.stamp_ns)
                core = self.core
            self._last_obs_ns = obs.stamp_ns
            state, newest_ns = self._arm_state(obs.stamp_ns)
            if not self.lockstep and newest_ns - obs.stamp_ns > STALE_OBSERVATION_NS:
                s.count("stale_observations_skipped")
                continue
            if state is not None:
                core.on_arm_state(state.stamp_ns, state.q_desired, np.zeros(7))
            if not self.lockstep and newest_ns >= 0:
                core.on_clock(newest_ns)  # the latest known time: the newest arm state
            started, started_cpu = time.perf_counter(), time.thread_time()
            outputs = core.on_observation(obs.stamp_ns, obs.p_WB)
            wall_us, cpu_us = int(1e6 * (time.perf_counter() - started)), int(1e6 * (time.thread_time() - started_cpu))
            s.count("planning_us", wall_us)
            trajectory_seq = None
            for out in outputs:
                if isinstance(out, JointTrajectory):
                    self._pub_traj.put(out)
                    trajectory_seq = out.seq
                else:
                    status = out.to_message(obs.seq)
                    self._pub_status.put(status)
                    self._last_status = status
                    if status.stage != self._last_stage:
                        s.info("stage", stage=status.stage, reason=status.reason)
                        self._last_stage = status.stage
            if trajectory_seq is not None:  # the updates that sent a trajectory, timed on their own
                s.count("trajectories")
                s.count("trajectory_planning_us", wall_us)
                s.count("trajectory_planning_cpu_us", cpu_us)


def main(argv: list[str] | None = None) -> int:
    def make_node(configs: tuple[PlannerNodeConfig, PlannerConfig], service: Service, lockstep: bool) -> PlannerNode:
        return PlannerNode(*configs, service, lockstep)

    return run_node("services.planner", __doc__, argv, lambda doc: build(doc, "planner", split_config), make_node)
