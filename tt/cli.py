"""`tt`: the project's command line."""

from __future__ import annotations

import importlib
import os
import sys

#: command -> (module with a main(argv), one-line help)
COMMANDS = {
    "up": ("tt.up", "start the stack (router + services) on loopback, stream logs, Ctrl-C stops it"),
    "bench": ("tt.bench", "serve N balls to the stack and measure it (report.md, results.json, plots)"),
    "router": ("tt.router", "run the bus's Zenoh router (authenticating, with the access-control rules)"),
    "security-check": ("tt.security_check", "attack a running deployment: bad logins and forged messages on "
                                            "every key; counts what got through"),
    "credentials": ("tt.credentials", "make a deployment's credentials: a CA, a certificate and password per "
                                      "identity (tt up makes its own per run)"),
    "record": ("tt.record", "record keys of the bus to an MCAP file (--keys, --frames, --duration, --out)"),
    "replay": ("tt.replay", "play an MCAP recording back onto the bus (--keys, --speed realtime|asap|lockstep)"),
    "view": ("tt.view", "turn an MCAP recording into a Rerun .rrd: table, ball, racket, arm, plans (--spawn opens it)"),
    "topics": ("tt.topics", "list every key, its message, publisher, subscribers, rate (--json, --fields)"),
    "calibrate": ("tt.calibrate", "calibrate a real camera from checkerboard images "
                                                   "(OpenCV YAML); --export-sim writes the simulated ones"),
    "compose-smoke": ("tt.compose_smoke", "docker compose up for real: build, serve balls in containers, security "
                                          "checks, down (CI runs it)"),
    "demo": ("sim_bridge.demo", "world only: serve balls at the arm holding its posture, write a video"),
    "wam-check": ("tt.wam_check", "first power-on of a real WAM: idle, read positions, gravity compensation, one "
                                  "slow move (--simulated rehearses it)"),
}


def usage() -> str:
    lines = ["usage: tt <command> [options]", "", "commands:"]
    lines += [f"  {name:15s}{text}" for name, (_, text) in COMMANDS.items()]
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
    try:
        return module.main(rest)
    except EXPECTED_ERRORS as exc:  # a command that let one through: still one line, never a traceback
        print(f"tt {command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tt {command}: interrupted", file=sys.stderr)
        return 130


def _expected_errors() -> tuple[type[BaseException], ...]:
    """Errors a user's input causes (a bad deployment, model, calibration or serve file): each names its file
    and field, so one line says it all. Any other exception is a bug and keeps its traceback."""
    from runtime.deployment import ConfigError

    return (ConfigError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)


EXPECTED_ERRORS = _expected_errors()


if __name__ == "__main__":
    sys.exit(main())
