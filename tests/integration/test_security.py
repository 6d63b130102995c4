"""The secured local deployment as `tt up` runs it (peers with direct links, a router that introduces them,
mutual TLS + passwords, the access rules from interfaces/graph.py): bad logins are refused and forged
messages on keys an identity does not own never reach a service, whichever way they travel."""

from __future__ import annotations

import os
import threading
import time
from dataclasses import replace
from pathlib import Path

from interfaces import graph, keys
from interfaces.codec import encode
from interfaces.messages import JointTorque
from runtime.bus import open_session
from runtime.deployment import bus_config, load_deployment
from runtime.service import query_counters
from tt.security_check import FORGED, check, forged_keys

from .bus_harness import Processes, credentials_for, free_port, wait_alive

STACK = """
[sim_bridge]
mode = "realtime"
render = false
serve_period_s = 1.0
wait_for = []

[wam_driver]
backend = "sim"
required_peers = []

[vision]
source = "sim"
"""


def listening_endpoints(pid: int) -> list[str]:
    """The loopback TCP ports a process listens on, as tls endpoints (from /proc: Linux)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = []
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        local, state, inode = fields[1], fields[3], fields[9]
        if state == "0A" and inode in inodes:  # LISTEN
            ports.append(int(local.split(":")[1], 16))
    return [f"tls/127.0.0.1:{p}" for p in sorted(ports)]


def test_every_identity_may_put_exactly_its_declared_keys():
    for participant in (*graph.SERVICES, graph.OPERATOR):
        owned = {link.key for link in participant.publishes}
        forged = forged_keys(participant.name)
        assert not owned & set(forged)
        assert keys.SIM_WAM_TORQUE in forged or participant.name == "wam_driver"
        assert keys.PLANNER_TRAJECTORY in forged or participant.name == "planner"


def test_the_local_deployment_refuses_bad_logins_and_forgeries(tmp_path):
    port = free_port()
    cfg = tmp_path / "deployment.toml"
    cfg.write_text(f'[bus]\nmode = "peer"\nconnect = ["tls/127.0.0.1:{port}"]\nlisten = ["tls/127.0.0.1:0"]\n'
                   f'auth = "tls"\ncredentials = "{credentials_for(tmp_path)}"\n\n'
                   f'[router]\nlisten = ["tls/127.0.0.1:{port}"]\n' + STACK)
    bus = bus_config(load_deployment(cfg))
    procs = Processes(tmp_path)
    services = ["sim_bridge", "wam_driver", "vision", "planner"]
    try:
        procs.start("router", "tt.router", "--config", str(cfg))
        admin = None
        deadline = time.monotonic() + 20
        while admin is None:
            try:
                admin = open_session(replace(bus, mode="client", listen=()), "tt")
            except ConnectionError:
                assert time.monotonic() < deadline, procs.log("router")
                time.sleep(0.2)
        for name in services:
            procs.start(name, graph.service(name).module, "--config", str(cfg))
        for name in services:
            wait_alive(admin, name)
        peers = tuple(e for name in ("sim_bridge", "wam_driver") for e in listening_endpoints(procs.procs[name].pid))
        assert len(peers) >= 2, "sim_bridge and the driver each listen on a loopback port"

        report = check(bus, services, peers)

        assert report.logins_tried == 4 and report.logins_refused == 4, report.lines()
        # 5 identities x (client, introduced peer, straight at 2+ peer ports) x every key each does not own
        assert report.forgeries_sent >= 5 * 4 * 20, report.lines()
        assert report.forgeries_delivered == 0, report.lines()
        assert report.decode_errors_added == 0, report.lines()

        # The detector works: the same forgery on a key its sender owns is delivered and counted.
        seen = []
        admin.declare_subscriber(keys.VISION_BALL, lambda s: seen.append(s.payload.to_bytes()))
        errors = query_counters(admin, "planner").get("tt_vision_ball_decode_errors", 0)
        vision = open_session(bus, "vision")
        time.sleep(0.5)
        vision.put(keys.VISION_BALL, FORGED)
        # ... and a valid torque from the driver's identity reaches sim_bridge, from no other identity
        torque = encode(JointTorque(stamp_ns=0, seq=2**40, tau=[0.0] * 7, brake=True))
        got = threading.Event()
        admin.declare_subscriber(keys.SIM_WAM_TORQUE,
                                 lambda s: got.set() if s.payload.to_bytes() == torque else None)
        planner = open_session(bus, "planner")
        time.sleep(0.5)
        planner.put(keys.SIM_WAM_TORQUE, torque)
        assert not got.wait(1.0), "the planner's identity must not put torques"
        time.sleep(0.5)
        assert seen.count(FORGED) == 1
        assert query_counters(admin, "planner").get("tt_vision_ball_decode_errors", 0) == errors + 1
        for s in (vision, planner, admin):
            s.close()
        for name in services:
            assert procs.procs[name].poll() is None, f"{name} died:\n{procs.log(name)}"
    finally:
        procs.stop_all()


def test_a_process_without_credentials_stops_with_a_clear_error(tmp_path):
    port = free_port()
    cfg = tmp_path / "deployment.toml"
    cfg.write_text(f'[bus]\nmode = "client"\nconnect = ["tls/127.0.0.1:{port}"]\nauth = "tls"\n\n'
                   f'[router]\nlisten = ["tls/127.0.0.1:{port}"]\n')
    procs = Processes(tmp_path)
    try:
        router = procs.start("router", "tt.router", "--config", str(cfg))
        assert router.wait(20) == 2
    finally:
        procs.stop_all()
    log = procs.log("router")
    assert "no credentials for 'router'" in log and "--credentials DIR" in log and "Traceback" not in log
