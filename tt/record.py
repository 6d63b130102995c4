"""`tt record`: join a deployment's bus and record keys to an MCAP file (format: tt/recording.py).

    tt record --out run.mcap                          # every key but the camera frames, until Ctrl-C
    tt record --out run.mcap --duration 10 --frames   # 10 s of sim time, camera frames too
    tt record --out obs.mcap --keys tt/vision/ball tt/wam/state -e tcp/127.0.0.1:7447

It records for `--duration` seconds of sim time (the stamps of the recorded periodic keys) or until
Ctrl-C/SIGTERM, then prints per key what it recorded against what the publishers counted over the same
interval (a shortfall is a lost message).
"""

from __future__ import annotations

import argparse
import shlex
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from interfaces import graph
from runtime.bus import open_session
from runtime.bus_config import BusConfig, add_bus_arguments, bus_from_arguments
from runtime.deployment import DEFAULT_CONFIG, ConfigError, add_run_mode_argument, bus_config, load_deployment
from tt.recording import Recorder, check_lines, git_commit, publisher_services, select_keys

#: Wait this long after joining the bus before the start mark: the session's direct links to the
#: publishers come up in the first moments, and what arrives before the mark is not recorded anyway.
SETTLE_S = 1.0


def run_mode_of(doc: dict[str, Any], override: str | None) -> str:
    return override or doc.get("sim_bridge", {}).get("mode", "realtime")


def metadata(config: Path, run_mode: str, command: str, key_exprs: list[str], **extra: Any) -> dict[str, str]:
    """The "tt" metadata record of a recording."""
    return {"deployment": str(config), "run_mode": run_mode, "git_commit": git_commit(), "command": command,
            "keys": ",".join(key_exprs), **{k: str(v) for k, v in extra.items()}}


def join(bus: BusConfig, timeout_s: float, identity: str = graph.OPERATOR.name) -> Any:
    """A session as `identity` (the operator's tools by default), retried for `timeout_s` while the router
    comes up."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return open_session(bus, identity)
        except ConnectionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def summary_line(recorder: Recorder) -> str:
    messages = sum(s.recorded for s in recorder.stats.values())
    stamps = [(s.first_stamp_ns, s.last_stamp_ns) for s in recorder.stats.values() if s.first_stamp_ns is not None]
    span_s = (max(b for _, b in stamps) - min(a for a, _ in stamps)) / 1e9 if stamps else 0.0
    size_mb = recorder.path.stat().st_size / 1e6 if recorder.path.exists() else 0.0
    return (f"{recorder.path}: {len(recorder.stats)} keys, {messages} messages, {size_mb:.1f} MB, "
            f"{span_s:.1f} s of sim time, writer queue at most {recorder.max_backlog} behind")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt record", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="deployment TOML (its [bus] table)")
    add_bus_arguments(parser)
    add_run_mode_argument(parser)
    parser.add_argument("--keys", nargs="+", metavar="PATTERN",
                        help="glob-like patterns over the keys of `tt topics` (default: all but camera frames)")
    parser.add_argument("--frames", action="store_true", help="also record the camera frames")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of sim time")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.mcap", help="the recording to write")
    parser.add_argument("--join-timeout", type=float, default=20.0, metavar="S",
                        help="how long to retry joining the bus [s]")
    args = parser.parse_args(argv)
    if args.duration is not None and not args.duration > 0:
        parser.error("--duration must be positive")
    try:
        key_exprs = select_keys(args.keys, args.frames)
    except ValueError as exc:
        parser.error(str(exc))
    try:
        doc = load_deployment(args.config)
        bus = bus_from_arguments(bus_config(doc), args)
    except ConfigError as exc:
        print(f"tt record: {exc}", file=sys.stderr)
        return 2
    stopping = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stopping.set())
    signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    try:
        session = join(bus, args.join_timeout)
    except ConnectionError as exc:
        print(f"tt record: {exc}", file=sys.stderr)
        return 1
    services = sorted({s for k in key_exprs for s in publisher_services(k)})
    command = "tt record " + shlex.join(sys.argv[1:] if argv is None else argv)
    try:
        recorder = Recorder(args.out, metadata(args.config, run_mode_of(doc, args.run_mode), command, key_exprs),
                            duration_s=args.duration)
    except OSError as exc:
        session.close()
        print(f"tt record: cannot write {args.out}: {exc}", file=sys.stderr)
        return 1
    try:
        recorder.attach(session, key_exprs)
        stopping.wait(SETTLE_S)
        recorder.mark_start(session, services)
        print(f"tt record: recording {', '.join(key_exprs)} to {args.out}"
              + (f" for {args.duration:g} s of sim time" if args.duration else "") + " (Ctrl-C stops)", flush=True)
        while not stopping.is_set() and not recorder.window_over.is_set():
            stopping.wait(0.1)
        recorder.mark_end(session, services)
    finally:
        checks = recorder.close()
        session.close()
    print(f"tt record: {summary_line(recorder)}")
    print("\n".join(check_lines(checks)), flush=True)
    return 0
