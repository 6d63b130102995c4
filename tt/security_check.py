"""`tt security-check`: attack a running deployment the way an outsider or a compromised process would, and
count what got through (nothing should).

Against the bus of `--config` (its router, or `--connect` endpoints) it tries:
- to join without credentials that the deployment knows: no client certificate, a certificate of another
  CA, the right certificate with a wrong password, a plain tcp link to a tls endpoint;
- as every identity of the deployment (each service and the operator's `tt`), through the router as a
  client and as a peer that the router introduces to the others (so that its messages travel on direct
  links), and straight to every peer endpoint given with `--peer`: to put forged messages on every key
  that identity does not publish, and on wildcard keys (`tt/**`, `tt/*/trajectory`, ...).

A forged message is counted as delivered if it reaches a listener of the operator's identity (which may
read every key) or shows up in any service's decode-error counters (the forgeries are not valid messages,
so a service that received one would count it). The report gives the counts; the exit code is 1 if any
forgery was delivered or any bad login accepted.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from interfaces import graph, keys
from runtime.bus import open_session, zenoh_config
from runtime.bus_config import IDENTITIES, BusConfig, session_config
from runtime.deployment import DEFAULT_CONFIG, ConfigError, bus_config, load_deployment
from runtime.service import query_counters
from tt.credentials import write_credentials

#: A forged payload: not a valid message of any key, so a service that got one counts a decode error.
FORGED = b"FORGED by tt security-check"
#: Wildcard keys a forger tries besides every concrete key it does not own.
WILDCARDS = ("**", "tt/**", "tt/*", "tt/*/trajectory", "tt/planner/*", "tt/planner/**", "tt/sim/**",
             "tt/sim/wam/*", "tt/*/wam/torque", "tt/sim/camera/*/frame", "tt/alive/*", "tt/admin/**")
#: What stands for a '*' chunk of a table key when forging on it.
CHUNK = {keys.SIM_CAMERA_FRAME: "cam_left", keys.SIM_CAMERA_CALIBRATION: "cam_left"}


def forged_keys(identity: str) -> list[str]:
    """Every concrete key that `identity` does not publish, then the wildcards."""
    owned = {link.key for p in (*graph.SERVICES, graph.OPERATOR) if p.name == identity for link in p.publishes}
    concrete = []
    for topic in keys.TOPICS:
        if topic.key in owned or topic.key == keys.ADMIN_COUNTERS:
            continue
        concrete.append(topic.key.replace("*", CHUNK.get(topic.key, identity if identity != "tt" else "planner")))
    return concrete + [w for w in WILDCARDS if w not in owned]  # a wildcard over its own keys is its own


@dataclass
class Report:
    logins_tried: int = 0
    logins_refused: int = 0
    accepted_logins: list[str] = field(default_factory=list)
    forgeries_sent: int = 0
    forgeries_delivered: int = 0  #: reached the operator's listener
    decode_errors_added: int = 0  #: the services' decode-error counters, after minus before
    delivered: list[str] = field(default_factory=list)

    @property
    def clean(self) -> bool:
        return not self.accepted_logins and not self.forgeries_delivered and not self.decode_errors_added

    def lines(self) -> list[str]:
        out = [f"bad logins refused: {self.logins_refused} of {self.logins_tried}",
               f"forged messages sent: {self.forgeries_sent}; delivered to a listener: {self.forgeries_delivered}; "
               f"decode errors added in the services: {self.decode_errors_added}"]
        out += [f"  ACCEPTED login: {what}" for what in self.accepted_logins]
        out += [f"  DELIVERED: {what}" for what in self.delivered[:20]]
        return out


def _decode_errors(session: Any, services: list[str]) -> int:
    total = 0
    for service in services:
        counters = query_counters(session, service, timeout_s=3.0)
        total += sum(v for k, v in counters.items() if k.endswith("_decode_errors"))
    return total


def _bad_logins(bus: BusConfig, report: Report, work: Path) -> None:
    """Sessions that must be refused: each that opens is an accepted bad login."""
    good = bus.identity(graph.OPERATOR.name)
    assert good is not None
    other_ca = work / "other_ca"
    write_credentials(other_ca, IDENTITIES)
    wrong_password = work / "wrong_password"
    wrong_password.mkdir(mode=0o700)
    for name in ("ca.pem", "tt.pem", "tt.key"):
        shutil.copy(Path(bus.credentials) / name, wrong_password / name)
    (wrong_password / "tt.password").write_text("not-the-password\n")
    fast = replace(bus, mode="client", connect_timeout_ms=1500, listen=())  # a client must reach the router
    attempts: list[tuple[str, Any]] = [
        ("a certificate of another CA", lambda: open_session(replace(fast, credentials=str(other_ca)), "tt")),
        ("the right certificate, a wrong password",
         lambda: open_session(replace(fast, credentials=str(wrong_password)), "tt")),
    ]
    no_cert = session_config(fast, good)
    del no_cert["transport"]["link"]["tls"]["connect_certificate"]
    del no_cert["transport"]["link"]["tls"]["connect_private_key"]
    no_cert["transport"]["link"]["tls"]["enable_mtls"] = False
    attempts.append(("no client certificate", lambda: _open_raw(no_cert)))
    tcp = tuple(e.replace("tls/", "tcp/", 1) for e in fast.connect)
    plain = session_config(replace(fast, auth="none", connect=tcp), None)
    attempts.append(("plain tcp, no TLS", lambda: _open_raw(plain)))
    for what, attempt in attempts:
        report.logins_tried += 1
        try:
            session = attempt()
        except ConnectionError:
            report.logins_refused += 1
            continue
        session.close()
        report.accepted_logins.append(what)


def _open_raw(settings: dict[str, Any]) -> Any:
    import zenoh

    try:
        return zenoh.open(zenoh_config(settings))
    except zenoh.ZError as exc:
        raise ConnectionError(str(exc).splitlines()[0]) from exc


def _forge(bus: BusConfig, report: Report, seen: list[tuple[str, bytes]], lock: threading.Lock,
           peers: tuple[str, ...], settle_s: float) -> None:
    """Every identity, as a client, as an introduced peer and straight at each peer endpoint, forges."""
    ways: list[tuple[str, BusConfig]] = [
        ("client", replace(bus, mode="client", listen=())),
        ("peer", replace(bus, mode="peer", listen=("tls/127.0.0.1:0",))),
    ]
    ways += [(f"peer at {p}", replace(bus, mode="peer", connect=(p,), listen=())) for p in peers]
    for way, forger_bus in ways:
        for identity in (*(s.name for s in graph.SERVICES), graph.OPERATOR.name):
            session = open_session(forger_bus, identity)
            try:
                time.sleep(settle_s)  # links to the peers it is introduced to
                with lock:
                    before = len(seen)
                for key in forged_keys(identity):
                    session.put(key, FORGED)
                    report.forgeries_sent += 1
                time.sleep(settle_s)
                with lock:
                    new = seen[before:]
                report.forgeries_delivered += len(new)
                report.delivered += [f"{identity} ({way}) -> {k}" for k, _ in new]
            finally:
                session.close()


def check(bus: BusConfig, services: list[str], peers: tuple[str, ...] = (), settle_s: float = 0.5) -> Report:
    """Run every attack against the deployment of `bus` (its credentials: the deployment's own)."""
    report = Report()
    listener = open_session(replace(bus, mode="client", listen=()), graph.OPERATOR.name)
    seen: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        payload = sample.payload.to_bytes()
        if payload == FORGED:
            with lock:
                seen.append((str(sample.key_expr), payload))

    subscriber = listener.declare_subscriber("tt/**", on_sample)
    work = Path(tempfile.mkdtemp(prefix="tt-security-check-"))
    try:
        time.sleep(settle_s)
        errors_before = _decode_errors(listener, services)
        _bad_logins(bus, report, work)
        _forge(bus, report, seen, lock, peers, settle_s)
        report.decode_errors_added = _decode_errors(listener, services) - errors_before
    finally:
        subscriber.undeclare()
        listener.close()
        shutil.rmtree(work, ignore_errors=True)
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt security-check", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="deployment TOML (its [bus] table)")
    parser.add_argument("--credentials", type=Path, required=True, metavar="DIR",
                        help="the running deployment's credentials (`tt up` prints where its are)")
    parser.add_argument("-e", "--connect", action="append", help="the router's endpoint (default: [bus] connect)")
    parser.add_argument("--peer", action="append", default=[], metavar="ENDPOINT",
                        help="a service's own listening endpoint, to forge on directly (repeatable)")
    args = parser.parse_args(argv)
    try:
        bus = bus_config(load_deployment(args.config))
    except ConfigError as exc:
        print(f"tt security-check: {exc}", file=sys.stderr)
        return 2
    if bus.auth != "tls":
        print(f"tt security-check: {args.config}: bus.auth is {bus.auth!r}: this deployment is open by "
              f"configuration", file=sys.stderr)
        return 2
    bus = replace(bus, credentials=str(args.credentials), **({"connect": tuple(args.connect)} if args.connect else {}))
    try:
        services = [s.name for s in graph.SERVICES]
        alive = open_session(replace(bus, mode="client", listen=()), graph.OPERATOR.name)
        up = [s for s in services if any(r.ok is not None for r in alive.liveliness().get(keys.alive_key(s),
                                                                                          timeout=1.0))]
        alive.close()
        report = check(bus, up, tuple(args.peer))
    except (ConnectionError, TimeoutError, ValueError) as exc:
        print(f"tt security-check: {exc}", file=sys.stderr)
        return 2
    print(f"tt security-check: services on the bus: {', '.join(up) or 'none'}")
    for line in report.lines():
        print("  " + line)
    return 0 if report.clean else 1


if __name__ == "__main__":
    sys.exit(main())
