"""The planner process: ball observations and the driver's state in, joint trajectories and a status per
observation out.

Every BallObservation is answered by one PlannerStatus (obs_seq = its seq), published after the
JointTrajectory it triggers, if any: that is what sim_bridge's lockstep barrier counts on.

Determinism: the core reads the arm's state only to start its first plan. In lockstep the node feeds it,
for an observation captured at t_f, exactly the driver's WamState of the last control tick at or before
t_f, waiting for it if it has not arrived yet (different publishers, no order between them), so the same
seed gives the same plans in every run and in the in-process harness. The driver's desired posture is
used (at rest, after its hold), since the first trajectory must splice onto what the driver commands.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
from collections import deque

import numpy as np

from interfaces import keys
from interfaces.messages import BallObservation, Clock, JointTrajectory, WamState
from runtime.deployment import build
from runtime.lockstep import state_at_or_before
from runtime.service import Service, run_node
from services.arm_model import load_arm_model
from services.planner.config import PlannerConfig, PlannerNodeConfig, split_config
from services.planner.core import PlannerCore

#: Realtime: an observation this far behind the clock is skipped (a backlog after a stall is no use).
STALE_OBSERVATION_NS = 100_000_000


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
        service.subscribe(keys.VISION_BALL, lambda _k, m: self._observations.put(m))
        service.subscribe(keys.WAM_STATE, self._on_wam_state)
        if not lockstep:  # the sim clock only judges stale observations in realtime (500 Hz: not for nothing)
            service.subscribe(keys.CLOCK, self._on_clock)

    def _on_wam_state(self, _key: str, msg: WamState) -> None:
        with self._states_cond:
            self._states.append(msg)
            self._states_cond.notify_all()

    def _on_clock(self, _key: str, msg: Clock) -> None:
        self._clock_ns = max(self._clock_ns, msg.stamp_ns)

    def _arm_state(self, t_f: int) -> WamState | None:
        deadline = time.monotonic() + self.node_config.arm_state_timeout_s
        with self._states_cond:
            while True:
                state = state_at_or_before(self._states, t_f)
                if state is not None or not self.lockstep:
                    return state if state is not None else (self._states[-1] if self._states else None)
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.service.stopping.is_set():
                    self.service.warning("no driver state for the frame's tick", t_f=t_f)
                    return None
                self._states_cond.wait(min(remaining, 0.1))

    def run(self) -> None:
        s, core = self.service, self.core
        s.ready(mode="lockstep" if self.lockstep else "realtime")
        while not s.stopping.is_set():
            try:
                obs = self._observations.get(timeout=0.1)
            except queue.Empty:
                continue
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
                    if status.stage != self._last_stage:
                        s.info("stage", stage=status.stage, reason=status.reason)
                        self._last_stage = status.stage
            if trajectory_seq is not None:
                s.count("trajectories")


def main(argv: list[str] | None = None) -> int:
    def make_node(configs: tuple[PlannerNodeConfig, PlannerConfig], service: Service, lockstep: bool) -> PlannerNode:
        return PlannerNode(*configs, service, lockstep)

    return run_node("services.planner", __doc__, argv, lambda doc: build(doc, "planner", split_config), make_node)
