"""Real-time factor of sim_bridge in realtime mode with its cameras rendering: starts a router and
sim_bridge as real processes on a free loopback port, listens to tt/clock for `--seconds` of sim time,
and reports sim time over wall time (1.0 = keeps up), the frame rate actually published, and the
bridge's CPU use. Usage:

    python benchmarks/realtime_sim.py [--seconds 10 --width 640 --height 480]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from interfaces import keys  # noqa: E402
from runtime.bus import open_session  # noqa: E402
from runtime.bus_config import BusConfig  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="sim time to measure [s]")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    args = parser.parse_args()
    port = free_port()
    tmp = Path(tempfile.mkdtemp(prefix="tt-rtf-"))
    cfg = tmp / "rtf.toml"
    cfg.write_text(f'[bus]\nconnect = ["tcp/127.0.0.1:{port}"]\nauth = "none"\n'  # one process alone, not security
                   f'[router]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
                   f'[sim_bridge]\nmode = "realtime"\nrender = true\ncamera_width = {args.width}\n'
                   f'camera_height = {args.height}\nserve_period_s = 2.0\nwait_for = []\n')
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    router = subprocess.Popen([sys.executable, "-m", "tt.router", "--config", str(cfg)], cwd=REPO, env=env)
    time.sleep(1.0)
    session = open_session(BusConfig(connect=(f"tcp/127.0.0.1:{port}",), auth="none"), "tt")
    clock: list[tuple[float, int]] = []
    frames: list[int] = []
    session.declare_subscriber(keys.CLOCK, lambda s: clock.append(
        (time.monotonic(), keys.decode(str(s.key_expr), s.payload.to_bytes()).stamp_ns)))
    session.declare_subscriber(keys.camera_frame_key("cam_left"), lambda s: frames.append(1))
    bridge = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--config", str(cfg)], cwd=REPO, env=env)
    try:
        while not clock:
            time.sleep(0.05)
        warmup_sim_ns = clock[-1][1] + 500_000_000
        while clock[-1][1] < warmup_sim_ns:
            time.sleep(0.05)
        w0, s0, f0 = clock[-1][0], clock[-1][1], len(frames)
        cpu0 = _cpu_seconds(bridge.pid)
        while clock[-1][1] - s0 < args.seconds * 1e9:
            time.sleep(0.05)
        w1, s1, f1 = clock[-1][0], clock[-1][1], len(frames)
        cpu1 = _cpu_seconds(bridge.pid)
    finally:
        bridge.send_signal(signal.SIGTERM)
        bridge.wait(10)
        router.send_signal(signal.SIGTERM)
        router.wait(10)
        session.close()
    sim_s, wall_s = (s1 - s0) / 1e9, w1 - w0
    print(f"cameras 2 x {args.width}x{args.height}, {sim_s:.1f} s of sim time")
    print(f"  real-time factor  {sim_s / wall_s:.3f}  (1.000 = keeps up with the wall clock)")
    print(f"  frames published  {(f1 - f0) / wall_s:.1f} per second of wall time per camera "
          f"({(f1 - f0) / sim_s:.1f} per sim second)")
    print(f"  sim_bridge CPU    {100 * (cpu1 - cpu0) / wall_s:.0f} % of one core")


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


if __name__ == "__main__":
    main()
