"""`tt bench`: serve N balls to the whole stack and measure it: return rate with its Wilson interval,
failure classes, landing accuracy, hitting-point prediction, hop latencies, real-time factor, plots.

By default the real multi-process stack (router, sim_bridge, wam_driver, vision, planner) runs on a free
loopback port; `--inprocess` runs the same cores in one process in the lockstep step order instead
(faster, and the only way to use `--ball-source truth`, which skips rendering and vision: the planner
then gets the true ball with 2 mm noise). Writes results.json, report.md and PNG plots to --out.

`--workers N` cuts the balls into chunks that fresh stacks serve N at a time, on this machine or a Dask
cluster (tt/workers.py); the outcomes are the same for every N.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import math
import os
import random
import shlex
import signal
import socket
import sys
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from interfaces import graph, keys
from runtime.bus import open_session
from runtime.bus_config import IDENTITIES, BusConfig
from runtime.deployment import DEFAULT_CONFIG, ConfigError, bus_config, load_deployment
from runtime.service import make_logger, query_counters
from sim_bridge.config import SimBridgeConfig
from sim_bridge.launcher import PROTOCOLS, load_serve_file
from tt.credentials import run_credentials
from tt.drops import Drops
from tt.inprocess import BallRecord, InProcessStack, RunStoppedError, sim_budget_s
from tt.preflight import check_deployment, sim_bridge_config
from tt.reach import DEFINITION as REACH_DEFINITION
from tt.reach import ReachModel, reach_levels, serve_of
from tt.report import ball_row, summarize, timing_plots, timing_summary, write_results
from tt.up import Stack, steal_s, thread_cpu_s, thread_ticks
from tt.workers import DEFAULT_CHUNK_BALLS, ChunkJob, ChunkResult, describe, run_bench


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: Where a bench's router may listen: loopback ports below Linux's default ephemeral range (32768-60999),
#: which the kernel never hands to a peer's port-0 listener.
BENCH_PORTS = range(20000, 32000)
PORT_LOCK_DIR = Path(tempfile.gettempdir()) / "tt-bench-ports"


def _ephemeral_ports() -> range:
    try:
        low, high = (int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    except (OSError, ValueError):
        low, high = 32768, 60999
    return range(low, high + 1)


def _port_lock_dir() -> Path:
    """The shared lock folder, writable by every user like /tmp itself (mode 1777), so that benches of two
    users stay apart too; if another user made it without that mode, a folder of this user's own."""
    try:
        PORT_LOCK_DIR.mkdir(mode=0o1777, parents=True)
        PORT_LOCK_DIR.chmod(0o1777)  # mkdir's mode is cut by the umask
    except FileExistsError:
        pass
    if os.access(PORT_LOCK_DIR, os.W_OK | os.X_OK):
        return PORT_LOCK_DIR
    own = PORT_LOCK_DIR.with_name(f"{PORT_LOCK_DIR.name}-{os.getuid()}")
    own.mkdir(exist_ok=True)
    return own


def _open_lock(path: Path) -> int | None:
    """A descriptor to flock (read-only is enough, so another user's lock file opens too), or None when the
    file cannot be opened at all: then the port counts as taken."""
    try:
        return os.open(path, os.O_RDONLY | os.O_CREAT, 0o666)
    except PermissionError:
        return None


