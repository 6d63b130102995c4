"""`tt router`: the bus's Zenoh router as a Python session in router mode (the eclipse/zenoh image plays
this role under docker compose). With credentials it refuses unknown sessions; with `acl = true` only the
planner may publish trajectories and only the driver torques."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from interfaces.keys import alive_key
from runtime.bus import open_router
from runtime.bus_config import RouterConfig, router_config
from runtime.deployment import DEFAULT_CONFIG, ConfigError, build, load_deployment
from runtime.service import make_logger


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt router", description=__doc__)
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="deployment TOML")
    parser.add_argument("-l", "--listen", action="append", help="endpoint to listen on (repeatable)")
    parser.add_argument("--print-config", action="store_true",
                        help="print the router's zenoh config as JSON (for the eclipse/zenoh image) and exit")
    args = parser.parse_args(argv)
    log = make_logger("router")
    try:
        doc = load_deployment(args.config)
        table = dict(doc.get("router", {}))
        if args.listen:
            table["listen"] = args.listen
        router = build({"router": table, "_path": doc["_path"]}, "router", RouterConfig.from_toml)
        base_dir = Path(doc["_path"]).parent
        if args.print_config:
            print(json.dumps(router_config(router, base_dir), indent=2))
            return 0
        session = open_router(router, base_dir)
    except (ConfigError, ConnectionError, ValueError) as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    token = session.liveliness().declare_token(alive_key("router"))
    log.info(f"ready listen={list(router.listen)} auth={bool(router.credentials_file)} acl={router.acl}")
    stop.wait()
    token.undeclare()
    session.close()
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
