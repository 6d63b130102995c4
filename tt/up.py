"""`tt up`: start the stack as local processes on loopback, stream their logs, stop them all together.

It starts the router, then every service of the deployment that exists in this checkout, waits for each
one's liveliness token, prefixes and streams their logs, and prints each referee outcome with the running
return rate. Ctrl-C (or SIGTERM) stops all of them cleanly; if one of them dies, the others are stopped
and `tt up` exits with a message naming it.

It also records the first seconds of sim time of every key but the camera frames, at full rate, to an
MCAP file (tt/recording.py, the recorder of `tt record`), and prints per key what it recorded against what
the publishers counted; once the stack has stopped, it renders that recording into an mp4 from the
spectator camera (`--record DIR`, `--record-seconds S`, `--no-record`; Ctrl-C skips the video).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import math
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from interfaces import graph, keys
from runtime.bus_config import IDENTITIES
from runtime.config import load_config
from runtime.deployment import DEFAULT_CONFIG, ConfigError, build, bus_config, load_deployment
from runtime.service import LivelinessWatch, make_logger
from tt.credentials import run_credentials
from tt.drops import Drops
from tt.preflight import check_deployment
from tt.record import metadata, run_mode_of, summary_line
from tt.recording import (
    RECORDING_FILE,
    VIDEO_FILE,
    KeyCheck,
    Recorder,
    RecordingConfig,
    check_lines,
    load_recording,
    publisher_services,
    render_video,
    select_keys,
)


@dataclass(frozen=True)
class UpConfig:
    #: the deployment profile (interfaces/graph.py): `sim` starts the world and every service, `lab` all but
    #: sim_bridge (the real arm and cameras)
    profile: str = "sim"
    #: start only these of the profile's services ([]: all of them); for trying one service at a time
    services: tuple[str, ...] = ()
    ready_timeout_s: float = 60.0  #: how long a service may take to declare its liveliness token

    def __post_init__(self) -> None:
        if self.profile not in graph.PROFILES:
            raise ValueError(f"up.profile: {self.profile!r} is not one of {graph.PROFILES}")
        allowed = [s.name for s in graph.services_in(self.profile)]
        unknown = [s for s in self.services if s not in allowed]
        if unknown:
            raise ValueError(f"up.services: {unknown} are not services of profile {self.profile!r} {allowed}")
        if not self.ready_timeout_s > 0:
            raise ValueError(f"up.ready_timeout_s: must be positive, got {self.ready_timeout_s}")

    def started(self) -> tuple[str, ...]:
        """The services to start, in the graph's start order."""
        return tuple(s.name for s in graph.services_in(self.profile) if not self.services or s.name in self.services)

    @classmethod
    def from_toml(cls, table: dict[str, Any]) -> UpConfig:
        return load_config(cls, table, "up")


def available(module: str) -> bool:
    """A service exists in this checkout when its package has a __main__."""
    try:
        return importlib.util.find_spec(module + ".__main__") is not None
    except ModuleNotFoundError:
        return False


def _proc_stats() -> dict[int, tuple[int, int, int]]:
    """Every process's (parent pid, its own CPU ticks: utime + stime, its waited-for children's: cutime +
    cstime), from /proc/PID/stat (fields 4 and 14-17); empty where there is no /proc."""
    stats = {}
    for entry in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = entry.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # it ended meanwhile
        stats[int(entry.parent.name)] = (int(fields[1]), int(fields[11]) + int(fields[12]),
                                         int(fields[13]) + int(fields[14]))
    return stats


