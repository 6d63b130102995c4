"""The secured deployment: the router refuses sessions without valid credentials, and its access-control
rules refuse torque commands from anyone but the driver."""

from __future__ import annotations

import time

import pytest
import zenoh

from interfaces import keys
from runtime.bus import open_session
from runtime.bus_config import BusConfig

from .bus_harness import Processes, free_port, wait_alive


def test_credentials_and_torque_acl(tmp_path):
    port = free_port()
    (tmp_path / "credentials.txt").write_text("sim_bridge:s3cret-sim\nwam_driver:s3cret-drv\nplanner:s3cret-pl\n")
    cfg = tmp_path / "secure.toml"
    cfg.write_text(f'[router]\nlisten = ["tcp/127.0.0.1:{port}"]\ncredentials_file = "credentials.txt"\nacl = true\n')
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    endpoint = (f"tcp/127.0.0.1:{port}",)

    def login(user: str, password: str) -> zenoh.Session:
        return open_session(BusConfig(connect=endpoint, user=user, password=password, connect_timeout_ms=1500))

    try:
        sim = None
        deadline = time.monotonic() + 20
        while sim is None:
            try:
                sim = login("sim_bridge", "s3cret-sim")
            except ConnectionError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        wait_alive(sim, "router")
        with pytest.raises(ConnectionError, match="cannot join the Zenoh bus"):
            login("wam_driver", "wrong-password")
        with pytest.raises(ConnectionError, match="cannot join the Zenoh bus"):
            open_session(BusConfig(connect=endpoint, connect_timeout_ms=1500))
        received = []
        sim.declare_subscriber(keys.SIM_WAM_TORQUE, lambda s: received.append(s.payload.to_bytes()))
        driver, planner = login("wam_driver", "s3cret-drv"), login("planner", "s3cret-pl")
        time.sleep(0.5)
        driver.put(keys.SIM_WAM_TORQUE, b"from the driver")
        planner.put(keys.SIM_WAM_TORQUE, b"from the planner")
        planner.put("tt/planner/status", b"anything else is allowed")
        time.sleep(0.5)
        assert received == [b"from the driver"]
        for s in (driver, planner, sim):
            s.close()
    finally:
        procs.stop_all()
