"""Do the peers of a secured deployment all reach each other? A router and the four services' identities as
peers on loopback, as `tt up` runs them: each run checks that every peer sees every other's liveliness
token and that a put from vision reaches the planner. Counts the runs in which a pair never linked.

    python benchmarks/peer_links.py --runs 8            # auth = "tls", the shipped setting
    python benchmarks/peer_links.py --runs 8 --auth none

(The figure before runtime/bus_config.py let only the greater zenoh id open a peer link came from this
script with that `autoconnect_strategy` entry removed: 1 run of 4 lost a link with tls, 0 of 6 with tcp.)
"""

from __future__ import annotations

import argparse
import socket
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from runtime.bus import open_router, open_session  # noqa: E402
from runtime.bus_config import IDENTITIES, BusConfig, RouterConfig  # noqa: E402
from tt.credentials import write_credentials  # noqa: E402

SERVICES = ("sim_bridge", "wam_driver", "vision", "planner")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one_run(auth: str, credentials: Path) -> list[str]:
    """The problems of one mesh: pairs that do not see each other, a put that did not arrive."""
    scheme = "tls" if auth == "tls" else "tcp"
    port = free_port()
    bus = BusConfig(mode="peer", connect=(f"{scheme}/127.0.0.1:{port}",), listen=(f"{scheme}/127.0.0.1:0",),
                    auth=auth, credentials=str(credentials))
    router = open_router(RouterConfig(listen=(f"{scheme}/127.0.0.1:{port}",)), bus)
    sessions = {name: open_session(bus, name) for name in SERVICES}
    tokens = [s.liveliness().declare_token(f"tt/alive/{name}") for name, s in sessions.items()]
    time.sleep(3.0)  # the router introduces the peers; they link
    problems = []
    for name, s in sessions.items():
        seen = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in s.liveliness().get("tt/alive/**", timeout=1.0)
                if r.ok is not None}
        problems += [f"{name} does not see {other}" for other in SERVICES if other not in seen]
    got: list[bytes] = []
    sessions["planner"].declare_subscriber("tt/vision/ball", lambda sample: got.append(b""))
    time.sleep(0.5)
    sessions["vision"].put("tt/vision/ball", b"probe")
    time.sleep(0.5)
    if not got:
        problems.append("vision's put did not reach the planner")
    for token in tokens:
        token.undeclare()
    for s in sessions.values():
        s.close()
    router.close()
    return problems


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--auth", choices=("tls", "none"), default="tls")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="tt-peer-links-") as tmp:
        credentials = Path(tmp)
        write_credentials(credentials, IDENTITIES)
        bad = 0
        for i in range(args.runs):
            problems = one_run(args.auth, credentials)
            bad += bool(problems)
            print(f"run {i + 1}: " + ("all peers linked" if not problems else "; ".join(problems)), flush=True)
    print(f"auth {args.auth}: {bad} of {args.runs} runs lost a peer link")
    return 0


if __name__ == "__main__":
    sys.exit(main())
