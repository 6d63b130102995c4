"""`tt`: the project's command line. Subcommands are added as the stack grows."""

from __future__ import annotations

import os
import sys

USAGE = """usage: tt <command> [options]

commands:
  demo     serve balls at the arm holding its posture; print outcomes, write a video (world only)

run `tt <command> --help` for the options of a command."""


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Offscreen rendering without a display; set before anything imports mujoco.
    os.environ.setdefault("MUJOCO_GL", "egl")
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command == "demo":
        from sim_bridge.demo import main as demo_main

        return demo_main(rest)
    print(f"tt: unknown command {command!r}\n\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
