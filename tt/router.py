"""`tt router`: the bus's Zenoh router as a Python session in router mode (also under docker compose). With
the deployment's credentials ([bus] auth = "tls") it refuses sessions without a valid certificate and
password, and applies the access-control rules of runtime/bus_config.py to everything it forwards."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from dataclasses import replace
from pathlib import Path

from interfaces.keys import alive_key
from runtime.bus import open_router, router_settings
from runtime.bus_config import RouterConfig
from runtime.deployment import DEFAULT_CONFIG, ConfigError, build, bus_config, load_deployment
from runtime.service import make_logger

#: How long the router's session may take to close at the stop [s].
CLOSE_TIMEOUT_S = 2.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt router", description=__doc__)
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="deployment TOML")
    parser.add_argument("-l", "--listen", action="append", help="endpoint to listen on (repeatable)")
    parser.add_argument("--credentials", type=Path, metavar="DIR",
                        help="this deployment's credentials (`tt credentials DIR`); overrides bus.credentials")
    parser.add_argument("--print-config", action="store_true",
                        help="print the router's zenoh config as JSON and exit")
    args = parser.parse_args(argv)
    log = make_logger("router")
    try:
        doc = load_deployment(args.config)
        table = dict(doc.get("router", {}))
        if args.listen:
            table["listen"] = args.listen
        router = build({"router": table, "_path": doc["_path"]}, "router", RouterConfig.from_toml)
        bus = bus_config(doc)
        if args.credentials:
            bus = replace(bus, credentials=str(args.credentials))
        if args.print_config:
            print(json.dumps(router_settings(router, bus), indent=2))
            return 0
        session = open_router(router, bus)
    except (ConfigError, ConnectionError, ValueError) as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    token = session.liveliness().declare_token(alive_key("router"))
    log.info(f"ready listen={list(router.listen)} auth={bus.auth}")
    stop.wait()
    token.undeclare()
    # The router keeps no state: if closing its links hangs (peers closing theirs at the same time), it
    # exits anyway after CLOSE_TIMEOUT_S instead of holding up the stop of the whole stack.
    closer = threading.Thread(target=session.close, daemon=True)
    closer.start()
    closer.join(CLOSE_TIMEOUT_S)
    if closer.is_alive():
        log.warning(f"the session did not close within {CLOSE_TIMEOUT_S:g} s; exiting without it")
        log.info("stopped")
        os._exit(0)
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
