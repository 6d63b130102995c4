"""The sim_bridge process: SimWorld on the bus, in realtime or lockstep.

Every control tick k at sim time t_k it publishes the clock and the arm state (seq k), then applies the
JointTorque that answers tick k - torque_delay_ticks (default 1: a tick of command transport delay) for one
control period and steps. In **lockstep** it waits for that answer. In **realtime** it is paced to the wall
clock: it publishes tick k at wall time t_k, steps only at the end of the tick's wall window (t_{k+1} less
STEP_LEAD_NS) so that the driver has the whole window to answer, and applies the newest answer to a tick
<= k - torque_delay_ticks; when the answer to k - torque_delay_ticks itself has not come, that is a
driver deadline miss (counter `realtime_deadline_misses`). The arm's brakes are on before the first
torque and when torques stop for 50 ms. When the loop falls more than SLIP_AFTER_NS behind the wall
clock (the machine stalled it), sim time slips instead of racing through the missed ticks, which the
driver could not answer (counters `realtime_slips`, `realtime_slipped_us`). Frames rendered during the
step go out as CameraFrames; referee outcomes, ball truth every tick, calibrations at start and at 1 Hz
of sim time.

Lockstep (the step order and barrier of runtime/lockstep.py): a frame set captured at t_f acts on the arm
from t_f + decision_latency at the earliest (vision, planning and transport time put back). Before
publishing tick k the bridge waits until the planner has answered (PlannerStatus with obs_seq) every frame
set due at t_k, and publishes beside tick k's ArmState a LockstepTick naming the latest trajectory seq
those answers name; the driver answers tick k only once it holds that trajectory. Zenoh orders messages
per publisher only, so every wait names the sequence number it waits for.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import queue
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import numpy as np

from interfaces import keys
from interfaces.messages import (
    Clock,
    JointTorque,
    LockstepTick,
    PlannerStatus,
    ServeCommand,
)
from runtime.deployment import build
from runtime.lockstep import FrameBarrier, answered_tick
from runtime.service import Service, run_node, set_thread_priority
from sim_bridge.config import SimBridgeConfig

if TYPE_CHECKING:
    from sim_bridge.launcher import Aim, BallState, Launcher
    from sim_bridge.world import FrameSnapshot

CALIBRATION_PERIOD_NS = 1_000_000_000
#: Realtime: with no torque for this long the simulated arm's brakes engage [ns].
BRAKE_AFTER_NS = 50_000_000
#: Realtime: a tick is stepped this long before the end of its wall window [ns] (a step and its
#: messages take about 0.1-0.3 ms), so that the next tick goes out on time.
STEP_LEAD_NS = 300_000
#: Realtime: further behind the wall clock than this, sim time slips instead of catching up [ns].
SLIP_AFTER_NS = 10_000_000


class AnswerTimeoutError(RuntimeError):
    """A lockstep participant did not answer in time."""


class _Inbox:
    """What the bridge receives from other processes, guarded for the Zenoh callback threads."""

    def __init__(self, barrier: FrameBarrier[int]) -> None:
        self.cond = threading.Condition()
        self.torques: dict[int, np.ndarray | None] = {}  # tick seq -> torque, None for the brakes
        self.answered_obs_seq = -1
        self.barrier = barrier  # lockstep: the planner's answers go in here (under `cond`)
        self.serves: deque[ServeCommand] = deque()

    def on_torque(self, _key: str, msg: JointTorque) -> None:
        tau = None if msg.brake else np.asarray(msg.tau)
        with self.cond:
            self.torques[msg.seq] = tau
            self.cond.notify_all()

    def take_answer(self, seq: int) -> tuple[int, np.ndarray | None] | None:
        """Realtime: the newest answer to a tick <= seq, as (tick, torque); answers to older ticks are
        dropped. None when there is none."""
        with self.cond:
            done = [k for k in self.torques if k <= seq]
            if not done:
                return None
            newest = max(done)
            tau = self.torques[newest]
            for k in done:
                del self.torques[k]
            self.torques[newest] = tau  # kept: it stays in force until a newer answer comes
            return newest, tau

    def on_planner_status(self, _key: str, msg: PlannerStatus) -> None:
        if msg.obs_seq is None:
            return
        with self.cond:
            if msg.obs_seq > self.answered_obs_seq:
                self.answered_obs_seq = msg.obs_seq
                self.barrier.answered(msg.obs_seq, msg.trajectory_seq)
            self.cond.notify_all()

    def on_serve(self, _key: str, msg: ServeCommand) -> None:
        with self.cond:
            self.serves.append(msg)


class _NextDraw:
    """The launcher's next serves, drawn in a worker thread while the world steps.

    A playable serve takes about 0.15 s of launch solves (most draws are rejected), some many times that;
    MuJoCo's rollout releases the GIL, so drawing ahead keeps that off the tick loop. `AHEAD` serves are
    kept ready: in realtime the worker runs on the normal scheduler behind the realtime services, and a
    serve that is not ready stalls the ticks. Draws are taken in the order they are made, from the one
    seeded generator, so the serves are the same as drawing on demand.
    """

    AHEAD = 3

    def __init__(self, launcher: Launcher) -> None:
        self._launcher = launcher
        # normal scheduling: a realtime-priority bridge must not let its draws delay the ticks
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="launcher", initializer=set_thread_priority,
                                        initargs=(0,))
        self._next: deque[Future[tuple[BallState, Aim]]] = deque(
            self._pool.submit(launcher.draw) for _ in range(self.AHEAD))

    def take(self) -> tuple[BallState, Aim]:
        drawn = self._next.popleft().result()
        self._next.append(self._pool.submit(self._launcher.draw))
        return drawn

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


class SimBridge:
    """Runs the world on the bus. Construct, then `run()` until stopped or `duration_s` is reached."""

    def __init__(self, config: SimBridgeConfig, service: Service) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        from sim_bridge.launcher import load_serve_file
        from sim_bridge.serving import ServeSchedule
        from sim_bridge.world import SimWorld

        self.config = config
        self.service = service
        self.world = SimWorld(config.world_config(), seed=config.seed)
        self.schedule = ServeSchedule(int(config.serve_period_s * 1e9), int(config.first_serve_s * 1e9), config.balls,
                                      load_serve_file(config.serves_file) if config.serves_file else None)
        self._next_draw = _NextDraw(self.world.launcher)
        self.barrier: FrameBarrier[int] = FrameBarrier(config.decision_latency_ns)  # frame seqs
        self.inbox = _Inbox(self.barrier)
        lockstep = config.mode == "lockstep"
        s = service
        self._pub_clock = s.publisher(keys.CLOCK)
        self._pub_state = s.publisher(keys.SIM_WAM_STATE, block=lockstep)
        self._pub_tick = s.publisher(keys.SIM_LOCKSTEP_TICK, block=True) if lockstep else None
        self._pub_truth = s.publisher(keys.SIM_BALL_TRUTH, block=lockstep)
        self._pub_outcome = s.publisher(keys.SIM_OUTCOME, block=True)
        cams = self.world.config.cameras.names
        self._pub_frame = {c: s.publisher(keys.camera_frame_key(c), block=lockstep) for c in cams}
        self._pub_calib = {c: s.publisher(keys.camera_calibration_key(c), block=True) for c in cams}
        s.subscribe(keys.SIM_WAM_TORQUE, self.inbox.on_torque)
        s.subscribe(keys.PLANNER_STATUS, self.inbox.on_planner_status)
        s.subscribe(keys.SIM_SERVE, self.inbox.on_serve)
        # Frames are rendered in their own thread (MuJoCo releases the GIL while rendering), so a 5-10 ms
        # render never stalls the 2 ms control loop; snapshots keep the picture at its capture time.
        self._snapshots: queue.Queue[FrameSnapshot | None] = queue.Queue()
        self._render_thread = threading.Thread(target=self._render_loop, name="render", daemon=True)
        self._next_calibration_ns = 0
        self._answered_tick = -1  # realtime: the tick whose answer is in force
        self._answered_ns = 0  # realtime: sim time at which that answer was first applied
        # every wait_for participant has answered, so serves may begin (lockstep: the barrier sees to it)
        self._stack_answering = config.mode == "lockstep"

    # ---- the loop --------------------------------------------------------------------------------------
    def run(self) -> None:
        cfg = self.config
        lockstep = cfg.mode == "lockstep"
        end_ns = int(cfg.duration_s * 1e9) if cfg.duration_s > 0 else None
        if cfg.render:
            self._render_thread.start()
        self.service.ready(mode=cfg.mode, seed=cfg.seed, cameras=",".join(self.world.config.cameras.names))
        if lockstep:
            self._wait_for_participants()  # publishes the calibrations: vision waits for them to start
        self._wall_start_ns = time.monotonic_ns()  # realtime: wall time of sim time 0 (moves when time slips)
        while not self.service.stopping.is_set():
            t_k = self.world.time_ns
            if end_ns is not None and t_k >= end_ns:
                break
            self._serve_due(t_k)
            if t_k >= self._next_calibration_ns:
                self._publish_calibrations(t_k)
                self._next_calibration_ns += CALIBRATION_PERIOD_NS
            self._pub_clock.put(Clock(stamp_ns=t_k))
            if lockstep and "planner" in cfg.wait_for:
                self._wait_for_planner(t_k)
            k = self.world.ticks
            arm = self.world.arm_state()  # the ArmState of tick k
            if self._pub_tick is not None:
                self._pub_tick.put(LockstepTick(stamp_ns=t_k, seq=k,
                                                trajectory_seq=self.barrier.required_trajectory_seq))
            self._pub_state.put(arm)
            answered = k - cfg.torque_delay_ticks
            if lockstep and "wam_driver" in cfg.wait_for:
                tick = answered_tick(k, cfg.torque_delay_ticks)
                tau = None if tick is None else self._wait_for_torque(tick)  # brakes until the first answer
            else:
                if not lockstep:
                    self._sleep_until(t_k + self.world.config.control_period_ns - STEP_LEAD_NS)
                tau = self._realtime_torque(answered, t_k)
            result = self.world.step(tau)
            self._publish_step(result)
            if not lockstep:
                self._keep_pace(self.world.time_ns)
        if self._render_thread.is_alive():
            self._snapshots.put(None)
            self._render_thread.join(5.0)
        self._next_draw.close()
        self.service.info("finished", sim_time_s=f"{self.world.time_ns / 1e9:.3f}", ticks=self.world.ticks)

    def _sleep_until(self, t_ns: int) -> None:
        """Realtime: wait for the wall time at which sim time t_ns is due."""
        ahead_ns = self._wall_start_ns + t_ns - time.monotonic_ns()
        if ahead_ns > 0:
            time.sleep(ahead_ns / 1e9)

    def _keep_pace(self, t_ns: int) -> None:
        """Realtime, after a step to sim time t_ns: count a late tick, and let sim time slip when the loop is
        so far behind that catching up would step many ticks the driver never saw."""
        behind_ns = time.monotonic_ns() - (self._wall_start_ns + t_ns)
        if behind_ns > self.world.config.control_period_ns:  # the next tick goes out a whole period late
            self.service.count("realtime_ticks_late")
        if behind_ns > SLIP_AFTER_NS:
            self._wall_start_ns += behind_ns
            self.service.count("realtime_slips")
            self.service.count("realtime_slipped_us", behind_ns // 1000)

    def _realtime_torque(self, answered: int, t_k: int) -> np.ndarray | None:
        """Realtime: the newest torque answering a tick <= `answered`, or None (the arm's brakes) before the
        first one and when torques have stopped for BRAKE_AFTER_NS: the simulated WAM idles like the real
        one when nobody commands it."""
        answer = self.inbox.take_answer(answered)
        if answer is not None and answer[0] > self._answered_tick:
            self._answered_tick, self._answered_ns = answer[0], t_k
        if self._answered_tick >= 0 and self._answered_tick < answered:
            self.service.count("realtime_deadline_misses")  # the answer to tick `answered` is not here
        if answer is None or answer[1] is None or t_k - self._answered_ns > BRAKE_AFTER_NS:
            return None  # brakes: none yet, the driver asked for them, or it went quiet
        return answer[1]

    def _serve_due(self, t_k: int) -> None:
        with self.inbox.cond:
            commands = [c for c in self.inbox.serves if c.stamp_ns <= t_k]
            for c in commands:
                self.inbox.serves.remove(c)
        from sim_bridge.launcher import BallState

        for cmd in commands:
            if cmd.mode == "launcher":
                state, aim = self._next_draw.take()
                self.world.serve(state, ball_id=cmd.ball_id, aim=aim)
            else:
                self.world.serve(BallState(tuple(cmd.p0_WB), tuple(cmd.v0_WB), tuple(cmd.w0_WB)), ball_id=cmd.ball_id)
            self.service.info("serve", ball_id=cmd.ball_id, mode=cmd.mode)
        if not self._stack_answering:
            self._stack_answering = self._participants_answer()
            if not self._stack_answering:
                self.schedule.delay_first(t_k)
            else:
                self.service.info("the stack answers: serving", sim_time_s=f"{t_k / 1e9:.3f}")
        serve = self.schedule.due(t_k)
        if serve is not None:
            state, aim = (serve.state, None) if serve.state is not None else self._next_draw.take()
            ball_id, aim = self.world.serve(state, aim=aim)
            target = f"({aim.bounce_target_W[0]:+.2f}, {aim.bounce_target_W[1]:+.2f})" if aim else "replay"
            self.service.info("serve", ball_id=ball_id, target=target)

    def _participants_answer(self) -> bool:
        """Realtime: whether every `wait_for` participant has answered once."""
        answered = {"wam_driver": self._answered_tick >= 0, "planner": self.inbox.answered_obs_seq >= 0}
        return all(answered[who] for who in self.config.wait_for)

    def _render_loop(self) -> None:
        from sim_bridge.world import CameraRenderer

        set_thread_priority(0)  # frames are not worth a late tick; GL's own threads start from here
        renderer = CameraRenderer(self.world.model, self.world.config.cameras)
        try:
            while (snapshot := self._snapshots.get()) is not None:
                if self.config.mode != "lockstep":
                    # realtime: a frame rendered late is worth nothing; render the newest, drop the rest
                    while not self._snapshots.empty():
                        newer = self._snapshots.get()
                        if newer is None:
                            return
                        snapshot = newer
                        self.service.count("realtime_frames_dropped")
                for frame in renderer.render(snapshot):
                    self._pub_frame[frame.camera].put(frame)
        except Exception as exc:  # a dead render thread must be loud, not a silent stop of the frames
            self.service.log.exception("render thread failed", extra={"fields": {"error": repr(exc)}})
            self.service.count("render_errors")
        finally:
            renderer.close()

    def _publish_step(self, result: Any) -> None:
        for snapshot in result.snapshots:
            self._snapshots.put(snapshot)
            self.barrier.captured(snapshot.seq, snapshot.stamp_ns)
        for o in result.outcomes:
            self._pub_outcome.put(o)
            self.service.info("outcome", ball_id=o.ball_id, outcome=o.outcome)
        self._pub_truth.put(self.world.ball_truth())

    def _publish_calibrations(self, t_k: int) -> None:
        for cam, pub in self._pub_calib.items():
            pub.put(dataclasses.replace(self.world.calibration(cam), stamp_ns=t_k))

    # ---- lockstep waits --------------------------------------------------------------------------------
    def _wait(self, ready: Any, what: str, counter: str) -> None:
        """Block until `ready()`; the wall time spent waiting adds to the counter `counter` [us], which
        tells where a lockstep run's time goes (`tt bench` reports it)."""
        start = time.monotonic()
        deadline = start + self.config.answer_timeout_s
        with self.inbox.cond:
            while not ready():
                if self.service.stopping.is_set():
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AnswerTimeoutError(f"no answer from {what} within {self.config.answer_timeout_s} s")
                self.inbox.cond.wait(min(remaining, 0.1))
        self.service.count(counter, round((time.monotonic() - start) * 1e6))

    def _wait_for_participants(self) -> None:
        """Lockstep starts only when every participant is alive and listening: a lost first tick would
        stall the run."""
        deadline = time.monotonic() + self.config.startup_timeout_s
        listening = {"wam_driver": [self._pub_state, self._pub_tick], "planner": [next(iter(self._pub_frame.values()))]}
        next_calibration = time.monotonic() + 1.0
        for who in self.config.wait_for:
            while not (self.service.is_alive(who, 0.5) and all(p.has_subscribers() for p in listening[who])):
                if time.monotonic() > next_calibration:  # republish: late subscribers need them
                    self._publish_calibrations(0)
                    next_calibration = time.monotonic() + 1.0
                if self.service.stopping.is_set():
                    return
                if time.monotonic() > deadline:
                    raise AnswerTimeoutError(f"lockstep participant {who} is not on the bus after "
                                             f"{self.config.startup_timeout_s} s")
                time.sleep(0.05)
            self.service.info("participant ready", service=who)

    def _wait_for_torque(self, seq: int) -> np.ndarray | None:
        """The answer to tick seq: a torque, or None when the driver asks for the brakes."""
        self._wait(lambda: seq in self.inbox.torques, f"wam_driver for tick {seq}", "lockstep_wait_driver_us")
        with self.inbox.cond:
            tau = self.inbox.torques.pop(seq, None)
        return tau

    def _wait_for_planner(self, t_k: int) -> None:
        """Lockstep step 1 (runtime/lockstep.py): the planner has answered every frame set due at t_k."""
        due = self.barrier.due(t_k)
        if not due:
            return
        last = due[-1]
        self._wait(lambda: self.inbox.answered_obs_seq >= last, f"planner for frame set {last}",
                   "lockstep_wait_planner_us")
        self.barrier.take_due(t_k)
        with self.inbox.cond:
            self.barrier.settle(last)


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, help="override sim_bridge.seed")
    parser.add_argument("--duration", type=float, help="override sim_bridge.duration_s [s]")
    parser.add_argument("--serves", help="override sim_bridge.serves_file (docs/serves.md)")
    parser.add_argument("--serve-protocol", choices=("playable", "whole_court"),
                        help="override sim_bridge.serve_protocol")


def _config(doc: dict[str, Any], args: argparse.Namespace) -> SimBridgeConfig:
    table = dict(doc.get("sim_bridge", {}))
    for key, value in (("mode", args.run_mode), ("seed", args.seed), ("duration_s", args.duration),
                       ("serves_file", args.serves), ("serve_protocol", args.serve_protocol)):
        if value is not None:
            table[key] = value
    return build({"sim_bridge": table, "_path": doc["_path"]}, "sim_bridge", SimBridgeConfig.from_toml)


def main(argv: list[str] | None = None) -> int:
    return run_node("sim_bridge", "The simulated world on the bus.", argv, _config,
                    lambda config, service, _lockstep: SimBridge(config, service), errors=(AnswerTimeoutError,),
                    add_arguments=_arguments)
