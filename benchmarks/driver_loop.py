"""Driver loop timing in realtime mode: router, sim_bridge (realtime, cameras off unless --render) and
wam_driver as real processes on a free loopback port, the arm holding its posture. Reports the control
rate, the median and p99 tick period as the driver's WamState arrives, the ticks on which sim_bridge had
no answer from the driver to the tick before (deadline misses: the arm kept the older command), and late
sim ticks.

    python benchmarks/driver_loop.py [--seconds 20] [--render]
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from interfaces import keys  # noqa: E402
from runtime.service import query_counters  # noqa: E402
from tests.integration.bus_harness import Processes, free_port, session_when_up, wait_alive, write_config  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0, help="wall time to measure [s]")
    parser.add_argument("--render", action="store_true", help="render the cameras too (640x480)")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="tt-driver-loop-"))
    port = free_port()
    cfg = write_config(tmp, port, f'[sim_bridge]\nmode = "realtime"\nrender = {str(args.render).lower()}\n'
                                  '[wam_driver]\nbackend = "sim"\nstate_timeout_ns = 15_000_000\n')
    procs = Processes(tmp)
    os.environ.setdefault("MUJOCO_GL", "egl")
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session_when_up(port)
    arrivals: list[int] = []
    try:
        wait_alive(s, "router")
        procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
        wait_alive(s, "sim_bridge")
        procs.start("wam_driver", "services.wam_driver", "--config", str(cfg))
        wait_alive(s, "wam_driver")
        time.sleep(1.0)
        before = query_counters(s, "sim_bridge")
        s.declare_subscriber(keys.WAM_STATE, lambda _: arrivals.append(time.monotonic_ns()))
        time.sleep(args.seconds)
        after = query_counters(s, "sim_bridge")
    finally:
        s.close()
        for name in ("wam_driver", "sim_bridge", "router"):
            if name in procs.procs:
                procs.procs[name].send_signal(signal.SIGTERM)
                procs.procs[name].wait(10)
    periods_ms = np.diff(np.array(arrivals)) / 1e6
    ticks = after.get("tt_sim_wam_state_out", 0) - before.get("tt_sim_wam_state_out", 0)
    missed = after.get("realtime_deadline_misses", 0) - before.get("realtime_deadline_misses", 0)
    late = after.get("realtime_ticks_late", 0) - before.get("realtime_ticks_late", 0)
    print(f"driver loop, realtime, cameras {'on' if args.render else 'off'}, {args.seconds:.0f} s wall")
    print(f"  rate            {len(arrivals) / args.seconds:.1f} Hz (target 500)")
    print(f"  period          median {np.median(periods_ms):.3f} ms, p99 {np.percentile(periods_ms, 99):.3f} ms, "
          f"max {periods_ms.max():.1f} ms")
    print(f"  deadline misses {missed} of {ticks} ticks ({100 * missed / max(ticks, 1):.2f} %) had no answer "
          "to the tick before")
    print(f"  late sim ticks  {late} ({100 * late / max(ticks, 1):.2f} %) more than a tick behind the wall clock")


if __name__ == "__main__":
    main()
