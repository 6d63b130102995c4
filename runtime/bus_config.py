"""How a process joins the bus, as a deployment's [bus] and [router] tables say: the configs, their
checks and the router's access rules, with no Zenoh import (runtime/bus.py opens the sessions), so that
reading a deployment file costs no Zenoh.

Default on one machine: loopback only, multicast scouting off, explicit endpoints, and every process a
peer that also listens on a free loopback port (configs/sim.toml): the router that `tt up` starts
introduces the peers, and they then talk directly, without the router's hop. In realtime that matters:
a router on the normal scheduler behind the realtime-priority services delayed the 500 Hz arm states by
15 ms and more. (A client of the router is the other choice, `mode = "client"`, with no `listen`.) For
several hosts the same table names the remote router, and `user`/`password` authenticate
to it when the router enforces credentials (see `router_config`).
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from runtime.config import load_config

MODES = ("peer", "client", "router")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus."""

    mode: str = "client"  #: zenoh mode: client (through the router), peer or router
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)  #: endpoints to connect to
    listen: tuple[str, ...] = ()  #: endpoints to listen on (a router listens; peers need not)
    user: str = ""  #: user name for a router that checks credentials ("" for none)
    password: str = ""
    connect_timeout_ms: int = 5000  #: give up connecting after this long, with a clear error

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"bus.mode: {self.mode!r} is not one of {MODES}")
        for name in ("connect", "listen"):
            _check_endpoints(f"bus.{name}", getattr(self, name))
        if bool(self.user) != bool(self.password):
            raise ValueError("bus.user and bus.password must be given together")
        if self.connect_timeout_ms <= 0:
            raise ValueError("bus.connect_timeout_ms must be positive")

    @classmethod
    def from_toml(cls, table: dict[str, Any]) -> BusConfig:
        return load_config(cls, table, "bus")

ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+")


def _check_endpoints(where: str, endpoints: tuple[str, ...]) -> None:
    for endpoint in endpoints:
        if not isinstance(endpoint, str) or not ENDPOINT_RE.fullmatch(endpoint):
            raise ValueError(f"{where}: {endpoint!r} is not an endpoint like 'tcp/127.0.0.1:7447'")


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of zenoh-python's examples, which override the config file's [bus] table."""
    parser.add_argument("-e", "--connect", action="append", help="endpoint to connect to (repeatable)")
    parser.add_argument("-l", "--listen", action="append", help="endpoint to listen on (repeatable)")
    parser.add_argument("--mode", choices=MODES, help="zenoh mode")


def bus_from_arguments(bus: BusConfig, args: argparse.Namespace) -> BusConfig:
    changes: dict[str, Any] = {}
    if args.connect:
        changes["connect"] = tuple(args.connect)
    if args.listen:
        changes["listen"] = tuple(args.listen)
    if args.mode:
        changes["mode"] = args.mode
    return replace(bus, **changes)


@dataclass(frozen=True)
class RouterConfig:
    """The bus's router: `tt router` (a Python session in router mode) or the eclipse/zenoh image."""

    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    credentials_file: str = ""  #: "user:password" per line; "" = no authentication
    acl: bool = False  #: only the planner may publish trajectories, only the driver torques

    def __post_init__(self) -> None:
        _check_endpoints("router.listen", self.listen)
        if not self.listen:
            raise ValueError("router.listen: the router needs at least one endpoint to listen on")

    @classmethod
    def from_toml(cls, table: dict[str, Any]) -> RouterConfig:
        return load_config(cls, table, "router")


#: Which user may publish which command key (the access-control rules of a secured deployment).
COMMAND_PUBLISHERS = {"tt/planner/trajectory": "planner", "tt/sim/wam/torque": "wam_driver"}


def router_config(router: RouterConfig, base_dir: Path | None = None) -> dict[str, Any]:
    """The router's zenoh configuration as a JSON-able dict (also written out for the eclipse/zenoh image)."""
    cfg: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(router.listen)},
        "scouting": {"multicast": {"enabled": False}},
    }
    if router.credentials_file:
        path = Path(router.credentials_file)
        if base_dir is not None and not path.is_absolute():
            path = base_dir / path
        if not path.is_file():
            raise ValueError(f"router.credentials_file: {path} does not exist")
        users = [line.split(":", 1)[0] for line in path.read_text().splitlines() if ":" in line]
        cfg["transport"] = {"auth": {"usrpwd": {"dictionary_file": str(path)}}}
        if router.acl:
            cfg["access_control"] = _acl(users)
    elif router.acl:
        raise ValueError("router.acl needs router.credentials_file: the rules are per user")
    return cfg


def _acl(users: list[str]) -> dict[str, Any]:
    """Deny put on each command key to every user but its one publisher; everything else is allowed."""
    rules, subjects, policies = [], [], []
    for key, publisher in COMMAND_PUBLISHERS.items():
        others = [u for u in users if u != publisher]
        if not others:
            continue
        rule_id = "no_put_" + key.replace("/", "_")
        rules.append({"id": rule_id, "permission": "deny", "flows": ["ingress"], "messages": ["put"],
                      "key_exprs": [key]})
        subjects.append({"id": "not_" + publisher + "_" + rule_id, "usernames": others})
        policies.append({"rules": [rule_id], "subjects": ["not_" + publisher + "_" + rule_id]})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects,
            "policies": policies}