def _bindable(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@contextlib.contextmanager
def reserved_port() -> Iterator[int]:
    """A loopback port for a bench's router that no other `tt bench` on this host takes while it runs.

    `free_port` alone races: it releases the port before the router binds it, and a second bench (or any
    port-0 listener) can take it in between; two stacks would then share a router and hear each other.
    Here the port comes from outside the ephemeral range, and an exclusive flock on a file per port, held
    until the stack has stopped, keeps concurrent benches apart (the kernel drops it if the process dies)."""
    lock_dir = _port_lock_dir()
    ephemeral = _ephemeral_ports()
    candidates = [p for p in BENCH_PORTS if p not in ephemeral] or [free_port()]
    rng = random.Random()  # OS entropy: which port is no part of the run's seeded draws
    for _ in range(200):
        port = rng.choice(candidates)
        lock = _open_lock(lock_dir / f"{port}.lock")  # held across the yield
        if lock is None:
            continue
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(lock)
            continue
        if not _bindable(port):
            os.close(lock)
            continue
        try:
            yield port
        finally:
            os.close(lock)
        return
    raise RuntimeError(f"no free loopback port for the bench's router in {BENCH_PORTS}")


#: The multi-process stacks this process is running, so that a Dask worker that is closed under a running
#: chunk can stop them (tt/workers.py); `run_multiprocess` adds and removes its own.
_live_stacks: set[Stack] = set()
_live_lock = threading.Lock()


def stop_live_stacks() -> None:
    """Stop every multi-process stack this process is running (their processes run in their own sessions,
    so nothing else would stop them)."""
    with _live_lock:
        stacks = list(_live_stacks)
    for stack in stacks:
        stack.stop_all()


def ball_printer(total: int) -> Callable[[int, str], None]:
    """The progress line per decided ball (bad serves not shown), with the running return rate."""
    count = [0, 0]

    def on_ball(ball_id: int, outcome: str) -> None:
        if outcome == "bad_serve":
            return
        count[0] += 1
        count[1] += outcome == "returned"
        print(f"ball {count[0]}/{total} (id {ball_id}): {outcome:10s} return rate {count[1]}/{count[0]} "
              f"({100 * count[1] / count[0]:.0f} %)", flush=True)
    return on_ball


#: The name of this process's own CPU in `cpu_s`: its bus listener (and the progress loop) is part of what
#: a realtime run costs the machine, so the budget counts it with the stack's processes.
LISTENER = "tt bench (listener)"
#: Ball truth batches kept between two takes: 20 s of ticks, where a take comes at least every 50 ms of wall time.
TRUTH_RING = 1000

#: The timing probes listen for at least this much sim time, and at most this much [ns].
PROBE_MIN_SIM_NS, PROBE_MAX_SIM_NS = 5_000_000_000, 60_000_000_000  # 5 s: ~2500 samples a hop


def plan_times_ms(planner: dict[str, int]) -> dict[str, float | int] | None:
    """The planner's updates that sent a trajectory, from its counters: mean wall time and CPU [ms], n."""
    n = planner.get("trajectories", 0)
    if not n or "trajectory_planning_us" not in planner:
        return None
    return {"wall": planner["trajectory_planning_us"] / n / 1e3,
            "cpu": planner.get("trajectory_planning_cpu_us", 0) / n / 1e3, "n": n}


class Collector:
    """Listens to the bus during a multi-process run and builds the per-ball records and timings."""

    def __init__(self, realtime: bool = False) -> None:
        self.lock = threading.Lock()
        #: realtime: no frame probe (two 230 KB frames at 60 Hz through the router and this listener cost the
        #: machine more than the figure is worth); an observation's age from stamps stands in for that hop
        self.realtime = realtime
        self._clock: tuple[int, int] | None = None  # (newest tick's stamp, its wall arrival) [ns], while probing
        self._truth_ring: Any = None  # the ball truth's Zenoh ring (attach)
        self.observation_age_ms: list[float] = []
        self.records: dict[int, BallRecord] = {}
        self.decided: list[int] = []
        self.arrivals: dict[str, dict[int, int]] = defaultdict(dict)  # what -> seq -> wall arrival [ns]
        self.sim_ns = 0
        self.sim0_ns: int | None = None  # the first ball truth's stamp
        self.stroke: list[tuple[int, list[float]]] = []  # (t, q) from the driver
        self.stages: list[tuple[int, str]] = []  # (t_obs, stage)
        self._ball_in_play = 0
        self.probing = True  #: the timing probes are declared (the observations outlive them)
        self.drops = Drops(make_logger("tt bench"))  #: messages it could not use, per key
        #: realtime: trajectory seq -> frame -> trajectory latency at the driver [ms] (WamStatus.trajectory_latency_ns)
        self.trajectory_latency_ms: dict[int, float] = {}

    def attach(self, session: Any) -> tuple[list[Any], list[Any]]:
        """Subscribe; returns (what the records need for the whole run, the timing probes).

        The probes (every control tick, torque and driver state, and in lockstep the frames) cost this
        listener a tenth of a core or more, which a 2-core machine needs for the stack itself; `probes_done`
        says when they have seen enough (hop latencies and the first returned stroke) to be undeclared. The
        frame probe comes later, from `attach_frame_probe`, and only in lockstep."""
        def declare(pairs):
            return [session.declare_subscriber(key, self._wrap(fn)) for key, fn in pairs]

        records = declare(((keys.SIM_OUTCOME, self._on_outcome), (keys.PLANNER_STATUS, self._on_status),
                           (keys.VISION_BALL, self._on_observation), (keys.WAM_STATUS, self._on_wam_status)))
        # the ball truth of every tick, ten ticks a message (tt/sim/ball/truth_batch: a message per tick cost this
        # listener and sim_bridge ~4 % of a core), kept by Zenoh in a ring until taken (`take_truth`), before
        # every other message and by the progress loop
        import zenoh

        self._truth_ring = session.declare_subscriber(keys.SIM_BALL_TRUTH_BATCH,
                                                      zenoh.handlers.RingChannel(TRUTH_RING))
        records.append(self._truth_ring)
        probes = declare(((keys.WAM_STATE, self._on_wam_state), (keys.SIM_WAM_STATE, self._on_tick),
                          (keys.SIM_WAM_TORQUE, self._on_torque)))
        return records, probes

    def attach_frame_probe(self, session: Any) -> Any:
        """The frame probe, declared once the world ticks: sim_bridge starts lockstep when its frames have a
        subscriber, which must be vision; a bench listening to frames before vision subscribes would let
        the first frame set go unanswered and stall the run (seen when vision started last on a busy
        machine)."""
        return session.declare_subscriber(keys.camera_frame_key("cam_left"), self._wrap(self._on_frame))

    def probes_done(self, min_sim_ns: int = PROBE_MIN_SIM_NS, max_sim_ns: int = PROBE_MAX_SIM_NS) -> bool:
        """Enough timing samples: `min_sim_ns` of sim time and one returned ball's whole stroke (1 s past its
        contact, for the Fig. 2 plot), or `max_sim_ns` whatever happened. Call with the lock held."""
        if self.sim0_ns is None:
            return False
        elapsed = self.sim_ns - self.sim0_ns
        if elapsed >= max_sim_ns:
            return True
        hit = next((self.records[b].racket_contact_ns for b in self.decided
                    if self.records[b].outcome == "returned" and self.records[b].racket_contact_ns), None)
        return elapsed >= min_sim_ns and hit is not None and self.sim_ns > hit + 1_000_000_000

    def _wrap(self, fn):
        """A callback that decodes the sample and hands it to `fn` with its arrival time, after the ball truth
        that came before it (`take_truth`); a message that does not decode, or that `fn` cannot use, is
        dropped and counted (`drops`), never a traceback."""
        def use(msg):
            now = time.monotonic_ns()
            with self.lock:
                self.take_truth()
                fn(msg, now)
        return self.drops.handler(use)

    def take_truth(self) -> None:
        """Take in the ball truth that Zenoh has kept since the last call, oldest first (call with the lock
        held): every tick's state of the ball, so that the messages after it go to the ball in play."""
        if self._truth_ring is None:
            return
        while (sample := self._truth_ring.try_recv()) is not None:
            self.drops.use(keys.SIM_BALL_TRUTH_BATCH, sample.payload.to_bytes(), self._on_truth_batch)

    def _on_truth_batch(self, m):
        p, v, w = m.p_WB.tolist(), m.v_WB.tolist(), m.w_WB.tolist()
        for k in range(m.count):
            self._truth(m.stamp_ns + k * m.period_ns, m.ball_id, m.in_play, p[k], v[k], w[k])

    def _truth(self, stamp_ns, ball_id, in_play, p_WB, v_WB, w_WB):
        """One tick's ball truth (p_WB [m], v_WB [m/s], w_WB [rad/s] as lists): the clock, and the ball in play."""
        self.sim_ns = max(self.sim_ns, stamp_ns)
        if self.sim0_ns is None:
            self.sim0_ns = stamp_ns
        if in_play:
            rec = self.records.get(ball_id)
            if rec is None:
                rec = self.records[ball_id] = BallRecord(ball_id, {"p_WB": list(p_WB), "v_WB": list(v_WB),
                                                               "w_WB": list(w_WB)}, None)
            rec.truth.append((stamp_ns, p_WB))
            self._ball_in_play = ball_id

    def _on_outcome(self, m, _now):
        rec = self.records.setdefault(m.ball_id, BallRecord(m.ball_id, {}, None))
        rec.outcome, rec.detail = m.outcome, m.detail
        rec.landing_W = None if m.p_WL is None else list(m.p_WL)
        rec.racket_contact_ns = m.contact_time_ns
        self.decided.append(m.ball_id)

    def _on_status(self, m, now):
        if m.obs_seq is not None and self.probing:
            self.arrivals["status"][m.obs_seq] = now
        self.stages.append((m.stamp_ns, m.stage))
        rec = self.records.get(self._ball_in_play)
        if rec is None or rec.outcome:
            return
        rec.note_status(m.stamp_ns, m.stage, m.reason)
        if m.p_WH is not None and m.hit_time_ns is not None:
            rec.predictions.append((m.stamp_ns, list(m.p_WH), m.hit_time_ns))
        if m.goal_bounce_xy_W is not None and rec.racket_contact_ns is None:
            rec.goal_bounce_W, rec.goal_net_z = list(m.goal_bounce_xy_W), m.goal_net_z_W

    def _on_wam_state(self, m, _now):
        self.stroke.append((m.stamp_ns, list(m.q)))

    def _on_wam_status(self, m, _now):
        if m.trajectory_seq is not None:  # the status the driver publishes as it takes a trajectory in
            self.trajectory_latency_ms[m.trajectory_seq] = m.trajectory_latency_ns / 1e6

    def trajectory_latency(self) -> dict[str, float | int | None]:
        """Frame capture -> trajectory taken in at the driver [ms], from the driver's stamps: median, p99, n."""
        d = list(self.trajectory_latency_ms.values())
        return {"median": float(np.median(d)) if d else None, "p99": float(np.percentile(d, 99)) if d else None,
                "n": len(d)}

    def _on_observation(self, m, now):
        if self.probing:
            self.arrivals["observation"][m.seq] = now
            if self.realtime and self._clock is not None:  # sim time now (the newest tick's) minus the capture
                self.observation_age_ms.append((self._clock[0] + now - self._clock[1] - m.stamp_ns) / 1e6)
        rec = self.records.get(self._ball_in_play)
        if rec is not None and not rec.outcome:
            rec.observations.append((m.stamp_ns, None if m.p_WB is None else list(m.p_WB)))

    def _on_frame(self, m, now):
        self.arrivals["frame"][m.seq] = now

    def _on_tick(self, m, now):
        self.arrivals["tick"][m.seq] = now
        if m.stamp_ns > (self._clock or (-1, 0))[0]:  # tick k goes out at wall time t_k: sim time now
            self._clock = (m.stamp_ns, now)

    def _on_torque(self, m, now):
        self.arrivals["torque"][m.seq] = now

    def hop_latency_samples_ms(self) -> dict[str, list[float]]:
        """Wall time between a message and its answer, as seen by this listener [ms], every sample."""
        out = {}
        for name, a, b in (("driver: arm state -> torque", "tick", "torque"),
                           ("vision: frame -> observation", "frame", "observation"),
                           ("planner: observation -> status", "observation", "status")):
            d = [(self.arrivals[b][s] - t) / 1e6 for s, t in self.arrivals[a].items() if s in self.arrivals[b]]
            if d:
                out[name] = d
        if self.observation_age_ms:
            out["frame capture -> observation here (sim time)"] = list(self.observation_age_ms)
        return out

    def hop_latencies_ms(self) -> dict[str, dict[str, float]]:
        """Median and p99 of `hop_latency_samples_ms` [ms]."""
        return {name: {"median": float(np.median(d)), "p99": float(np.percentile(d, 99)), "n": len(d)}
                for name, d in self.hop_latency_samples_ms().items()}


#: --balls above this is a typo, not a benchmark.
MAX_BALLS = 1_000_000
#: Set by SIGTERM (or Ctrl-C): the run in progress stops cleanly, its processes stopped by pid, and
#: tt bench exits non-zero with a message. A second signal stops at once.
STOP = threading.Event()
#: A run's wall-time guard [s]: this, plus this many per second of its sim-time budget (a real-time factor
#: of 0.02, far below any machine's): it catches a stuck run, never a slow one.
WALL_GUARD_BASE_S, WALL_GUARD_PER_SIM_S = 120.0, 50.0


def wall_guard_s(budget_sim_s: float) -> float:
    """The most wall time a run whose sim-time budget is `budget_sim_s` may take [s]."""
    return WALL_GUARD_BASE_S + WALL_GUARD_PER_SIM_S * budget_sim_s


_stop_signals: list[int] = []  #: the signals that set STOP, for the exit code (128 + the first)


def _on_stop_signal(signum: int, _frame: Any) -> None:
    if STOP.is_set():
        raise KeyboardInterrupt
    _stop_signals.append(signum)
    STOP.set()


def run_multiprocess(args: argparse.Namespace, out: Path, *, on_ball: Callable[[int, str], None] | None = None,
                     count_bad_serves: bool = False) -> tuple[list[BallRecord], dict[str, Any]]:
    """Serve `args.balls` balls (bad serves count only with `count_bad_serves`) to the processes on a
    reserved loopback port; `on_ball(ball_id, outcome)` per decided ball (default: a progress line)."""
    bus = bus_config(load_deployment(args.config))
    with reserved_port() as port, contextlib.ExitStack() as run_credentials_dir:
        credentials = None
        if bus.auth == "tls":  # fresh identities for this run's processes only (runtime/credentials.py)
            credentials = Path(bus.credentials) if bus.credentials else run_credentials_dir.enter_context(
                run_credentials(IDENTITIES))
        return _run_multiprocess(args, out, port, on_ball or ball_printer(args.balls), count_bad_serves,
                                 credentials)


def _run_multiprocess(args: argparse.Namespace, out: Path, port: int, on_ball: Callable[[int, str], None],
                      count_bad_serves: bool, credentials: Path | None) -> tuple[list[BallRecord], dict[str, Any]]:
    endpoint = f"{'tcp' if credentials is None else 'tls'}/127.0.0.1:{port}"
    sim_args = ["-e", endpoint, "--run-mode", args.mode, "--seed", str(args.seed)]
    if args.serves:
        sim_args += ["--serves", str(args.serves)]
    if args.serve_protocol:
        sim_args += ["--serve-protocol", args.serve_protocol]
    extra = {"router": ["-l", endpoint], "sim_bridge": sim_args}
    for svc in graph.services_in("sim")[1:]:  # after sim_bridge: they join the bench's router
        extra[svc.name] = ["-e", endpoint, "--run-mode", args.mode]
    sim = sim_bridge_config(load_deployment(args.config), {"seed": args.seed, "serve_protocol": args.serve_protocol,
                                                           "serves_file": str(args.serves) if args.serves else None})
    budget_s = sim_budget_s(sim, args.balls)
    serves_in_file = len(load_serve_file(args.serves)) if args.serves else None
    stack = Stack(args.config, extra, log_file=out / "stack.log", credentials=credentials)
    collector = Collector(realtime=args.mode == "realtime")
    with _live_lock:
        _live_stacks.add(stack)
    stack.start(graph.ROUTER, "tt.router")
    session = None
    try:
        deadline = time.monotonic() + 60
        while session is None:
            try:
                # a peer, like the services: what it listens to comes straight from each publisher, not a
                # second time through the router (the router forwarded 6 % of a core of it as a client's)
                session = open_session(BusConfig(mode="peer", connect=(endpoint,), listen=(f"{endpoint.split('/')[0]}/"
                                                                                             "127.0.0.1:0",),
                                                 auth="none" if credentials is None else "tls",
                                                 credentials=str(credentials or "")), graph.OPERATOR.name)
            except ConnectionError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        subs, probes = collector.attach(session)
        for svc in graph.services_in("sim"):
            stack.start(svc.name, svc.module)
        started, sim0, probes_sim_s = time.monotonic(), None, None
        progress: list[tuple[float, float]] = []  # (wall [s], sim [s]) since the first tick, for the RTF plot
        shown = 0
        frame_probe = None
        while True:
            dead = stack.dead()
            if dead:
                raise RuntimeError(f"{dead[0]} exited with code {dead[1]} (log: {out / 'stack.log'})")
            _check_bounds(collector, sim0, started, budget_s)
            if frame_probe is None and sim0 is not None and collector.probing and not collector.realtime:
                frame_probe = collector.attach_frame_probe(session)
                probes.append(frame_probe)
            with collector.lock:
                collector.take_truth()
                decided = [b for b in collector.decided
                           if count_bad_serves or collector.records[b].outcome != "bad_serve"]
                if sim0 is None and collector.sim_ns:
                    sim0, wall0, cpu0_s = collector.sim_ns, time.monotonic(), stack.cpu_seconds()
                    listener_cpu0_s = time.process_time()  # this process: the bench's listener
                    threads0 = {**stack.thread_ticks(), LISTENER: thread_ticks(os.getpid())}
                    steal0_s = steal_s()
                if sim0 is not None and (not progress or time.monotonic() - wall0 >= progress[-1][0] + 0.5):
                    progress.append((time.monotonic() - wall0, (collector.sim_ns - sim0) / 1e9))
                if probes and collector.probes_done():
                    for sub in probes:
                        sub.undeclare()
                    probes = []
                    collector.probing = False
                    probes_sim_s = (collector.sim_ns - sim0) / 1e9
                rows = [(b, collector.records[b].outcome) for b in collector.decided[shown:]]
                shown = len(collector.decided)
            for b, outcome in rows:
                on_ball(b, outcome)
            if len(decided) >= args.balls or (serves_in_file is not None and shown >= serves_in_file):
                break  # every ball, or every serve of the file, decided
            time.sleep(0.05)
        wall = time.monotonic() - wall0
        cpu_s = {name: used - cpu0_s.get(name, 0.0) for name, used in stack.cpu_seconds().items()}
        cpu_s[LISTENER] = time.process_time() - listener_cpu0_s
        threads1 = {**stack.thread_ticks(), LISTENER: thread_ticks(os.getpid())}
        cpu_threads_s = {name: thread_cpu_s(threads0.get(name, {}), ticks) for name, ticks in threads1.items()}
        steal1_s = steal_s()
        counters = {}
        for name in (svc.name for svc in graph.services_in("sim")):
            try:
                counters[name] = query_counters(session, name)
            except TimeoutError:
                counters[name] = {}
        with collector.lock:
            collector.take_truth()
            sim_s = (collector.sim_ns - sim0) / 1e9
            records = [collector.records[b] for b in collector.decided]
            ticks = counters["sim_bridge"].get("tt_sim_wam_state_out", 0)
            sim_counters = counters["sim_bridge"]
            extra_meta = {"sim_time_s": sim_s, "wall_time_s": wall, "real_time_factor": sim_s / wall,
                          "hop_latency_ms": collector.hop_latencies_ms(), "setup_s": wall0 - started,
                          "hop_latency_samples_ms": collector.hop_latency_samples_ms(),
                          "progress_wall_sim_s": progress,
                          "hop_latency_window_sim_s": probes_sim_s or sim_s,
                          # CPU each process used from the first tick to the last ball [s]
                          "cpu_s": cpu_s, "cpu_threads_s": cpu_threads_s, "cores": os.cpu_count(),
                          "counters": counters,
                          # the driver's deadline: the answer to tick k - torque_delay_ticks by the end of tick k
                          "realtime": {"ticks": ticks,
                                       "driver_deadline_misses": sim_counters.get("realtime_deadline_misses", 0),
                                       "late_ticks": sim_counters.get("realtime_ticks_late", 0),
                                       "steal_s": None if steal0_s is None or steal1_s is None else steal1_s - steal0_s,
                                       "frame_sets_rendered": sim_counters.get("tt_sim_camera_cam_left_frame_out", 0),
                                       "frame_sets_dropped": sim_counters.get("realtime_frames_dropped", 0),
                                       "slips": sim_counters.get("realtime_slips", 0),
                                       "slipped_s": sim_counters.get("realtime_slipped_us", 0) / 1e6,
                                       "driver_stale_state_recoveries":
                                           counters["wam_driver"].get("stale_state_recoveries", 0),
                                       "frame_to_trajectory_ms": collector.trajectory_latency(),
                                       "plan_ms": plan_times_ms(counters["planner"])}
                          if args.mode == "realtime" else None,
                          # where a lockstep run's wall time goes: sim_bridge blocked on each barrier
                          "lockstep": {"wall_s": wall,
                                       "waiting_for_driver_s":
                                           counters["sim_bridge"].get("lockstep_wait_driver_us", 0) / 1e6,
                                       "waiting_for_planner_s":
                                           counters["sim_bridge"].get("lockstep_wait_planner_us", 0) / 1e6}
                          if args.mode == "lockstep" else None}
            stroke = (list(collector.stroke), list(collector.stages))
        for sub in subs + probes:
            sub.undeclare()
    finally:
        if session is not None:
            session.close()
        stack.stop_all()
        with _live_lock:
            _live_stacks.discard(stack)
    extra_meta["stroke"] = stroke
    return records, extra_meta


def _check_bounds(collector: Collector, sim0: int | None, started: float, budget_s: float) -> None:
    """Stop a multi-process run (RunStoppedError) on SIGTERM, past its sim-time budget, or past its wall guard."""
    with collector.lock:
        decided = [collector.records[b] for b in collector.decided]
        sim_s = 0.0 if sim0 is None else (collector.sim_ns - sim0) / 1e9
    if STOP.is_set():
        raise RunStoppedError(f"the run ended after {len(decided)} decided balls", decided)
    if sim_s > budget_s:
        raise RunStoppedError(f"{len(decided)} balls decided in {budget_s:g} s of sim time, the most such a run "
                              "can take: nothing is being decided", decided)
    if time.monotonic() - started > wall_guard_s(budget_s):
        raise RunStoppedError(f"{len(decided)} balls decided in {wall_guard_s(budget_s):g} s of wall time, the "
                              "most this run may take", decided)


def run_inprocess(args: argparse.Namespace, *, on_ball: Callable[[int, str], None] | None = None,
                  count_bad_serves: bool = False) -> tuple[list[BallRecord], dict[str, Any]]:
    """Serve `args.balls` balls to InProcessStack; the meta's `timing_samples_ms` (every call's time) is
    for merging chunks, and `main` drops it."""
    stack = InProcessStack(args.config, ball_source=args.ball_source, seed=args.seed,
                           serves_file=args.serves, record_stroke=True, serve_protocol=args.serve_protocol)
    show = on_ball or ball_printer(args.balls)
    if on_ball is None:
        print(f"serving {args.balls} balls to the stack in this process (Ctrl-C or SIGTERM stops it)", flush=True)
    try:
        records = stack.run(args.balls, on_outcome=lambda o: show(o.ball_id, o.outcome),
                            count_bad_serves=count_bad_serves, should_stop=STOP.is_set,
                            max_wall_s=wall_guard_s(stack.sim_budget_s(args.balls)))
    finally:
        stack.close()
    st = stack.stats
    sim_s = stack.world.time_ns / 1e9
    samples_ms = {"planner_ms": st.planner_ms, "vision_ms": st.vision_ms,
                  "driver_ms": [x / 1e3 for x in st.driver_us]}
    return records, {"sim_time_s": sim_s, "wall_time_s": st.wall_s, "real_time_factor": sim_s / st.wall_s,
                     "timings_ms": timing_summary(samples_ms), "timing_samples_ms": samples_ms,
                     "stroke": (stack.stroke, stack.stages),
                     "counters": {"launcher": {"redraws_after_failed_solve": stack.world.launcher.solve_failures},
                                  "planner": vars(stack.planner.counters),
                                  "driver": {k: v for k, v in stack.driver.counters.items() if v}}}


_one_stack = threading.Lock()  # a worker process runs one stack at a time, even given several threads


def run_chunk(job: ChunkJob, on_ball: Callable[[int, str], None] | None = None) -> ChunkResult:
    """Serve one chunk of `tt bench --workers` (tt/workers.py) to a fresh stack: on a Dask worker, or in
    this process for --workers 1."""
    if not Path(job.config).is_file():
        raise FileNotFoundError(f"no deployment file {job.config} on {socket.gethostname()}: every worker host "
                                "needs the checkout at the same path")
    started, cpu0_s = time.perf_counter(), time.process_time()
    with _one_stack:
        out_dir = Path(job.out_dir)
        if job.serves is not None or not job.inprocess:  # files to write: the serve slice, stack.log
            out_dir = _writable_dir(out_dir)
        serves_file = None
        if job.serves is not None:
            from sim_bridge.launcher import BallState, write_serve_file

            serves_file = out_dir / "serves.json"
            write_serve_file(serves_file, [BallState(tuple(s["p_WB"]), tuple(s["v_WB"]), tuple(s["w_WB"]))
                                           for s in job.serves])
        c = job.chunk
        args = argparse.Namespace(config=Path(job.config), balls=c.balls, seed=c.seed, serves=serves_file,
                                  ball_source=job.ball_source, serve_protocol=job.serve_protocol, mode=job.mode)
        quiet = on_ball or (lambda _ball_id, _outcome: None)
        count_bad_serves = job.serves is not None  # a slice is done when each of its serves has an outcome
        if job.inprocess:
            records, meta = run_inprocess(args, on_ball=quiet, count_bad_serves=count_bad_serves)
        else:
            records, meta = run_multiprocess(args, out_dir, on_ball=quiet, count_bad_serves=count_bad_serves)
    records = sorted(records, key=lambda r: r.ball_id)
    meta["stroke"] = _trim_stroke(records, meta.get("stroke") or ([], []))
    return ChunkResult(c, records, meta, time.perf_counter() - started, socket.gethostname(), os.getpid(),
                       str(out_dir), time.process_time() - cpu0_s)


def _writable_dir(path: Path) -> Path:
    try:
        path.mkdir(parents=True, exist_ok=True)
        return path
    except OSError:  # a cluster host without the main host's folders
        return Path(tempfile.mkdtemp(prefix="tt-bench-chunk-"))


#: Sim time kept around a chunk's first return for `stroke_plot` (its window, and a little more) [ns].
STROKE_BEFORE_NS, STROKE_AFTER_NS = 1_300_000_000, 1_100_000_000


def _trim_stroke(records: list[BallRecord], stroke: tuple[list, list]) -> tuple[list, list]:
    """The arm's samples around the chunk's first returned ball only: the plot needs no more, and a whole
    chunk's 500 Hz samples would cost megabytes to send back."""
    q_hist, stages = stroke
    hit = next((r.racket_contact_ns for r in records if r.outcome == "returned" and r.racket_contact_ns), None)
    if hit is None:
        return [], []
    t0, t1 = hit - STROKE_BEFORE_NS, hit + STROKE_AFTER_NS
    return [s for s in q_hist if t0 <= s[0] <= t1], [s for s in stages if s[0] <= t1]


def annotate_reach(records: list[BallRecord], doc: dict[str, Any], sim_overrides: dict[str, Any]) -> dict[str, Any]:
    """Set the reach levels (tt/reach.py, from ground truth) of every decided ball's serve in the run's world,
    for the miss classes; once per distinct serve, the search stopped at the first hittable point. The serve
    state is the record's serve_W: the state served in one process, the first ground truth in play (one tick,
    2 ms, later) over Zenoh. Prints progress when it takes more than a few seconds; returns the definition
    and what it cost."""
    todo = [r for r in records if r.outcome != "bad_serve" and r.reach is None and r.serve_W]
    meta: dict[str, Any] = {"definition": REACH_DEFINITION, "serves": 0, "cpu_s": 0.0}
    if not todo:
        return meta
    cpu0_s, shown = time.process_time(), time.monotonic()
    model = ReachModel.from_deployment(doc, sim_overrides)
    levels: dict[tuple, dict[str, Any]] = {}
    for i, rec in enumerate(todo):
        key = tuple(tuple(rec.serve_W[k]) for k in ("p_WB", "v_WB", "w_WB"))
        if key not in levels:
            levels[key] = reach_levels(serve_of(rec.serve_W), model, full=False).to_json()
        rec.reach = levels[key]
        if time.monotonic() - shown > 5.0:
            shown = time.monotonic()
            print(f"reach levels (ground truth): {i + 1}/{len(todo)} serves", flush=True)
    meta.update(serves=len(levels), cpu_s=time.process_time() - cpu0_s)
    return meta


def miss_line(summary: dict[str, Any]) -> str:
    """The end-of-run lines on why balls were lost: the reach ceiling, the return rate among reachable
    balls, the classes and the no_plan reasons."""
    rc, rr = summary["reach_ceiling"], summary["return_rate_reachable"]
    if not rc["balls"]:
        return "reach ceiling: not computed"
    head = (f"reach ceiling {100 * rc['rate']:.1f} % ({rc['reachable']}/{rc['balls']} reachable from ground truth); "
            f"return rate among reachable "
            + (f"{100 * rr['rate']:.1f} % ({rr['returned']}/{rr['reachable']})" if rr["reachable"] else "-")
            + (f" (reach levels: {rc['cpu_s']:.1f} s of CPU for {rc['serves']} serves)" if "cpu_s" in rc else ""))
    lines = [head, f"why: {summary['miss_classes']}"]
    if summary["no_plan_reasons"]:
        lines.append(f"no_plan, the planner's last reason: {summary['no_plan_reasons']}")
    return "\n".join(lines)


def lost_lines(records: list[BallRecord], most: int = 40) -> list[str]:
    """A line per lost ball (at most `most`, then how many more): its class, serve speed and spin, why."""
    lost = [row for row in (ball_row(r) for r in records if r.outcome != "bad_serve") if row["outcome"] != "returned"]
    lines = [f"  ball {b['ball_id']:4d} {b['miss_class']:13s} |v| {b['speed_mps']:4.1f} m/s "
             f"|w| {b['spin_radps']:5.1f} rad/s {b['spin_kind']:9s} {str(b['miss_detail'])[:100]}"
             for b in lost[:most] if b["speed_mps"] is not None]
    if len(lost) > most:
        lines.append(f"  ... and {len(lost) - most} more (report.md, section Balls)")
    return (["lost balls:"] + lines) if lines else []


def stroke_plot(out: Path, records: list[BallRecord], stroke: tuple[list, list]) -> dict[str, str]:
    """The paper's Fig. 2: racket x, y, z over one stroke of a returned ball, coloured by stage."""
    q_hist, stages = stroke
    hit = next((r for r in records if r.outcome == "returned" and r.racket_contact_ns), None)
    if hit is None or not q_hist or not stages:
        return {}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pinocchio as pin

    from services.arm_model import load_arm_model

    arm = load_arm_model()
    data = arm.new_data()
    t_hit = hit.racket_contact_ns
    t0, t1 = t_hit - 1_200_000_000, t_hit + 1_000_000_000
    ts, ps = [], []
    for t, q in q_hist:
        if t0 <= t <= t1:
            pin.framesForwardKinematics(arm.model, data, np.asarray(q))
            ts.append((t - t_hit) / 1e9)
            ps.append(data.oMf[arm.racket_frame].translation.copy())
    if not ts:
        return {}
    ps = np.array(ps)
    st_t = np.array([t for t, _ in stages])
    st_s = [s for _, s in stages]
    colors = {"awaiting": "tab:green", "preparation": "m", "hitting": "k", "finishing": "tab:red"}
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for k, (ax, name) in enumerate(zip(axes, "xyz", strict=True)):
        for i in range(len(ts) - 1):
            j = max(int(np.searchsorted(st_t, t_hit + ts[i] * 1e9, side="right")) - 1, 0)
            ax.plot(ts[i:i + 2], ps[i:i + 2, k], color=colors.get(st_s[j], "gray"), lw=2)
        ax.set_ylabel(f"racket {name} [m]")
        ax.axvline(0.0, color="gray", lw=0.5)
    axes[-1].set_xlabel("time from the hit [s]")
    axes[0].set_title(f"one stroke (ball {hit.ball_id}): awaiting green, preparation magenta, hitting black, "
                      "finishing red", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "stroke.png", dpi=120)
    plt.close(fig)
    return {"the paper's Fig. 2: one stroke by stage": "stroke.png"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt bench", description=__doc__)
    parser.add_argument("--balls", type=int, default=20, help="balls to score (bad serves not counted)")
    parser.add_argument("--seed", type=int, default=0, help="launcher seed")
    parser.add_argument("--serves", type=Path, help="replay this serve file (docs/serves.md)")
    parser.add_argument("--ball-source", choices=("vision", "truth"), default="vision")
    parser.add_argument("--serve-protocol", choices=PROTOCOLS,
                        help="launcher draws (default: the config's sim_bridge.serve_protocol, playable): "
                             "balls that pass the virtual plane, or bounce points over the whole forehand court")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--inprocess", action="store_true", help="all cores in one process, lockstep order")
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="deployment TOML")
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="folder for results and plots")
    parser.add_argument("--workers", type=int,
                        help="cut the balls into chunks, each served by a fresh stack, and run N chunks at a time "
                             "(1: one after another in this process; more: a Dask cluster); the outcomes are the "
                             "same for every N but differ from a run without --workers (one stack for all balls)")
    parser.add_argument("--chunk-balls", type=int,
                        help="balls per chunk with --workers (default: tt/workers.py DEFAULT_CHUNK_BALLS, 10); "
                             "chunk c's launcher seed is derived from (--seed, c), or it replays serves "
                             "[c K, (c + 1) K) of --serves")
    parser.add_argument("--scheduler", help="with --workers: the Dask scheduler of a cluster (tcp://HOST:8786) "
                                            "instead of worker processes on this machine")
    parser.add_argument("--scheduler-timeout", type=float, default=10.0,
                        help="give up reaching the scheduler, and waiting for its first worker, after S s")
    args = parser.parse_args(argv)
    if not 1 <= args.balls <= MAX_BALLS:
        parser.error(f"--balls must be between 1 and {MAX_BALLS}, got {args.balls}")
    if args.seed < 0:
        parser.error(f"--seed must not be negative, got {args.seed}")
    if not (math.isfinite(args.scheduler_timeout) and args.scheduler_timeout > 0):
        parser.error(f"--scheduler-timeout must be a positive number of seconds, got {args.scheduler_timeout}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out: {args.out} exists and is not a directory")
    if args.workers is None and (args.chunk_balls is not None or args.scheduler):
        parser.error("--chunk-balls and --scheduler need --workers N")
    if args.workers is not None and args.workers < 1:
        parser.error("--workers must be at least 1")
    if args.chunk_balls is not None and args.chunk_balls < 1:
        parser.error("--chunk-balls must be at least 1")
    if args.workers is not None and args.chunk_balls is None:
        args.chunk_balls = DEFAULT_CHUNK_BALLS
    if args.ball_source == "truth" and not args.inprocess:
        parser.error("--ball-source truth needs --inprocess (the multi-process stack always sees through vision)")
    if args.inprocess and args.mode == "realtime":
        parser.error("--inprocess runs in the lockstep order only")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:  # every process's config, with this run's overrides, before anything starts
        doc = load_deployment(args.config)
        sim_overrides = {"seed": args.seed, "serve_protocol": args.serve_protocol,
                         "serves_file": str(args.serves) if args.serves else None, "mode": args.mode}
        check_deployment(doc, sim_overrides=sim_overrides, lockstep=args.inprocess or args.mode == "lockstep")
        if sim_bridge_config(doc).serve_period_s == 0:
            raise ConfigError(f"{doc['_path']}: sim_bridge.serve_period_s = 0: tt bench needs automatic serves "
                              "(a period > 0)")
    except ConfigError as exc:
        print(f"tt bench: {exc}", file=sys.stderr)
        return 2
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"tt bench: --out: cannot create {args.out}: {exc}", file=sys.stderr)
        return 2
    STOP.clear()
    _stop_signals.clear()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, _on_stop_signal)
    serves = None
    if args.workers is not None and args.serves is not None:  # read here, sent to the chunks in slices
        from sim_bridge.launcher import load_serve_file

        try:
            serves = [s.to_json() for s in load_serve_file(args.serves)]
        except (OSError, ValueError) as exc:
            print(f"tt bench: {exc}", file=sys.stderr)
            return 2
        if args.balls > len(serves):
            print(f"tt bench: {args.serves} has {len(serves)} serves: replaying those", flush=True)
    try:
        if args.workers is not None:
            records, meta = run_bench(args, serves, run_chunk, None if args.inprocess else stop_live_stacks)
        else:
            records, meta = run_inprocess(args) if args.inprocess else run_multiprocess(args, args.out)
    except KeyboardInterrupt:  # a second signal: the finally blocks have stopped the processes
        print("tt bench: interrupted", file=sys.stderr)
        return 130
    except (RuntimeError, ConnectionError, ConfigError, OSError) as exc:
        if STOP.is_set():
            signum = _stop_signals[0] if _stop_signals else signal.SIGTERM
            print(f"tt bench: stopped by {signal.Signals(signum).name}: {exc}", file=sys.stderr)
            return 128 + signum
        print(f"tt bench: {exc}", file=sys.stderr)
        return 1
    if not records:
        print("tt bench: no ball was decided (no serves: sim_bridge.serve_period_s = 0, or every serve of the "
              "file is done)", file=sys.stderr)
        return 1
    meta.pop("timing_samples_ms", None)
    stroke = meta.pop("stroke")
    served = args.serves is not None
    meta.update({"command": "tt bench " + shlex.join(argv if argv is not None else sys.argv[1:]),
                 "mode": args.mode, "ball_source": args.ball_source, "seed": args.seed,
                 "inprocess": args.inprocess, "serves_file": str(args.serves) if served else None,
                 "serve_protocol": None if served else (args.serve_protocol or doc.get("sim_bridge", {}).get(
                     "serve_protocol", SimBridgeConfig.serve_protocol))})
    timing = timing_plots(args.out, meta.pop("hop_latency_samples_ms", None), meta.pop("progress_wall_sim_s", None))
    try:
        meta["reach"] = annotate_reach(records, doc, sim_overrides)
    except (OSError, ValueError) as exc:  # a scene or arm model file that went away during the run
        print(f"tt bench: no reach levels, the miss classes are incomplete: {exc}", file=sys.stderr)
    summary = summarize(records, meta)
    write_results(args.out, records, summary, {**stroke_plot(args.out, records, stroke), **timing})
    lo, hi = summary["return_rate_wilson95"]
    print(f"\nreturn rate {100 * summary['return_rate']:.1f} % ({summary['returned']}/{summary['balls']}), "
          f"95 % Wilson {100 * lo:.1f}-{100 * hi:.1f} %; outcomes {summary['outcomes']}")
    print("\n".join(lost_lines(records) + [miss_line(summary)]))
    if served:
        print(f"replayed {args.serves}: {summary['returned']} of {summary['balls']} returned")
    if args.workers is not None:
        print(describe(meta))
    print(f"real-time factor {meta['real_time_factor']:.2f}; results in {args.out}/ (report.md, results.json)")
    return 0
