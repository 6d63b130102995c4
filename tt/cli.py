"""`tt`: the project's command line."""

from __future__ import annotations

import importlib
import os
import sys

#: command -> (module with a main(argv), one-line help)
COMMANDS = {
    "up": ("tt.up", "start the stack (router + services) on loopback, stream logs, Ctrl-C stops it"),
    "bench": ("tt.bench", "serve N balls to the stack and measure it (report.md, results.json, plots)"),
    "router": ("tt.router", "run the bus's Zenoh router (with credentials and access control if set)"),
    "record": ("tt.record", "record keys of the bus to an MCAP file (--keys, --frames, --duration, --out)"),
    "replay": ("tt.replay", "play an MCAP recording back onto the bus (--keys, --speed realtime|asap|lockstep)"),
    "view": ("tt.view", "turn an MCAP recording into a Rerun .rrd: table, ball, racket, arm, plans (--spawn opens it)"),
    "topics": ("tt.topics", "list every key, its message, publisher, subscribers, rate (--json, --fields)"),
    "calibrate": ("tt.calibrate", "calibrate a real camera from checkerboard images "
                                                   "(OpenCV YAML); --export-sim writes the simulated ones"),
    "demo": ("sim_bridge.demo", "world only: serve balls at the arm holding its posture, write a video"),
}


def usage() -> str:
    lines = ["usage: tt <command> [options]", "", "commands:"]
    lines += [f"  {name:9s}{text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "run `tt <command> --help` for the options of a command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Offscreen rendering without a display; set before anything imports mujoco.
    os.environ.setdefault("MUJOCO_GL", "egl")
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"tt: unknown command {command!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[command][0])
    return module.main(rest)


if __name__ == "__main__":
    sys.exit(main())