def steal_s() -> float | None:
    """CPU time the hypervisor has given this machine's vCPUs to others so far, all CPUs together [s] (the
    steal column of /proc/stat's first line), or None where there is none: on a VM a stall of the whole
    machine shows here, and no scheduling inside it can prevent one."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK") if fields[0] == "cpu" and len(fields) > 8 else None
    except (OSError, ValueError):
        return None


def thread_ticks(pid: int) -> dict[tuple[int, str], int]:
    """The CPU ticks (utime + stime) of each thread of process `pid` by (thread id, name), from
    /proc/PID/task/TID/stat: the main thread is named "main", the others by their OS name (Zenoh's "rx-0",
    sim_bridge's "sim-render", ...). Empty when the process is gone or there is no /proc."""
    ticks = {}
    for entry in Path(f"/proc/{pid}/task").glob("[0-9]*/stat"):
        try:
            text = entry.read_text()
        except OSError:
            continue  # it ended meanwhile
        tid = int(entry.parent.name)
        fields = text.rsplit(")", 1)[1].split()
        name = "main" if tid == pid else text[text.index("(") + 1:text.rindex(")")]
        ticks[(tid, name)] = int(fields[11]) + int(fields[12])
    return ticks


def thread_cpu_s(before: dict[tuple[int, str], int], after: dict[tuple[int, str], int]) -> dict[str, float]:
    """CPU [s] each thread name used between two `thread_ticks` of one process, threads of one name summed,
    most first: the threads alive at `after` (one that started in between counts from zero)."""
    tick_s = 1.0 / os.sysconf("SC_CLK_TCK")
    used: dict[str, float] = defaultdict(float)
    for (tid, name), ticks in after.items():
        used[name] += (ticks - before.get((tid, name), 0)) * tick_s
    return dict(sorted(used.items(), key=lambda kv: -kv[1]))


def _end_with_parent() -> None:
    """In a started process, before it runs: SIGTERM it when `tt up` (or `tt bench`) dies, even by kill -9,
    so that no service outlives the tool that started it (Linux's PR_SET_PDEATHSIG; elsewhere nothing)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Stack:
    def __init__(self, config_path: Path, extra_args: dict[str, list[str]], log_file: Path | None = None,
                 credentials: Path | None = None) -> None:
        """`log_file`: write the processes' logs there instead of to the terminal; `credentials`: the run's
        credentials directory, passed to every process (`--credentials`)."""
        self.config_path = config_path
        self.extra_args = extra_args
        self.credentials = credentials
        self.procs: dict[str, subprocess.Popen] = {}
        self._print_lock = threading.Lock()
        self._log = open(log_file, "w") if log_file is not None else None  # noqa: SIM115 (closed in stop_all)

    def say(self, name: str, line: str) -> None:
        with self._print_lock:
            print(f"[{name:10s}] {line}", flush=True, file=self._log or sys.stdout)

    def start(self, name: str, module: str) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.setdefault("MUJOCO_GL", "egl")
        cmd = [sys.executable, "-m", module, "--config", str(self.config_path), *self.extra_args.get(name, [])]
        if self.credentials is not None:
            cmd += ["--credentials", str(self.credentials)]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                start_new_session=True,  # Ctrl-C reaches tt up only; it stops the rest
                                preexec_fn=_end_with_parent)
        self.procs[name] = proc
        self.say("tt up", f"started {name} (pid {proc.pid})")
        threading.Thread(target=self._stream, args=(name, proc), daemon=True).start()

    def _stream(self, name: str, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.say(name, line.rstrip())

    def cpu_seconds(self) -> dict[str, float]:
        """CPU time each running process has used so far (user + system) [s], from /proc (Linux), its own
        processes included (sim_bridge's draw process): those it has waited for, and those still running."""
        tick_s = 1.0 / os.sysconf("SC_CLK_TCK")
        stats = _proc_stats()
        children: dict[int, list[int]] = defaultdict(list)
        for pid, (ppid, _own, _waited) in stats.items():
            children[ppid].append(pid)
        used = {}
        for name, proc in self.procs.items():
            if proc.pid not in stats:
                continue  # exited, or not Linux
            ticks, todo = stats[proc.pid][2], [proc.pid]
            while todo:
                pid = todo.pop()
                ticks += stats[pid][1]
                todo.extend(children.get(pid, ()))
            used[name] = ticks * tick_s
        return used

    def thread_ticks(self) -> dict[str, dict[tuple[int, str], int]]:
        """`thread_ticks` of each running process, by its name: where its CPU goes (`thread_cpu_s`)."""
        return {name: thread_ticks(proc.pid) for name, proc in self.procs.items() if proc.poll() is None}

    def dead(self) -> tuple[str, int] | None:
        for name, proc in self.procs.items():
            code = proc.poll()
            if code is not None:
                return name, code
        return None

    def stop_all(self, timeout_s: float = 5.0) -> None:
        """SIGTERM the services together, wait for them, then the router: a router closing while every
        peer is still closing its links to it took more than 5 s now and then on a loaded machine."""
        self._stop([n for n in reversed(list(self.procs)) if n != graph.ROUTER], timeout_s)
        if graph.ROUTER in self.procs:
            self._stop([graph.ROUTER], timeout_s)
        if self._log is not None:
            self._log.close()
            self._log = None

    def _stop(self, names: list[str], timeout_s: float) -> None:
        for name in names:
            proc = self.procs[name]
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for name in names:
            proc = self.procs[name]
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.say("tt up", f"{name} did not stop within {timeout_s} s: killing pid {proc.pid}")
                proc.kill()
                proc.wait()


def _positive_seconds(text: str) -> float:
    """argparse type: a finite number of seconds > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return value


def _interrupt(_signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt


class UpRecording:
    """`tt up`'s recording: subscribed before any service starts, so that it begins at sim time 0; ended
    (counters queried, file closed) when its window is over or, at the latest, before the stack stops."""

    def __init__(self, recorder: Recorder, key_exprs: list[str]) -> None:
        self.recorder = recorder
        self.key_exprs = key_exprs
        self.services = sorted({s for k in key_exprs for s in publisher_services(k)})
        self.checks: list[KeyCheck] | None = None  #: set once it has ended

    def begin(self, session: Any) -> None:
        self.recorder.attach(session, self.key_exprs)
        self.recorder.mark_start(session, self.services)

    def end(self, session: Any) -> None:
        if self.checks is None:
            self.recorder.mark_end(session, self.services)
            try:
                self.checks = self.recorder.close()
            except OSError as exc:  # the file is broken; the stack is not
                make_logger("tt up").error(str(exc))
                self.checks = []


def _render_recording(stack: Stack, up_recording: UpRecording, out_dir: Path, config: RecordingConfig) -> bool:
    """After the stack has stopped: say what the recording holds, render it. False on failure."""
    from sim_bridge.world import WorldConfig

    recorder = up_recording.recorder
    checks = up_recording.checks if up_recording.checks is not None else recorder.close()
    stack.say("tt up", f"recording: {summary_line(recorder)}; per key, recorded against published while recording:")
    for line in check_lines(checks):
        stack.say("tt up", line)
    recording = load_recording(recorder.path, fps=config.fps)
    if not len(recording.t_arm_ns):
        stack.say("tt up", "no video: no arm state was recorded")
        return True
    video = out_dir / VIDEO_FILE
    stack.say("tt up", f"rendering {video} from the {config.camera} camera (Ctrl-C skips it)")
    for signum in (signal.SIGINT, signal.SIGTERM):  # the stack is down: a stop now ends the rendering
        signal.signal(signum, _interrupt)
    try:
        result = render_video(recording, video, WorldConfig(), config)
    except KeyboardInterrupt:
        stack.say("tt up", f"video interrupted: {video} holds the frames so far; the recording is {recorder.path}")
        return True
    except (RuntimeError, ValueError, OSError) as exc:
        stack.say("tt up", f"no video: {exc}")
        return False
    stack.say("tt up", f"video: {result.path} ({result.frames} frames, {config.fps} fps, {config.width_px}x"
                       f"{config.height_px}, rendered in {result.wall_s:.1f} s)")
    return True


def _services_on_bus(watch: LivelinessWatch, before: set[str] | None, stack: Stack) -> set[str]:
    """Which services hold their liveliness token now; says which left the bus and which came back (one
    started by hand beside `tt up`, or restarted by hand after a death) since `before`."""
    now = watch.present() & {s.name for s in graph.SERVICES}
    if before is not None:
        for name in sorted(before - now):
            stack.say("tt up", f"{name} left the bus (its liveliness token went)")
        for name in sorted(now - before):
            stack.say("tt up", f"{name} joined the bus (started, or restarted by hand)")
    return now


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt up", description=__doc__)
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="deployment TOML")
    parser.add_argument("--run-mode", choices=("realtime", "lockstep"), help="override sim_bridge.mode")
    parser.add_argument("--duration", type=_positive_seconds, help="stop after this much sim time [s]")
    record = parser.add_mutually_exclusive_group()
    record.add_argument("--record", type=Path, default=Path("out/up"), metavar="DIR",
                        help=f"write {RECORDING_FILE} (MCAP, every key but the camera frames) and, after the "
                             f"stop, {VIDEO_FILE} here (default out/up)")
    record.add_argument("--no-record", action="store_true", help="neither record nor render a video")
    parser.add_argument("--record-seconds", type=_positive_seconds, default=20.0, metavar="S",
                        help="record the first S seconds of sim time (default 20)")
    args = parser.parse_args(argv)
    if not args.no_record and args.record.exists() and not args.record.is_dir():
        parser.error(f"--record: {args.record} exists and is not a directory")
    log = make_logger("tt up")
    try:
        doc = load_deployment(args.config)
        bus = bus_config(doc)
        up = build(doc, "up", UpConfig.from_toml)
        # every service's config, with this run's overrides, before anything starts (tt/preflight.py)
        check_deployment(doc, services=up.started(), sim_overrides={"mode": args.run_mode, "duration_s": args.duration})
    except ConfigError as exc:
        print(f"tt up: {exc}", file=sys.stderr)
        return 2
    run_credentials_dir = contextlib.ExitStack()  # removed when the stack is down
    if bus.auth == "tls" and not bus.credentials:  # fresh identities for this run's processes only
        bus = replace(bus, credentials=str(run_credentials_dir.enter_context(run_credentials(IDENTITIES))))
    sim_args = []
    if args.run_mode:
        sim_args += ["--run-mode", args.run_mode]
    if args.duration:
        sim_args += ["--duration", str(args.duration)]
    services_args = ["--run-mode", args.run_mode] if args.run_mode else []
    recording = None if args.no_record else RecordingConfig(duration_s=args.record_seconds)
    up_recording = None
    if recording is not None:
        key_exprs = select_keys()
        command = "tt up " + shlex.join(sys.argv[1:] if argv is None else argv)
        try:
            recorder = Recorder(args.record / RECORDING_FILE,
                                metadata(args.config, run_mode_of(doc, args.run_mode), command, key_exprs),
                                duration_s=recording.duration_s)
        except OSError as exc:
            parser.error(f"--record: cannot write {args.record / RECORDING_FILE}: {exc}")
        up_recording = UpRecording(recorder, key_exprs)
    stack = Stack(args.config, {"sim_bridge": sim_args, "wam_driver": services_args, "vision": services_args,
                                "planner": services_args},
                  credentials=Path(bus.credentials) if bus.auth == "tls" else None)
    if bus.auth == "tls":
        stack.say("tt up", f"credentials of this run: {bus.credentials} (for `tt record --credentials DIR` "
                           f"while it runs)")
    stopping = threading.Event()
    signals: list[int] = []  # SIGTERM: a stop asked for by another program, the exit code says so

    def on_signal(signum: int, _frame: Any) -> None:
        signals.append(signum)
        stopping.set()
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    from runtime.bus import open_session

    stack.start(graph.ROUTER, "tt.router")
    session = None
    code = 0
    try:
        deadline = time.monotonic() + up.ready_timeout_s
        while session is None:
            try:
                session = open_session(bus, graph.OPERATOR.name)
            except ConnectionError:
                if time.monotonic() > deadline or stack.dead():
                    raise
                time.sleep(0.2)
        if up_recording is not None:  # before any service starts: the recording begins at sim time 0
            up_recording.begin(session)
        results = {"returned": 0, "balls": 0}

        def on_outcome(msg: Any) -> None:
            if msg.outcome == "bad_serve":
                stack.say("tt up", f"ball {msg.ball_id}: bad serve (not counted)")
                return
            results["balls"] += 1
            results["returned"] += msg.outcome == "returned"
            rate = results["returned"] / results["balls"]
            stack.say("tt up", f"ball {msg.ball_id}: {msg.outcome:10s} return rate {results['returned']}/"
                               f"{results['balls']} ({100 * rate:.0f} %)")

        drops = Drops(log)  # a malformed outcome is dropped, counted and logged, never a traceback
        session.declare_subscriber(keys.SIM_OUTCOME, drops.handler(on_outcome))
        wanted = ["router"] + [s for s in up.started() if available(graph.service(s).module)]
        for name in wanted[1:]:
            stack.start(name, graph.service(name).module)
        for name in wanted:
            while not any(r.ok is not None for r in session.liveliness().get(keys.alive_key(name), timeout=0.5)):
                # the query returns at once while no token exists: without a pause this loop (and the router
                # answering it) would take the CPU from the very services it waits for
                time.sleep(0.1)
                dead = stack.dead()
                if dead:
                    raise RuntimeError(f"{dead[0]} exited with code {dead[1]} before it was ready")
                if time.monotonic() > deadline or stopping.is_set():
                    raise RuntimeError(f"{name} did not come up within {up.ready_timeout_s} s")
            stack.say("tt up", f"{name} is up")
        missing = [s for s in up.started() if not available(graph.service(s).module)]
        stack.say("tt up", "stack up: " + ", ".join(wanted) + (f" (not in this checkout: {', '.join(missing)})"
                                                             if missing else "") + "; Ctrl-C stops it")
        # --duration: sim_bridge ends the run in sim time; this guards the wall time (a stuck run, not a slow one)
        wall_guard = None if not args.duration else time.monotonic() + 120.0 + 50.0 * args.duration
        on_bus: set[str] | None = None  # the services holding their liveliness token, as last looked
        watch = LivelinessWatch(session)
        while not stopping.is_set():
            if wall_guard is not None and time.monotonic() > wall_guard:
                raise RuntimeError(f"the run of {args.duration:g} s of sim time did not end within "
                                   f"{120.0 + 50.0 * args.duration:g} s of wall time; stopping the stack")
            if up_recording is not None and up_recording.checks is None and up_recording.recorder.window_over.is_set():
                up_recording.end(session)
                stack.say("tt up", f"recorded the first {args.record_seconds:g} s of sim time")
            on_bus = _services_on_bus(watch, on_bus, stack)
            dead = stack.dead()
            if dead:
                name, exit_code = dead
                if name == "sim_bridge" and exit_code == 0:
                    stack.say("tt up", "sim_bridge finished its run; stopping the stack")
                    break
                raise RuntimeError(f"{name} exited with code {exit_code}; stopping the stack")
            recording_open = up_recording is not None and up_recording.checks is None
            (up_recording.recorder.window_over if recording_open else stopping).wait(0.1)
    except (RuntimeError, ConnectionError) as exc:
        log.error(str(exc))
        code = 1
    finally:
        if up_recording is not None and session is not None:
            up_recording.end(session)  # while the services still answer their counters queries
        if session is not None:
            session.close()
        stack.stop_all()
        run_credentials_dir.close()
        stack.say("tt up", "stopped")
        if signal.SIGTERM in signals:
            stack.say("tt up", "stopped by SIGTERM")
            code = code or 128 + signal.SIGTERM
    if up_recording is not None and recording is not None and not _render_recording(stack, up_recording, args.record,
                                                                                     recording):
        code = code or 1
    return code
