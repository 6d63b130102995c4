"""The sim_bridge process: SimWorld on the bus, in realtime or lockstep.

Every control tick k at sim time t_k it publishes the clock and the arm state (seq k), then applies the
JointTorque that answers tick k - torque_delay_ticks (default 1: a tick of command transport delay) for one
control period and steps. In **lockstep** it waits for that answer. In **realtime** it is paced to the wall
clock: it publishes tick k at wall time t_k, steps only at the end of the tick's wall window (t_{k+1} less
STEP_LEAD_NS) so that the driver has the whole window to answer (when the loop runs late, still
MIN_ANSWER_WINDOW_NS after the state went out), and applies the newest answer to a tick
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

Faults (docs/architecture.md, "Faults"): the bridge watches the liveliness tokens of the other services of
its profile. A lockstep participant whose token goes is not waited for from that moment; one that is alive
but does not answer within answer_timeout_s is named (the driver; for a frame set, the planner, or vision
when the planner is there and has nothing to answer) and then not waited for either. Without the driver
the world brakes the arm itself (tau = None, as a WAM's pucks do without their controller) and steps on;
without the planner or vision it steps on without their answers. A participant counts again once it
answers (a restarted process, or a silent one that wakes up), from its first answer on. Who is missing and
what was done goes out as a SimStatus on tt/sim/status at 1 Hz of sim time and on every change, and once
in the log.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import multiprocessing
import os
import queue
import signal
import threading
import time
from collections import Counter, deque
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from interfaces import graph, keys
from interfaces.codec import FlatCodec
from interfaces.messages import (
    TRUTH_BATCH_TICKS,
    ArmState,
    BallTruth,
    BallTruthBatch,
    Clock,
    JointTorque,
    LockstepTick,
    PlannerStatus,
    ServeCommand,
    SimStatus,
)
from runtime.deployment import ConfigError, build, realtime_priority
from runtime.lockstep import FrameBarrier, answered_tick
from runtime.service import Service, run_node, set_thread_priority
from sim_bridge.config import SimBridgeConfig

if TYPE_CHECKING:
    from sim_bridge.launcher import Aim, BallState, Launcher
    from sim_bridge.world import FrameSnapshot, WorldConfig

CALIBRATION_PERIOD_NS = 1_000_000_000
#: The two messages of every tick, packed from their values (the same bytes as encoding the message).
ARM_STATE, BALL_TRUTH, JOINT_TORQUE = FlatCodec(ArmState), FlatCodec(BallTruth), FlatCodec(JointTorque)
#: Realtime: with no torque for this long the simulated arm's brakes engage [ns].
BRAKE_AFTER_NS = 50_000_000
#: Realtime: a tick is stepped this long before the end of its wall window [ns] (a step and its
#: messages take about 0.1-0.3 ms), so that the next tick goes out on time.
STEP_LEAD_NS = 300_000
#: Realtime: further behind the wall clock than this, sim time slips instead of catching up [ns].
SLIP_AFTER_NS = 10_000_000
#: Realtime: a world loop that runs late (the machine kept it from a core: on a 2-core VM a bare SCHED_FIFO
#: thread wakes 2.5-10 ms late several times a minute, benchmarks/timer_jitter.py) catches up, but it steps
#: a tick no sooner than this after that tick's state went out [ns], so that the driver keeps a window to
#: answer in while the world catches up (about 0.6 ms a tick). Without it the ticks just after a late one
#: came with no time to answer at all: half of the deadline misses counted against the driver were the
#: world's own lateness.
MIN_ANSWER_WINDOW_NS = 1_000_000
#: ... while the tick's state went out at most this late [ns]. Further behind, the loop catches up at full
#: speed as it did before, or it would drift into a slip (SLIP_AFTER_NS): without SCHED_FIFO the loop is
#: that late often, and a window at every tick turned 2 slips a minute into 100.
WINDOW_WHILE_LATE_NS = 5_000_000


def realtime_step_at(t_k: int, sent_ns: int, period_ns: int) -> int:
    """Realtime: the sim time [ns] at whose wall time tick k (sim time t_k) is stepped, its state having gone
    out at sim-time-equivalent `sent_ns`: the end of the tick's wall window less STEP_LEAD_NS, or, when the
    loop is late (by at most WINDOW_WHILE_LATE_NS), MIN_ANSWER_WINDOW_NS after the state went out."""
    on_time = t_k + period_ns - STEP_LEAD_NS
    if sent_ns - t_k > WINDOW_WHILE_LATE_NS:
        return on_time  # far behind: step now and catch up
    return max(on_time, sent_ns + MIN_ANSWER_WINDOW_NS)


#: The services whose liveliness tokens the bridge watches: every other service of its profile.
WATCHED: tuple[str, ...] = tuple(s.name for s in graph.services_in("sim") if s.name != graph.SIM_BRIDGE.name)
#: Without a liveliness subscriber (a test's session): wall time between two looks at the tokens [s]; a
#: token is gone after two looks without it.
ALIVE_POLL_S = 0.02
#: Lockstep: when a service the driver depends on goes, the world waits this long [s] (wall) before the next
#: tick, so that the driver, which watches the same tokens, brakes from about the same tick of sim time.
LOSS_GRACE_S = 0.2
#: A SimStatus goes out at this period of sim time, and on every change [ns].
STATUS_PERIOD_NS = 1_000_000_000
#: The counters a SimStatus carries.
STATUS_COUNTERS = ("participants_lost", "participants_back", "answer_timeouts", "ticks_braked_without_driver",
                   "frame_sets_not_waited_for")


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
        self.newest_torque_seq = -1  # the newest tick the driver answered
        self.planner_idle_s = 0.0  # wall time (monotonic) of the planner's last "no observation" status [s]
        self.alive: frozenset[str] | None = None  # the WATCHED services holding their token (None: not looked yet)
        self._absent_looks: Counter[str] = Counter()

    def on_torque(self, _key: str, msg: Any) -> None:
        """A JointTorque, or its values (FlatCodec(JointTorque).unpack: the same fields, tau a list)."""
        tau = None if msg.brake else np.asarray(msg.tau)
        with self.cond:
            self.torques[msg.seq] = tau
            self.newest_torque_seq = max(self.newest_torque_seq, msg.seq)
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
        if msg.obs_seq is None:  # the planner, alive, has had no observation to answer for a while
            with self.cond:
                self.planner_idle_s = time.monotonic()
            return
        with self.cond:
            if msg.obs_seq > self.answered_obs_seq:
                self.answered_obs_seq = msg.obs_seq
                self.barrier.answered(msg.obs_seq, msg.trajectory_seq)
            self.cond.notify_all()

    def on_serve(self, _key: str, msg: ServeCommand) -> None:
        with self.cond:
            self.serves.append(msg)

    def on_token(self, name: str, present: bool) -> None:
        """A liveliness token appeared or went (the push subscriber): taken at once."""
        if name not in WATCHED:
            return
        with self.cond:
            if present:
                self._absent_looks[name] = 0
            before = self.alive or frozenset()
            alive = before | {name} if present else before - {name}
            if self.alive is None or alive != self.alive:
                self.alive = alive
                self.cond.notify_all()

    def looked(self, present: set[str]) -> bool:
        """One look at the liveliness tokens (`present`: whose are there). A service is alive at once when
        its token is there, and gone after two looks without it (one empty reply must not stop a lockstep
        wait). True when `alive` changed."""
        with self.cond:
            for name in WATCHED:
                self._absent_looks[name] = 0 if name in present else self._absent_looks[name] + 1
            before = self.alive
            self.alive = frozenset(n for n in WATCHED if n in present or (
                before is not None and n in before and self._absent_looks[n] < 2))
            if self.alive != before:
                self.cond.notify_all()
            return self.alive != before


class TruthBatcher:
    """Gathers the ball truth of consecutive ticks into BallTruthBatch messages (tt/sim/ball/truth_batch, the
    message's rules): `add` each tick's values, `flush` at the end of the run."""

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        self._rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._first: tuple[int, int, bool] | None = None  # (stamp_ns, ball_id, in_play) of the batch's first tick
        self._last_ball: tuple[int, bool] | None = None  # (ball_id, in_play) of the tick before

    def add(self, stamp_ns: int, ball_id: int, p_WB: np.ndarray, v_WB: np.ndarray, w_WB: np.ndarray,
            in_play: bool) -> list[BallTruthBatch]:
        """One tick's BallTruth values (world.ball_truth_values); returns the batches it completes, oldest first."""
        done = []
        first = self._first
        if first is not None and ((ball_id, in_play) != first[1:]
                                  or stamp_ns != first[0] + len(self._rows) * self.period_ns):
            done += self.flush()
        served = in_play and self._last_ball != (ball_id, True)  # the first tick of a ball in play
        self._last_ball = (ball_id, in_play)
        if self._first is None:
            self._first = (stamp_ns, ball_id, in_play)
        self._rows.append((p_WB, v_WB, w_WB))
        if served or len(self._rows) == TRUTH_BATCH_TICKS:
            done += self.flush()
        return done

    def flush(self) -> list[BallTruthBatch]:
        """The batch gathered so far, if any."""
        if self._first is None:
            return []
        (stamp_ns, ball_id, in_play), n = self._first, len(self._rows)
        arrays = np.zeros((3, TRUTH_BATCH_TICKS, 3))
        arrays[:, :n] = np.array(self._rows).transpose(1, 0, 2)
        self._first, self._rows = None, []
        return [BallTruthBatch(stamp_ns=stamp_ns, period_ns=self.period_ns, count=n, ball_id=ball_id,
                               in_play=in_play, p_WB=arrays[0], v_WB=arrays[1], w_WB=arrays[2])]


def name_os_thread(name: str) -> None:
    """Name the calling thread for the OS too (top -H, /proc/PID/task/TID/comm; 15 bytes at most), so that
    its CPU can be told from the other threads' (Python's names stay inside Python)."""
    with contextlib.suppress(OSError, AttributeError):  # not Linux: a name is only a convenience
        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME


#: The draw process's launcher (set by `_start_draw_process`, in that process only).
_DRAW_LAUNCHER: Launcher | None = None


def _start_draw_process(world_config: WorldConfig, seed: int, bridge_pid: int) -> None:
    """In the draw process, before its first draw: end with the bridge (PR_SET_PDEATHSIG, even when the
    bridge is killed), a name for top, and the launcher the world would have built.

    The signal only comes for a death after prctl: a bridge killed while this process was still starting
    (its imports take a second) has already left it to init, so it exits here instead of waiting forever
    for a draw (its own copy of the pool's queue keeps that pipe open)."""
    global _DRAW_LAUNCHER
    from sim_bridge.world import make_launcher

    with contextlib.suppress(OSError, AttributeError):  # not Linux: the pool's pipe still ends it
        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != bridge_pid:
        os._exit(0)  # the bridge died before prctl: no signal will come
    name_os_thread("sim-launcher")
    _DRAW_LAUNCHER = make_launcher(world_config, seed)


def _draw_in_process() -> tuple[BallState, Aim]:
    assert _DRAW_LAUNCHER is not None, "not the draw process"
    return _DRAW_LAUNCHER.draw()


class DrawProcessError(RuntimeError):
    """The launcher's draw process is gone (killed, or out of memory)."""


class _NextDraw:
    """The launcher's next serves, drawn ahead in a process of their own while the world steps.

    A playable serve takes about 0.05 s of CPU (launch solves, most draws rejected), some many times that.
    A process, not a thread: part of a draw is Python under the GIL, and a drawing thread on the normal
    scheduler, holding the GIL, kept the realtime world loop waiting for as long as four SCHED_FIFO
    processes kept that thread off the cores (priority inversion). Traced on two cores, half of the
    world loop's late ticks (3-5 ms late) and of the driver deadline misses fell inside a draw, which covers
    a tenth of the time. The process runs on the normal scheduler and holds nothing the world loop needs.

    The process builds the world's own launcher (`make_launcher`, same config and seed) and is the only one
    that draws from it, one draw after another in the order asked, so the serves are the same as drawing on
    demand in the world. `AHEAD` serves are kept ready: a serve that is not ready stalls the ticks.
    """

    AHEAD = 3

    def __init__(self, world_config: WorldConfig, seed: int) -> None:
        self._pool: ProcessPoolExecutor
        self._next: deque[Future[tuple[BallState, Aim]]] = deque()
        failed: list[BaseException] = []

        def start() -> None:
            """The process and the pool's own thread start from here and inherit this thread's scheduler:
            the normal one, not the world loop's SCHED_FIFO (on a realtime priority the process's start-up,
            a second of imports, would compete with the services' realtime threads)."""
            try:
                set_thread_priority(0)
                # spawn, not fork: the bridge already runs Zenoh's threads, which a forked child would lack
                self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_start_draw_process,
                                                 initargs=(world_config, seed, os.getpid()))
                self._next.extend(self._pool.submit(_draw_in_process) for _ in range(self.AHEAD))
            except BaseException as exc:  # noqa: BLE001 -- raised again in the constructing thread
                failed.append(exc)

        starter = threading.Thread(target=start, name="launcher-start")
        starter.start()
        starter.join()
        if failed:
            raise failed[0]

    def take(self) -> tuple[BallState, Aim]:
        try:
            drawn = self._next.popleft().result()
            self._next.append(self._pool.submit(_draw_in_process))
        except BrokenProcessPool as exc:
            raise DrawProcessError(f"the launcher's draw process ended unexpectedly ({exc}); no more serves "
                                   "can be drawn") from exc
        return drawn

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class SimBridge:
    """Runs the world on the bus. Construct, then `run()` until stopped or `duration_s` is reached."""

    def __init__(self, config: SimBridgeConfig, service: Service) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        from sim_bridge.launcher import load_serve_file
        from sim_bridge.serving import ServeSchedule
        from sim_bridge.world import SimWorld

        self.config = config
        self.service = service
        world_config = config.world_config()
        self.world = SimWorld(world_config, seed=config.seed)
        self.schedule = ServeSchedule(int(config.serve_period_s * 1e9), int(config.first_serve_s * 1e9), config.balls,
                                      load_serve_file(config.serves_file) if config.serves_file else None)
        self._next_draw = _NextDraw(world_config, config.seed)
        self.barrier: FrameBarrier[int] = FrameBarrier(config.decision_latency_ns)  # frame seqs
        self.inbox = _Inbox(self.barrier)
        lockstep = config.mode == "lockstep"
        s = service
        # lockstep: nothing the world publishes per tick is dropped under load (the clock was the one on
        # Zenoh's DROP there, the likely cause of a recording on a busy CI machine that missed one)
        self._pub_clock = s.publisher(keys.CLOCK, block=lockstep)
        self._pub_state = s.publisher(keys.SIM_WAM_STATE, block=lockstep)
        self._pub_tick = s.publisher(keys.SIM_LOCKSTEP_TICK, block=True) if lockstep else None
        self._pub_truth = s.publisher(keys.SIM_BALL_TRUTH, block=lockstep)
        self._pub_truth_batch = s.publisher(keys.SIM_BALL_TRUTH_BATCH, block=lockstep)
        self._truth_batcher = TruthBatcher(self.world.config.control_period_ns)
        self._pub_outcome = s.publisher(keys.SIM_OUTCOME, block=True)
        cams = self.world.config.cameras.names
        self._pub_frame = {c: s.publisher(keys.camera_frame_key(c), block=lockstep) for c in cams}
        self._pub_calib = {c: s.publisher(keys.camera_calibration_key(c), block=True) for c in cams}
        self._pub_status = s.publisher(keys.SIM_STATUS, block=True)
        # the driver's answer to every tick (500 Hz): decoded to its values and taken in on the network thread
        # that received it, without a hand-over to a callback thread per message
        s.subscribe(keys.SIM_WAM_TORQUE, self.inbox.on_torque, direct=True, decoder=JOINT_TORQUE.unpack)
        s.subscribe(keys.PLANNER_STATUS, self.inbox.on_planner_status)
        s.subscribe(keys.SIM_SERVE, self.inbox.on_serve)
        if config.pucks_dir:  # the arm also as simulated WAM pucks on a CAN bus (sim_bridge/pucks.py)
            from sim_bridge.pucks import expose_arm

            self._pub_state = expose_arm(config.pucks_dir, self._pub_state, self.inbox.on_torque, lockstep, s.log)
        # Frames are rendered in their own thread (MuJoCo releases the GIL while rendering), so a 4 ms
        # render never stalls the 2 ms control loop; snapshots keep the picture at its capture time. In
        # realtime the thread runs on SCHED_FIFO below the main loop (config.render_priority), so that the
        # frame sets are rendered at 60 Hz on a busy machine without delaying a tick.
        self._snapshots: queue.Queue[FrameSnapshot | None] = queue.Queue()
        self._render_thread = threading.Thread(target=self._render_loop, name="render", daemon=True)
        self._renderer_ready = threading.Event()  # its GL context is made: frame sets from now on are rendered
        self._next_calibration_ns = 0
        self._answered_tick = -1  # realtime: the tick whose answer is in force
        self._answered_ns = 0  # realtime: sim time at which that answer was first applied
        # every wait_for participant has answered, so serves may begin (lockstep: the barrier sees to it)
        self._stack_answering = config.mode == "lockstep"
        # faults (the module's docstring): who is missing since when [sim ns], and why
        self._watch_thread = threading.Thread(target=self._watch_alive, name="alive-watch", daemon=True)
        self._token_subscriber: Any = None
        self._seen_alive: frozenset[str] | None = None  # inbox.alive as last taken in
        self._ever_alive: set[str] = set()
        self._gone: dict[str, int] = {}  # service -> sim time its token went (or since start, never seen)
        self._silent: dict[str, int] = {}  # service -> sim time it was found alive but not answering
        self._why: dict[str, str] = {}
        self._back_ns: dict[str, int] = {}  # service -> sim time its token came back
        self._away: dict[str, int] = {}  # lockstep participant not waited for -> its newest answer then
        self._driver_from_tick = 0  # lockstep: the first tick whose answer is waited for (after a return)
        self._trajectory_floor = -1  # LockstepTick names no trajectory <= this (a returned driver lacks them)
        self._next_status_ns = 0
        self._newest_frame_seq = -1  # the newest frame set captured
        self.epoch = 0  # set as the run begins (run())

    # ---- the loop --------------------------------------------------------------------------------------
    def run(self) -> None:
        cfg = self.config
        lockstep = cfg.mode == "lockstep"
        end_ns = int(cfg.duration_s * 1e9) if cfg.duration_s > 0 else None
        if cfg.render:
            self._render_thread.start()
            self._renderer_ready.wait(30.0)  # the GL context's start (~0.1 s) must not drop the first frame sets
        self._watch_thread.start()
        self.service.ready(mode=cfg.mode, seed=cfg.seed, cameras=",".join(self.world.config.cameras.names))
        if lockstep:
            self._wait_for_participants()  # publishes the calibrations: vision waits for them to start
        self._wall_start_ns = time.monotonic_ns()  # realtime: wall time of sim time 0 (moves when time slips)
        self.epoch = time.time_ns()  # ArmState.epoch: this run of the world; a restarted sim_bridge is a new epoch
        while not self.service.stopping.is_set():
            t_k = self.world.time_ns
            if end_ns is not None and t_k >= end_ns:
                break
            self._serve_due(t_k)
            if t_k >= self._next_calibration_ns:
                self._publish_calibrations(t_k)
                self._next_calibration_ns += CALIBRATION_PERIOD_NS
            self._check_presence(t_k)
            if t_k >= self._next_status_ns:
                self._publish_status(t_k)
            self._pub_clock.put(Clock(stamp_ns=t_k))
            if lockstep and "planner" in cfg.wait_for:
                self._wait_for_planner(t_k)
            k = self.world.ticks
            if self._pub_tick is not None:
                self._pub_tick.put(LockstepTick(stamp_ns=t_k, seq=k, trajectory_seq=self._named_trajectory()))
            self._pub_state.put_packed(ARM_STATE, *self.world.arm_state_values(self.epoch))  # the ArmState of tick k
            sent_ns = time.monotonic_ns() - self._wall_start_ns  # realtime: its sim-time equivalent
            answered = k - cfg.torque_delay_ticks
            if lockstep and "wam_driver" in cfg.wait_for:
                tick = answered_tick(k, cfg.torque_delay_ticks)
                tau = None if tick is None else self._lockstep_torque(tick)  # brakes until the first answer
            else:
                if not lockstep:
                    self._sleep_until(realtime_step_at(t_k, sent_ns, self.world.config.control_period_ns))
                tau = self._realtime_torque(answered, t_k)
                if "wam_driver" in self._gone:  # the driver is dead: brake now, not after BRAKE_AFTER_NS
                    tau = None
                    self.service.count("ticks_braked_without_driver")
            result = self.world.step(tau)
            self._publish_step(result)
            if not lockstep:
                self._keep_pace(self.world.time_ns)
        for batch in self._truth_batcher.flush():  # the run's last ticks
            self._pub_truth_batch.put(batch)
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
        commands: list[ServeCommand] = []
        if self.inbox.serves:  # nearly every tick has none: no lock taken (a deque's length is read atomically)
            with self.inbox.cond:
                commands = [c for c in self.inbox.serves if c.stamp_ns <= t_k]
                for c in commands:
                    self.inbox.serves.remove(c)
        for cmd in commands:
            from sim_bridge.launcher import BallState, check_serve

            if cmd.mode == "launcher":
                state, aim = self._next_draw.take()
                self.world.serve(state, ball_id=cmd.ball_id, aim=aim)
            else:
                state = BallState(tuple(cmd.p0_WB), tuple(cmd.v0_WB), tuple(cmd.w0_WB))
                try:  # a finite but absurd serve (1e6 m/s, outside the hall) is refused like a serve file's
                    check_serve(state, f"{keys.SIM_SERVE} ball {cmd.ball_id}")
                except ValueError as exc:
                    self.service.count("serves_refused")
                    self.service.warning_limited("serves_refused", "serve refused", reason=str(exc))
                    continue
                self.world.serve(state, ball_id=cmd.ball_id)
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

        name_os_thread("sim-render")
        self._set_render_priority()
        renderer = None
        try:
            renderer = CameraRenderer(self.world.model, self.config.camera_config(self.config.mode))
            self._renderer_ready.set()
            while (snapshot := self._snapshots.get()) is not None:
                if self.config.mode != "lockstep":
                    # realtime: a frame rendered late is worth nothing; render the newest, drop the rest
                    while not self._snapshots.empty():
                        newer = self._snapshots.get()
                        if newer is None:
                            return
                        snapshot = newer
                        self.service.count("realtime_frames_dropped")
                for frame in renderer.render_each(snapshot):  # each published before the next camera renders
                    self._pub_frame[frame.camera].put(frame)
        except Exception as exc:  # a dead render thread must be loud, not a silent stop of the frames
            self.service.log.exception("render thread failed", extra={"fields": {"error": repr(exc)}})
            self.service.count("render_errors")
        finally:
            self._renderer_ready.set()
            if renderer is not None:
                renderer.close()

    def _set_render_priority(self) -> None:
        """The render thread's scheduler (config.render_priority; GL's own threads, if any, start from here).
        Realtime: SCHED_FIFO below every service's main loop, so that the frame sets of 60 Hz get a core when
        they need it (on the normal scheduler they starved behind four SCHED_FIFO processes) but never
        delay a tick. Lockstep: the normal scheduler, as the whole process (every frame set is rendered
        anyway, and waited for)."""
        priority = self.config.render_priority if self.config.mode == "realtime" else 0
        refusal = set_thread_priority(priority)
        if priority > 0:
            (self.service.warning if refusal else self.service.info)(
                f"render thread: realtime priority {priority} "
                + (f"refused ({refusal}); on the normal scheduler" if refusal else "on"))

    def _publish_step(self, result: Any) -> None:
        for snapshot in result.snapshots:
            self._snapshots.put(snapshot)
            self.barrier.captured(snapshot.seq, snapshot.stamp_ns)
            self._newest_frame_seq = snapshot.seq
        for o in result.outcomes:
            self._pub_outcome.put(o)
            self.service.info("outcome", ball_id=o.ball_id, outcome=o.outcome)
        truth = self.world.ball_truth_values()
        self._pub_truth.put_packed(BALL_TRUTH, *truth)
        if self._pub_truth_batch.wanted():  # nobody listening (tt up alone): no batching work every tick
            for batch in self._truth_batcher.add(*truth):
                self._pub_truth_batch.put(batch)

    def _publish_calibrations(self, t_k: int) -> None:
        for cam, pub in self._pub_calib.items():
            pub.put(dataclasses.replace(self.world.calibration(cam), stamp_ns=t_k))

    # ---- who is there (faults) ------------------------------------------------------------------------
    def _watch_alive(self) -> None:
        """Watch the liveliness tokens: a subscriber (a token goes within milliseconds of its process's end,
        kill -9 included), or, on a session without one, a look every ALIVE_POLL_S."""
        declare = getattr(self.service.session.liveliness(), "declare_subscriber", None)
        if declare is not None:
            def on_token(sample: Any) -> None:
                self.inbox.on_token(str(sample.key_expr).rsplit("/", 1)[-1], sample.kind != zenoh.SampleKind.DELETE)

            self._look()  # the tokens there now, before any change
            self._token_subscriber = declare(keys.ALIVE, on_token, history=True)
            return
        while not self.service.stopping.is_set():
            self._look()
            self.service.stopping.wait(ALIVE_POLL_S)

    def _look(self) -> None:
        """One look at the liveliness tokens (one query for all of them)."""
        try:
            replies = self.service.session.liveliness().get(keys.ALIVE, timeout=1.0)
            present = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
        except Exception as exc:  # the session is closing, or a broken reply: look again
            if not self.service.stopping.is_set():
                self.service.count("alive_watch_errors")
                self.service.log.debug("liveliness look failed", extra={"fields": {"error": repr(exc)}})
            return
        self.inbox.looked(present)

    def _participant(self, service: str) -> str:
        """The lockstep participant whose answers depend on `service` (vision answers through the planner)."""
        return "planner" if service == "vision" else service

    def _newest_asked(self) -> dict[str, int]:
        """What each participant has been asked so far: the newest tick out, the newest frame set captured.
        One that stopped counting counts again once it answers something newer than this was then: it has
        caught up, and answers every later one in order."""
        return {"wam_driver": self.world.ticks - 1, "planner": self._newest_frame_seq}

    def _stop_waiting(self, participant: str) -> None:
        if participant in self.config.wait_for and participant not in self._away:
            self._away[participant] = self._newest_asked()[participant]

    def _check_presence(self, t_ns: int) -> None:
        """Take in what the token watch saw and whether a participant that was not waited for answers again;
        log, count and report (SimStatus) every change once."""
        inbox = self.inbox
        with inbox.cond:
            alive = inbox.alive
            marks = {"wam_driver": inbox.newest_torque_seq, "planner": inbox.answered_obs_seq}
        changed = grace = False
        if alive is not self._seen_alive and alive is not None:
            self._seen_alive = alive
            for who in WATCHED:
                if who not in alive and who not in self._gone:
                    changed = True
                    self._gone[who] = t_ns
                    if who in self._ever_alive:
                        self._why[who] = "left the bus (its liveliness token went)"
                        self.service.count("participants_lost")
                    else:
                        self._why[who] = "is not on the bus"
                    if who == "wam_driver":
                        self._why[who] += ": the arm is on its brakes"
                    (self.service.warning if who in self._ever_alive else self.service.info)(
                        f"{who} {self._why[who]}", sim_time_s=f"{t_ns / 1e9:.3f}")
                    self._stop_waiting(self._participant(who))
                    grace = grace or (who in self._ever_alive and who != "wam_driver" and self.config.mode == "lockstep"
                                      and "wam_driver" in self.config.wait_for and "wam_driver" not in self._away)
                elif who in alive and (who in self._gone or who not in self._ever_alive):
                    changed = True
                    if who in self._gone and who in self._ever_alive:
                        self.service.count("participants_back")
                        self.service.info(f"{who} is back on the bus", sim_time_s=f"{t_ns / 1e9:.3f}")
                        if self._participant(who) in self._away:  # from what is asked from now on
                            self._away[self._participant(who)] = self._newest_asked()[self._participant(who)]
                            self._back_ns[who] = t_ns
                        if who == "planner":  # a new planner numbers its trajectories anew
                            with inbox.cond:
                                self.barrier.forget_trajectories()
                            self._trajectory_floor = -1
                    self._gone.pop(who, None)
                    self._silent.pop(who, None)
                    self._why[who] = "is back on the bus; not waited for until it answers"
                    if who not in self._back_ns:
                        self._why.pop(who)
                if who in alive:
                    self._ever_alive.add(who)
        for participant, mark in list(self._away.items()):
            needs = ("wam_driver",) if participant == "wam_driver" else ("planner", "vision")
            if marks[participant] <= mark or any(n in self._gone for n in needs):
                continue
            changed = True
            del self._away[participant]
            for n in needs:
                self._silent.pop(n, None)
                self._why.pop(n, None)
                self._back_ns.pop(n, None)
            if participant == "wam_driver":
                with inbox.cond:  # its first answer since: from that tick on it answers every tick
                    self._driver_from_tick = min((q for q in inbox.torques if q > mark), default=marks[participant])
                self.service.info("wam_driver answers again: waiting for it from tick", tick=self._driver_from_tick)
            else:
                self.service.info("planner answers again: waiting for it from frame set", frame_set=marks[participant])
        if changed:
            self._publish_status(t_ns)
        if grace:  # the driver brakes for it too: let it see the loss before the next tick goes out
            self.service.stopping.wait(LOSS_GRACE_S)

    def _named_trajectory(self) -> int | None:
        """Lockstep: the trajectory seq tick k names to the driver (see `_trajectory_floor`)."""
        seq = self.barrier.required_trajectory_seq
        if "wam_driver" in self._gone:  # a driver that joins now holds none of the trajectories acknowledged so far
            self._trajectory_floor = max(self._trajectory_floor, -1 if seq is None else seq)
        return seq if seq is not None and seq > self._trajectory_floor else None

    def _publish_status(self, t_ns: int) -> None:
        missing = {**self._gone, **self._silent}
        for who, back_ns in self._back_ns.items():  # back on the bus, but its participant does not answer yet
            missing.setdefault(who, back_ns)
        reason = "; ".join(f"{who} {self._why.get(who, 'is missing')}" for who in sorted(missing))
        reason = (reason or "every service answers").encode()[:256].decode(errors="ignore")
        counters = self.service.counters()
        self._pub_status.put(SimStatus(stamp_ns=t_ns, epoch=self.epoch, missing=missing, reason=reason,
                                       counters={n: counters.get(n, 0) for n in STATUS_COUNTERS}))
        self._next_status_ns = t_ns + STATUS_PERIOD_NS

    def _timed_out(self, participant: str, what: str, since_s: float) -> None:
        """Lockstep: `participant` (alive) did not answer `what` in time: name the one that did not answer and
        carry on without it until it answers again."""
        t_ns = self.world.time_ns
        with self.inbox.cond:
            planner_idle = self.inbox.planner_idle_s > since_s
        # the planner answers every observation and, with none coming, says so: then vision is the silent one
        who = "vision" if participant == "planner" and planner_idle else participant
        self._silent[who] = t_ns
        self._why[who] = (f"did not answer {what} within {self.config.answer_timeout_s:g} s (alive): carrying on "
                          "without it")
        if who == "wam_driver":
            self._why[who] += ", the arm on its brakes"
        self.service.count("answer_timeouts")
        self.service.log.error(f"{who} {self._why[who]}", extra={"fields": {"sim_time_s": f"{t_ns / 1e9:.3f}"}})
        self._stop_waiting(participant)
        self._publish_status(t_ns)

    # ---- lockstep waits --------------------------------------------------------------------------------
    def _wait(self, ready: Any, participant: str, what: str, counter: str) -> bool:
        """Block until `ready()`; False, without it, when `participant` stops counting meanwhile (its token
        went, or it timed out after answer_timeout_s). The wall time spent waiting adds to the counter
        `counter` [us], which tells where a lockstep run's time goes (`tt bench` reports it)."""
        cond = self.inbox.cond
        start = time.monotonic()
        deadline = start + self.config.answer_timeout_s
        while True:
            with cond:
                if ready():
                    break
            if self.service.stopping.is_set():
                return False
            self._check_presence(self.world.time_ns)
            if participant in self._away:
                return False
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._timed_out(participant, what, start)
                return False
            with cond:
                if not ready() and self.inbox.alive is self._seen_alive:
                    cond.wait(min(remaining, 0.1))
        self.service.count(counter, round((time.monotonic() - start) * 1e6))
        return True

    def _wait_for_participants(self) -> None:
        """Lockstep starts only when every participant is alive and listening: a lost first tick would
        stall the run. The planner answers only with vision, so it waits for vision's token too."""
        deadline = time.monotonic() + self.config.startup_timeout_s
        listening = {"wam_driver": [self._pub_state, self._pub_tick], "planner": [next(iter(self._pub_frame.values()))]}
        needs = {"wam_driver": ("wam_driver",), "planner": ("planner", "vision")}
        next_calibration = time.monotonic() + 1.0
        for who in self.config.wait_for:
            while not (all(self.service.is_alive(n) for n in needs[who])
                       and all(p.has_subscribers() for p in listening[who])):
                if time.monotonic() > next_calibration:  # republish: late subscribers need them
                    self._publish_calibrations(0)
                    next_calibration = time.monotonic() + 1.0
                if self.service.stopping.is_set():
                    return
                if time.monotonic() > deadline:
                    raise AnswerTimeoutError(f"lockstep participant {who} is not on the bus after "
                                             f"{self.config.startup_timeout_s} s")
                time.sleep(0.05)
            for n in needs[who]:  # the first tick must see them as the wait did, whatever the token watch has seen
                self.inbox.on_token(n, True)
            self.service.info("participant ready", service=who)

    def _lockstep_torque(self, seq: int) -> np.ndarray | None:
        """The answer to tick seq, or None (the brakes): the driver asked for them, or it is not waited for
        (gone, silent, or back but seq is older than its first answer since)."""
        if "wam_driver" in self._away or seq < self._driver_from_tick:
            with self.inbox.cond:
                for k in [k for k in self.inbox.torques if k <= seq]:
                    del self.inbox.torques[k]
            self.service.count("ticks_braked_without_driver")
            return None
        if not self._wait(lambda: seq in self.inbox.torques, "wam_driver", f"tick {seq}", "lockstep_wait_driver_us"):
            return None
        with self.inbox.cond:
            tau = self.inbox.torques.pop(seq, None)
        return tau

    def _wait_for_planner(self, t_k: int) -> None:
        """Lockstep step 1 (runtime/lockstep.py): the planner has answered every frame set due at t_k (not
        waited for while the planner or vision is missing)."""
        due = self.barrier.due(t_k)
        if not due:
            return
        last = due[-1]
        if "planner" in self._away or not self._wait(lambda: self.inbox.answered_obs_seq >= last, "planner",
                                                     f"frame set {last}", "lockstep_wait_planner_us"):
            with self.inbox.cond:
                unanswered = sum(1 for seq in due if seq > self.inbox.answered_obs_seq)
            self.service.count("frame_sets_not_waited_for", unanswered)
        self.barrier.take_due(t_k)
        with self.inbox.cond:
            self.barrier.settle(last)


