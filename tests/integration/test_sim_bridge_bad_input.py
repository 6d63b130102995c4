"""sim_bridge under a flood of malformed input: it stays up, counts every bad payload, and valid traffic
sent at the same time still works."""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import zenoh

from interfaces import keys
from interfaces.codec import encode
from interfaces.messages import JointTorque, ServeCommand
from runtime.service import counter_name, query_counters

from .bus_harness import Processes, free_port, session, wait_alive, write_config

N_BAD = 10_000
SUBSCRIBED = (keys.SIM_WAM_TORQUE, keys.PLANNER_STATUS, keys.SIM_SERVE)


def malformed_payloads(rng: np.random.Generator, n: int) -> list[bytes]:
    """Random bytes, wrong types, NaN, wrong lengths, oversized arrays, wrong type names."""
    good = msgpack.unpackb(encode(JointTorque(stamp_ns=1, seq=1, tau=np.zeros(7), brake=False)))
    out = []
    for i in range(n):
        kind = i % 6
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(0, 64))))
        elif kind == 1:
            out.append(msgpack.packb(dict(good, tau="seven")))
        elif kind == 2:
            out.append(msgpack.packb(dict(good, tau=[float("nan")] * 7)))
        elif kind == 3:
            out.append(msgpack.packb(dict(good, tau=[0.0] * int(rng.integers(0, 7)))))
        elif kind == 4:
            out.append(msgpack.packb(dict(good, tau=[0.0] * 100_000)))
        else:
            out.append(msgpack.packb(dict(good, type="Nonsense", seq=-1)))
    return out


def test_ten_thousand_malformed_payloads_per_key(tmp_path):
    port = free_port()
    cfg = write_config(tmp_path, port, """
[sim_bridge]
mode = "realtime"
render = false
seed = 3
""", auth="none")  # an open bus: this test sends on sim_bridge's keys as nobody may on the secured one
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session(port)
    outcomes, states = [], []
    s.declare_subscriber(keys.SIM_OUTCOME,
                         lambda x: outcomes.append(keys.decode(str(x.key_expr), x.payload.to_bytes())))
    s.declare_subscriber(keys.SIM_WAM_STATE, lambda x: states.append(1))
    try:
        wait_alive(s, "router")
        procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
        wait_alive(s, "sim_bridge")
        rng = np.random.default_rng(0)
        bad = malformed_payloads(rng, N_BAD)
        pubs = {k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in SUBSCRIBED}
        torque_pub = s.declare_publisher(keys.SIM_WAM_TORQUE, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)
        n_valid = 0
        stop = threading.Event()

        def valid_torques() -> None:
            nonlocal n_valid
            while not stop.is_set():
                torque_pub.put(encode(JointTorque(stamp_ns=0, seq=n_valid, tau=np.zeros(7), brake=False)))
                n_valid += 1
                time.sleep(0.002)

        sender = threading.Thread(target=valid_torques)
        sender.start()
        pubs[keys.SIM_SERVE].put(encode(ServeCommand(stamp_ns=0, ball_id=77, mode="launcher", seed=None,
                                                     p0_WB=None, v0_WB=None, w0_WB=None)))
        # a valid message but an absurd serve: 1e6 m/s is refused and counted, nothing is played
        pubs[keys.SIM_SERVE].put(encode(ServeCommand(stamp_ns=0, ball_id=78, mode="state", seed=None,
                                                     p0_WB=[0.0, 1.8, 0.9], v0_WB=[0.0, -1e6, 0.0],
                                                     w0_WB=[0.0, 0.0, 0.0])))
        for key in SUBSCRIBED:
            for payload in bad:
                pubs[key].put(payload)
        stop.set()
        sender.join()
        time.sleep(1.0)
        counters = query_counters(s, "sim_bridge")
        assert procs.procs["sim_bridge"].poll() is None, procs.log("sim_bridge")
        for key in SUBSCRIBED:
            assert counters[counter_name(key, "decode_errors")] == N_BAD, key
        assert counters[counter_name(keys.SIM_WAM_TORQUE, "in")] == n_valid
        assert counters[counter_name(keys.SIM_SERVE, "in")] == 2
        assert counters["serves_refused"] == 1
        assert counters.get("handler_errors", 0) == 0
        # the valid serve was played and judged while the flood went on
        deadline = time.monotonic() + 10
        while not outcomes and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        assert [o.ball_id for o in outcomes] == [77]
        assert "serve refused" in procs.log("sim_bridge") and "1e+06" in procs.log("sim_bridge")
        n_states = len(states)
        time.sleep(0.3)
        assert len(states) > n_states  # still ticking
        assert "dropped a malformed message" in procs.log("sim_bridge")
    finally:
        s.close()
        procs.stop_all()
