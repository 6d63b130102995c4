"""The bus's cost per message at the control rate, with Zenoh's default unicast transport and with its
low-latency one: two processes on loopback (plain tcp, no credentials) send a 200 B message back and forth
at 500 Hz, as sim_bridge and the driver do every tick. Reports the sending process's CPU [% of a core]
and the round trip [us], then whether a camera frame's 230 KB still arrives (the low-latency transport
does not fragment). Usage:

    python benchmarks/bus_pingpong.py [--round-trips 2500] [--transports default lowlatency]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tt.bench import free_port  # noqa: E402

PING_KEY, PONG_KEY = "bench/pingpong/ping", "bench/pingpong/pong"
SMALL_BYTES, FRAME_BYTES = 200, 230_400  # an arm state; one 320x240 rgb8 camera frame
PERIOD_S = 0.002  # 500 Hz


def session(transport: str, listen_port: int | None = None, connect_port: int | None = None):
    import zenoh

    config = zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    if listen_port is not None:
        config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{listen_port}"]))
    if connect_port is not None:
        config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{connect_port}"]))
    if transport == "lowlatency":  # Zenoh needs QoS off for it, on both ends
        config.insert_json5("transport/unicast/lowlatency", "true")
        config.insert_json5("transport/unicast/qos/enabled", "false")
    return zenoh.open(config)


def echo(transport: str, port: int) -> None:
    """The other process: answers every small ping; prints the size of each large one it gets."""
    s = session(transport, connect_port=port)
    pong = s.declare_publisher(PONG_KEY)

    def on_ping(sample) -> None:
        payload = sample.payload.to_bytes()
        if len(payload) > SMALL_BYTES:
            print(len(payload), flush=True)
        else:
            pong.put(payload)

    subscriber = s.declare_subscriber(PING_KEY, on_ping)
    sys.stdin.read()  # until the measuring process closes the pipe
    subscriber.undeclare()  # before close: a callback's thread left behind keeps the interpreter from exiting
    s.close()
    sys.stdout.flush()


def measure(transport: str, round_trips: int) -> dict[str, float | bool]:
    port = free_port()
    s = session(transport, listen_port=port)
    child = subprocess.Popen([sys.executable, __file__, "--echo", transport, str(port)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    answered = threading.Event()
    subscriber = s.declare_subscriber(PONG_KEY, lambda _sample: answered.set())
    try:
        ping = s.declare_publisher(PING_KEY)
        deadline = time.monotonic() + 10.0
        while not answered.is_set():  # until the link is up and the echo answers
            if time.monotonic() > deadline:
                raise RuntimeError(f"{transport}: the echo process never answered")
            ping.put(b"x" * SMALL_BYTES)
            answered.wait(0.1)
        rtt_us: list[float] = []
        cpu0, wall0 = time.process_time(), time.monotonic()
        due = wall0
        for _ in range(round_trips):
            due += PERIOD_S
            answered.clear()
            t0 = time.perf_counter_ns()
            ping.put(b"x" * SMALL_BYTES)
            if answered.wait(0.05):
                rtt_us.append((time.perf_counter_ns() - t0) / 1e3)
            pause = due - time.monotonic()
            if pause > 0:
                time.sleep(pause)
        cpu_pct = 100 * (time.process_time() - cpu0) / (time.monotonic() - wall0)
        ping.put(b"y" * FRAME_BYTES)
        time.sleep(1.0)
    finally:
        try:
            out, _ = child.communicate(input="", timeout=10)
        except subprocess.TimeoutExpired:
            child.kill()
            out, _ = child.communicate()
        subscriber.undeclare()
        s.close()
    rtt_us.sort()
    return {"cpu_pct": cpu_pct, "rtt_median_us": statistics.median(rtt_us),
            "rtt_p99_us": rtt_us[int(0.99 * (len(rtt_us) - 1))], "lost": round_trips - len(rtt_us),
            "frame_arrived": str(FRAME_BYTES) in out.split()}


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--echo":
        echo(sys.argv[2], int(sys.argv[3]))
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--round-trips", type=int, default=2500, help="at 500 Hz: 2500 is 5 s")
    parser.add_argument("--transports", nargs="+", default=["default", "lowlatency"],
                        choices=["default", "lowlatency"])
    args = parser.parse_args()
    for transport in args.transports:
        r = measure(transport, args.round_trips)
        print(f"{transport:10s}: sender CPU {r['cpu_pct']:.1f} % of a core, round trip median "
              f"{r['rtt_median_us']:.0f} us, p99 {r['rtt_p99_us']:.0f} us, {r['lost']} lost; "
              f"a {FRAME_BYTES // 1000} KB frame {'arrived' if r['frame_arrived'] else 'did NOT arrive'}", flush=True)


if __name__ == "__main__":
    main()
