"""The planner process: ball observations and the driver's state in, joint trajectories and a status per
observation out.

Every BallObservation is answered by one PlannerStatus (obs_seq = its seq), published after the
JointTrajectory it triggers, if any: that is what sim_bridge's lockstep barrier counts on.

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

import numpy as np

from interfaces import keys
from interfaces.messages import BallObservation, Clock, JointTrajectory, PlannerStatus, SimStatus, WamState
from runtime.deployment import build
from runtime.lockstep import state_at_or_before
from runtime.service import Service, run_node
from services.arm_model import load_arm_model
from services.planner.config import PlannerConfig, PlannerNodeConfig, split_config
from services.planner.core import PlannerCore

#: Realtime: an observation this far behind the clock is skipped (a backlog after a stall is no use).
STALE_OBSERVATION_NS = 100_000_000
#: With no observation for this long [s] (wall), a status without obs_seq says why.
IDLE_STATUS_S = 0.5
#: The services upstream of the observations, whose absence an idle status names (sim_bridge only once it
#: has been seen: the lab has none).
UPSTREAM = ("vision", "sim_bridge")
#: Lockstep: after this long [s] (wall) without the state of a frame's tick, check the driver's token.
DRIVER_CHECK_S = 0.2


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
        self._states: deque[WamState] = deque(maxlen=2000)  # 4 s of ticks
        self._states_cond = threading.Condition()
        self._pub_traj = service.publisher(keys.PLANNER_TRAJECTORY, block=True)
        self._pub_status = service.publisher(keys.PLANNER_STATUS, block=True)
        self._clock_ns = -1
        self._last_stage = ""
        self._last_status: PlannerStatus | None = None
        self._last_obs_ns: int | None = None  # stamp of the newest observation taken in
        self._missing: tuple[str, ...] = ()  # UPSTREAM services without a token, as the last idle status said
        self._seen: set[str] = set()
        service.subscribe(keys.VISION_BALL, lambda _k, m: self._observations.put(m))
        service.subscribe(keys.WAM_STATE, self._on_wam_state)
        if not lockstep:  # the sim clock only judges stale observations in realtime (500 Hz: not for nothing)
            service.subscribe(keys.CLOCK, self._on_clock)
        self._driver_missing = False  # lockstep: sim_bridge steps on without the driver (its SimStatus)
        if lockstep:
            service.subscribe(keys.SIM_STATUS, self._on_sim_status)

    def _on_wam_state(self, _key: str, msg: WamState) -> None:
        with self._states_cond:
            if self._states and msg.stamp_ns < self._states[-1].stamp_ns:
                self._states.clear()  # sim time went back: a restarted sim_bridge (new epoch)
            self._states.append(msg)
            self._states_cond.notify_all()

    def _on_sim_status(self, _key: str, msg: SimStatus) -> None:
        self._seen.add("sim_bridge")
        with self._states_cond:
            self._driver_missing = "wam_driver" in msg.missing
            self._states_cond.notify_all()

    def _on_clock(self, _key: str, msg: Clock) -> None:
        self._clock_ns = max(self._clock_ns, msg.stamp_ns)

    def _arm_state(self, t_f: int) -> WamState | None:
        start = time.monotonic()
        deadline = start + self.node_config.arm_state_timeout_s
        check_at = start + DRIVER_CHECK_S
        with self._states_cond:
            while True:
                state = state_at_or_before(self._states, t_f)
                if state is not None or not self.lockstep:
                    return state if state is not None else (self._states[-1] if self._states else None)
                if self._states and self._states[0].stamp_ns > t_f:
                    return None  # the states heard begin after the frame (a restarted planner): none will come
                if self._driver_missing:  # sim_bridge steps on without the driver: no state will come
                    self.service.count("frames_without_driver_state")
                    return self._states[-1] if self._states else None
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.service.stopping.is_set():
                    self.service.warning("no driver state for the frame's tick", t_f=t_f)
                    return None
                if time.monotonic() > check_at:
                    if not self.service.is_alive("wam_driver"):
                        self.service.count("frames_without_driver_state")
                        return self._states[-1] if self._states else None
                    check_at = time.monotonic() + DRIVER_CHECK_S
                self._states_cond.wait(min(remaining, 0.1))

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
        self._clock_ns = -1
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
            if not self.lockstep and self._clock_ns - obs.stamp_ns > STALE_OBSERVATION_NS:
                s.count("stale_observations_skipped")
                continue
            state = self._arm_state(obs.stamp_ns)
            if state is not None:
                core.on_arm_state(state.stamp_ns, state.q_desired, np.zeros(7))
            if not self.lockstep and self._clock_ns >= 0:
                core.on_clock(self._clock_ns)
            started = time.perf_counter()
            outputs = core.on_observation(obs.stamp_ns, obs.p_WB)
            s.count("planning_us", int(1e6 * (time.perf_counter() - started)))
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
            if trajectory_seq is not None:
                s.count("trajectories")


def main(argv: list[str] | None = None) -> int:
    def make_node(configs: tuple[PlannerNodeConfig, PlannerConfig], service: Service, lockstep: bool) -> PlannerNode:
        return PlannerNode(*configs, service, lockstep)

    return run_node("services.planner", __doc__, argv, lambda doc: build(doc, "planner", split_config), make_node)
