"""A stand-in planner process for tests: publishes one stroke from the driver's desired posture (as a
planner must, to splice without a jump), starting 0.3 s after the current sim time, then waits to be
killed. Usage: python -m tests.integration.publish_once <port>"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

from interfaces import keys
from interfaces.codec import encode
from interfaces.messages import JointTrajectory
from interfaces.trajectory import quintic_segment
from runtime.bus import open_session
from runtime.bus_config import BusConfig


def stroke(t0_ns: int, seq: int, q0: np.ndarray) -> JointTrajectory:
    """From q0 [rad] (at rest) a swing well inside the limits and back, 1 s each way."""
    q1 = q0 + np.array([0.6, 0.2, 0.0, -0.3, 0.0, 0.2, 0.0])
    z = np.zeros(7)
    return JointTrajectory(stamp_ns=t0_ns, seq=seq, segments=[
        quintic_segment(t0_ns, 1.0, q0, z, z, q1, z, z),
        quintic_segment(t0_ns + 1_000_000_000, 1.0, q1, z, z, q0, z, z)])


def main() -> None:
    credentials = sys.argv[2] if len(sys.argv) > 2 else ""  # the deployment's, or an open bus
    s = open_session(BusConfig(connect=(f"{'tls' if credentials else 'tcp'}/127.0.0.1:{sys.argv[1]}",),
                               auth="tls" if credentials else "none", credentials=credentials), "planner")
    latest = []
    got = threading.Event()

    def on_state(sample) -> None:
        latest.append(keys.decode(str(sample.key_expr), sample.payload.to_bytes()))
        got.set()

    s.declare_subscriber(keys.WAM_STATE, on_state)
    got.wait(10)
    pub = s.declare_publisher(keys.PLANNER_TRAJECTORY)
    time.sleep(0.2)
    state = latest[-1]
    pub.put(encode(stroke(state.stamp_ns + 300_000_000, seq=0, q0=np.asarray(state.q_desired))))
    print("published", flush=True)
    while True:
        time.sleep(1)


if __name__ == "__main__":
    main()
