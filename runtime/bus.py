"""Zenoh sessions for the stack: the one place that turns a deployment's [bus] table (runtime/bus_config.py)
into a zenoh.Config and opens sessions and the router with it."""

from __future__ import annotations

import json
from pathlib import Path

import zenoh

from runtime.bus_config import BusConfig, RouterConfig, router_config


def zenoh_config(bus: BusConfig) -> zenoh.Config:
    """The zenoh.Config of a [bus] table."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(bus.mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps(list(bus.connect)))
    cfg.insert_json5("listen/endpoints", json.dumps(list(bus.listen)))
    cfg.insert_json5("connect/timeout_ms", json.dumps(bus.connect_timeout_ms))
    if bus.user:
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": bus.user, "password": bus.password}))
    return cfg


def open_session(bus: BusConfig) -> zenoh.Session:
    """Open a session or fail with an error that says where it tried to connect."""
    try:
        return zenoh.open(zenoh_config(bus))
    except zenoh.ZError as exc:
        raise ConnectionError(f"cannot join the Zenoh bus (mode {bus.mode}, connect {list(bus.connect)}, "
                              f"listen {list(bus.listen)}): {str(exc).splitlines()[0]}") from exc


def open_router(router: RouterConfig, base_dir: Path | None = None) -> zenoh.Session:
    cfg = zenoh.Config()
    for key, value in router_config(router, base_dir).items():
        cfg.insert_json5(key, json.dumps(value))
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise ConnectionError(f"cannot start the Zenoh router on {list(router.listen)}: "
                              f"{str(exc).splitlines()[0]}") from exc
