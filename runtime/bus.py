"""Zenoh sessions for the stack: the one place that turns a deployment's [bus] table (runtime/bus_config.py)
into a zenoh.Config and opens sessions and the router with it."""

from __future__ import annotations

import json

import zenoh

from runtime.bus_config import BusConfig, RouterConfig, session_config


def zenoh_config(settings: dict) -> zenoh.Config:
    """The zenoh.Config of a session_config() dict."""
    cfg = zenoh.Config()
    for key, value in settings.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def open_session(bus: BusConfig, identity: str) -> zenoh.Session:
    """Open a session as `identity` (a service name, or "tt" for the operator's tools), or fail with an
    error that says where it tried to connect; CredentialsError when its credentials are missing."""
    settings = session_config(bus, bus.identity(identity))
    try:
        return zenoh.open(zenoh_config(settings))
    except zenoh.ZError as exc:
        raise ConnectionError(f"cannot join the Zenoh bus as {identity!r} (mode {bus.mode}, connect "
                              f"{list(bus.connect)}, listen {list(bus.listen)}, auth {bus.auth}): "
                              f"{str(exc).splitlines()[0]}") from exc


def router_settings(router: RouterConfig, bus: BusConfig) -> dict:
    """The router's session settings: [router] listen, the deployment's auth, identity "router"."""
    return session_config(bus, bus.identity("router"), mode="router", listen=router.listen, connect=())


def open_router(router: RouterConfig, bus: BusConfig) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(router_settings(router, bus)))
    except zenoh.ZError as exc:
        raise ConnectionError(f"cannot start the Zenoh router on {list(router.listen)}: "
                              f"{str(exc).splitlines()[0]}") from exc