def _arguments(parser: argparse.ArgumentParser) -> None:
    from sim_bridge.launcher import PROTOCOLS

    parser.add_argument("--seed", type=int, help="override sim_bridge.seed")
    parser.add_argument("--duration", type=float, help="override sim_bridge.duration_s [s]")
    parser.add_argument("--serves", help="override sim_bridge.serves_file (docs/serves.md)")
    parser.add_argument("--serve-protocol", choices=PROTOCOLS, help="override sim_bridge.serve_protocol")


def _config(doc: dict[str, Any], args: argparse.Namespace) -> SimBridgeConfig:
    table = dict(doc.get("sim_bridge", {}))
    for key, value in (("mode", args.run_mode), ("seed", args.seed), ("duration_s", args.duration),
                       ("serves_file", args.serves), ("serve_protocol", args.serve_protocol)):
        if value is not None:
            table[key] = value
    config = build({"sim_bridge": table, "_path": doc["_path"]}, "sim_bridge", SimBridgeConfig.from_toml)
    check_render_priority(doc, config)
    return config


def check_render_priority(doc: dict[str, Any], config: SimBridgeConfig) -> None:
    """The render thread must stay below every realtime service's main loop ([scheduling]), or a frame set
    could delay a tick: ConfigError naming the file and the field otherwise."""
    priorities = {s.name: realtime_priority(doc, s.name) for s in graph.services_in("sim")}
    above = {name: p for name, p in priorities.items() if 0 < p <= config.render_priority}
    if config.render_priority > 0 and above:
        raise ConfigError(f"{doc['_path']}: sim_bridge.render_priority = {config.render_priority} must be below "
                          f"every realtime priority of [scheduling] (not above or equal to {above})")


def prepare_rendering(config: SimBridgeConfig, environ: Any = os.environ) -> None:
    """Before the process's first GL context: offscreen rendering (EGL unless MUJOCO_GL says otherwise) and
    Mesa's rasteriser threads from `config.render_threads` (LP_NUM_THREADS is read once, when Mesa starts)."""
    environ.setdefault("MUJOCO_GL", "egl")
    environ["LP_NUM_THREADS"] = str(config.render_threads)


def _start(config: SimBridgeConfig, service: Service) -> SimBridge:
    prepare_rendering(config)
    return SimBridge(config, service)


def main(argv: list[str] | None = None) -> int:
    return run_node("sim_bridge", "The simulated world on the bus.", argv, _config,
                    lambda config, service, _lockstep: _start(config, service), errors=(AnswerTimeoutError,),
                    add_arguments=_arguments)
