"""`tt compose-smoke`: `docker compose up` for real, checked: the stack in containers returns balls, the
secured bus refuses what it must, the lab profile reports what it lacks, and `down` leaves no container.

Steps (each names itself when it fails):
1. tools: the Docker CLI and daemon and a compose (the `docker compose` plugin or v1 `docker-compose`),
   installed with apt-get when missing and the user is root (debootstrap too, when step 3 needs it).
2. engine: a running Docker daemon, else one started here as `dockerd --iptables=false --ip6tables=false
   --bridge=none` (the host's network and firewall are left alone: the containers use the host's network
   and loopback) and stopped again at the end.
3. base image: TT_BASE_IMAGE if set, else `tt-base:bookworm-<hash of its packages>`, made once from
   Debian's packages with debootstrap (from the apt source this machine already uses) and `docker import`,
   where no image registry is reachable.
4. image: the Dockerfile, built by compose, from a context of the packages plus wheels that the host's pip
   downloads with its own settings (cached in TT_COMPOSE_CACHE, ~/.cache/tt-compose by default), so that
   the build needs no network inside (`--no-index`); no file in it is named like a credential.
5. fresh credentials (`tt credentials`) in a 0700 temp directory; each container gets its own identity's
   files as compose secrets.
6. `--profile sim up` with an override: free loopback port, lockstep (deterministic, so a loaded machine
   slows the run instead of failing it), the smoke's deployment files mounted read-only; the router first,
   so that no service starts before it listens.
7. liveliness of the router and every service, then the referee's outcomes on the bus until `--balls`
   launcher balls were served; at least `--min-return` of them must be returned.
8. the security checks on the running stack: `tt security-check`'s attacks (logins without the
   deployment's credentials, forged puts by every identity on every key it does not publish, exact and
   wildcard, counted at a listener and in the services' decode errors), then each identity's put on a key
   it does publish, which must arrive (else the checks could not see a forgery either).
9. `down`; then `--profile lab up` (skip with --no-lab): no sim_bridge container, the driver's WamStatus
   fault naming the missing CAN interface and vision's camera_source_missing counter on the bus; `down`.
10. no container of either project left. On a failure the containers' logs are kept in the cache folder.

Exit status: 0 all passed, 1 a check failed, 2 bad arguments, 3 no container engine can be started here
(tests/integration/test_compose_stack.py then skips, naming the reason). The last line of stdout is a JSON
summary with the counts.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from interfaces import graph, keys

REPO = Path(__file__).resolve().parent.parent
IMAGE = "tt-stack:latest"  #: compose.yaml's image
BASE_SUITE = "bookworm"
#: Python, the venv module, EGL/Mesa for offscreen rendering, and OpenMP (Pinocchio's wheels need libgomp).
BASE_PACKAGES = "python3,python3-venv,libegl1,libgl1,libegl-mesa0,libgl1-mesa-dri,libgomp1"
#: The base made here; its tag names the package set, so a changed set makes a new base.
BASE_IMAGE = f"tt-base:{BASE_SUITE}-{hashlib.sha256(BASE_PACKAGES.encode()).hexdigest()[:8]}"
#: What the image's build context holds (what the Dockerfile copies), besides wheels/.
CONTEXT_PATHS = ("pyproject.toml", "README.md", "Dockerfile", ".dockerignore", "interfaces", "services", "sim_bridge",
                 "runtime", "tt", "configs")
#: The smoke's deployment files (compose.yaml's TT_DEPLOYMENT names one): the sim and the lab profile.
SMOKE_DEPLOYMENT, LAB_DEPLOYMENT = "smoke", "smoke_lab"
#: Every profile: compose v1 sees only the services of the profiles named on its command line.
PROFILE_FLAGS = tuple(a for profile in graph.PROFILES for a in ("--profile", profile))
#: A control put's payload: not a valid message, so a service that receives one drops and counts it.
CONTROL = b"control-put-by-tt-compose-smoke:"


class SmokeError(RuntimeError):
    """A step of the smoke failed; the message names the step."""


class NoEngineError(SmokeError):
    """No container engine can be started on this machine (exit 3: the pytest skips)."""


# ---- pure parts (tests/unit/test_compose.py) ------------------------------------------------------------
def apt_source(texts: list[str]) -> str:
    """The URI of the main Debian archive that this machine's apt already uses, from the texts of
    /etc/apt/sources.list and sources.list.d/* (one-line `deb URI SUITE ...` or deb822 `URIs:` stanzas),
    so that the base image comes from the same place and no other host is named anywhere."""
    for text in texts:
        for stanza in text.split("\n\n"):
            lines = [ln.strip() for ln in stanza.splitlines() if ln.strip() and not ln.strip().startswith("#")]
            fields = dict(ln.split(":", 1) for ln in lines if ":" in ln and not ln.startswith("deb"))
            fields = {k.strip().lower(): v.strip() for k, v in fields.items()}
            if "uris" in fields and "deb" in fields.get("types", "deb").split():
                suites = fields.get("suites", "").split()
                if BASE_SUITE in suites and "security" not in fields["uris"]:
                    return fields["uris"].split()[0]
            for ln in lines:
                parts = ln.split()
                if parts[0] == "deb":
                    rest = [p for p in parts[1:] if not p.startswith("[")]
                    if len(rest) >= 2 and rest[1] == BASE_SUITE and "security" not in rest[0]:
                        return rest[0]
    raise SmokeError(f"base image: no apt source for Debian {BASE_SUITE} in /etc/apt/sources.list*; set "
                     f"TT_BASE_IMAGE to an image with Python 3.11")


def requirements(pyproject: dict[str, Any]) -> list[str]:
    """The image's packages: the project's dependencies and what its build needs (setuptools, wheel)."""
    build = pyproject.get("build-system", {}).get("requires", ["setuptools"])
    return [*build, "wheel", *pyproject["project"]["dependencies"]]


def smoke_overlay(port: int, run_mode: str) -> str:
    """The smoke's deployment file: configs/compose/sim.toml with a free loopback port and the run mode."""
    return (f'# tt compose-smoke: configs/compose/sim.toml on a free loopback port, {run_mode}.\n'
            f'extends = "sim.toml"\n\n[bus]\nconnect = ["tls/127.0.0.1:{port}"]\n\n'
            f'[router]\nlisten = ["tls/127.0.0.1:{port}"]\n\n[sim_bridge]\nmode = "{run_mode}"\n')


def lab_overlay(port: int) -> str:
    """The smoke's lab deployment file: configs/compose/lab.toml with a free loopback port."""
    return (f'# tt compose-smoke: configs/compose/lab.toml on a free loopback port.\n'
            f'extends = "lab.toml"\n\n[bus]\nconnect = ["tls/127.0.0.1:{port}"]\n\n'
            f'[router]\nlisten = ["tls/127.0.0.1:{port}"]\n')


def in_container(deployment: str) -> str:
    """Where a smoke deployment file is mounted: next to the overlays it extends (compose.yaml's TT_DEPLOYMENT
    picks it)."""
    return f"/app/configs/compose/{deployment}.toml"


def compose_override(services: list[str], context: Path, base: str, pip_args: str,
                     deployments: dict[str, Path]) -> dict[str, Any]:
    """The test override of compose.yaml (JSON is YAML): the build context with the wheels, the base image,
    the host network, and the smoke's deployment files (name -> host path) mounted read-only into every
    container."""
    override: dict[str, Any] = {"services": {}}
    for name in services:
        override["services"][name] = {
            "build": {"context": str(context), "args": {"BASE": base, "PIP_ARGS": pip_args}},
            "network_mode": "host",
            "volumes": [f"{path}:{in_container(deployment)}:ro" for deployment, path in deployments.items()],
        }
    return override


def control_put(identity: str) -> str:
    """A key `identity` publishes in the sim profile: its put must arrive at the operator's listener, or the
    security checks could not see a forgery that got through either."""
    participant = graph.OPERATOR if identity == graph.OPERATOR.name else graph.service(identity)
    key = sorted(link.key for link in participant.publishes if "sim" in link.profiles)[0]
    return key.replace("*", "cam_left")


@dataclass
class Tally:
    """The referee's outcomes, one per ball id (bad serves are the launcher's fault, not served balls)."""

    outcomes: dict[int, str] = field(default_factory=dict)

    def add(self, ball_id: int, outcome: str) -> None:
        self.outcomes.setdefault(ball_id, outcome)

    @property
    def served(self) -> int:
        return sum(1 for o in self.outcomes.values() if o != "bad_serve")

    @property
    def returned(self) -> int:
        return sum(1 for o in self.outcomes.values() if o == "returned")


def compose_command(plugin_works: bool, v1: str | None) -> list[str]:
    """`docker compose` when the CLI has the plugin, else `docker-compose` (v1, Debian's 1.29)."""
    if plugin_works:
        return ["docker", "compose"]
    if v1:
        return [v1]
    raise NoEngineError("tools: neither `docker compose` nor `docker-compose` is installed")


# ---- the steps -------------------------------------------------------------------------------------------
def say(message: str) -> None:
    print(f"[compose-smoke] {message}", flush=True)


def run(cmd: list[str], step: str, *, env: dict[str, str] | None = None, timeout: float = 900.0,
        capture: bool = True, check: bool = True) -> subprocess.CompletedProcess:
    """Run a command for `step`; a failure raises SmokeError with the command's last lines."""
    try:
        proc = subprocess.run(cmd, capture_output=capture, text=True, env=env, timeout=timeout)
    except FileNotFoundError as exc:
        raise SmokeError(f"{step}: {cmd[0]} not found") from exc
    except subprocess.TimeoutExpired as exc:
        raise SmokeError(f"{step}: `{' '.join(cmd[:4])} ...` took more than {timeout:.0f} s") from exc
    if check and proc.returncode != 0:
        tail = "\n".join(((proc.stdout or "") + (proc.stderr or "")).strip().splitlines()[-15:])
        raise SmokeError(f"{step}: `{' '.join(cmd[:5])} ...` exited {proc.returncode}:\n{tail}")
    return proc


def apt_install(packages: list[str], step: str) -> None:
    """Debian's packages, for what this smoke needs (root and apt-get only)."""
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        raise NoEngineError(f"{step}: {packages} missing, and installing them needs root and apt-get")
    say(f"installing {packages} with apt-get")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    run(["apt-get", "update"], step, env=env, timeout=600)
    run(["apt-get", "install", "-y", "--no-install-recommends", *packages], step, env=env, timeout=1200)


def ensure_tools() -> list[str]:
    """The Docker CLI and daemon and a compose, installed from Debian's packages when missing."""
    def plugin() -> bool:
        return shutil.which("docker") is not None and subprocess.run(
            ["docker", "compose", "version"], capture_output=True).returncode == 0

    missing = []
    if not shutil.which("docker") or not (shutil.which("dockerd") or engine_up()):
        missing.append("docker.io")
    if not plugin() and not shutil.which("docker-compose"):
        missing.append("docker-compose")
    if missing:
        apt_install(missing, "tools")
    return compose_command(plugin(), shutil.which("docker-compose"))


def engine_up() -> bool:
    if not shutil.which("docker"):
        return False
    return subprocess.run(["docker", "info"], capture_output=True, timeout=30).returncode == 0


def ensure_daemon(log_path: Path) -> subprocess.Popen | None:
    """A running daemon; the one started here (returned) is stopped by its pid at the end."""
    if engine_up():
        return None
    if os.geteuid() != 0 or not shutil.which("dockerd"):
        raise NoEngineError("engine: no Docker daemon runs and this user cannot start one (dockerd needs root)")
    say(f"starting dockerd (log {log_path})")
    log = open(log_path, "ab")  # noqa: SIM115 (the daemon's log, open while it runs)
    daemon = subprocess.Popen(["dockerd", "--iptables=false", "--ip6tables=false", "--bridge=none"], stdout=log,
                              stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if daemon.poll() is not None:
            tail = "\n".join(log_path.read_text(errors="replace").splitlines()[-10:])
            raise NoEngineError(f"engine: dockerd exited {daemon.returncode}:\n{tail}")
        if engine_up():
            return daemon
        time.sleep(0.5)
    stop_daemon(daemon)
    raise NoEngineError("engine: dockerd did not answer within 60 s")


def stop_daemon(daemon: subprocess.Popen | None) -> None:
    if daemon is None or daemon.poll() is not None:
        return
    daemon.send_signal(signal.SIGTERM)
    try:
        daemon.wait(30)
    except subprocess.TimeoutExpired:
        daemon.kill()
        daemon.wait()


def image_exists(name: str) -> bool:
    return subprocess.run(["docker", "image", "inspect", name], capture_output=True).returncode == 0


def ensure_base(work: Path) -> str:
    """TT_BASE_IMAGE, or BASE_IMAGE made with debootstrap and `docker import` (once)."""
    base = os.environ.get("TT_BASE_IMAGE")
    if base:
        if not image_exists(base):
            run(["docker", "pull", base], "base image")
        return base
    if image_exists(BASE_IMAGE):
        return BASE_IMAGE
    texts = [p.read_text() for p in [Path("/etc/apt/sources.list"), *sorted(Path("/etc/apt/sources.list.d").glob(
        "*"))] if p.is_file() and (p.suffix in (".list", ".sources") or p.name == "sources.list")]
    mirror = apt_source(texts)
    if not shutil.which("debootstrap"):
        apt_install(["debootstrap"], "base image")
    rootfs = work / "rootfs"
    say(f"making {BASE_IMAGE} with debootstrap ({BASE_SUITE}, minbase + {BASE_PACKAGES})")
    try:
        run(["debootstrap", "--variant=minbase", f"--include={BASE_PACKAGES}", BASE_SUITE, str(rootfs), mirror],
            "base image (debootstrap)", timeout=1200)
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
        imported = subprocess.run(["docker", "import", "-", BASE_IMAGE], stdin=tar.stdout, capture_output=True,
                                  text=True)
        tar.wait()
        if imported.returncode != 0:
            raise SmokeError(f"base image: docker import exited {imported.returncode}: {imported.stderr.strip()}")
    finally:
        shutil.rmtree(rootfs, ignore_errors=True)
    return BASE_IMAGE


def fetch_wheels(cache: Path) -> Path:
    """Wheels of every package the image needs, downloaded by the host's pip with its own settings."""
    wheels = cache / "wheels"
    wheels.mkdir(parents=True, exist_ok=True)
    reqs = requirements(tomllib.loads((REPO / "pyproject.toml").read_text()))
    say(f"wheels for {len(reqs)} requirements into {wheels}")
    run([sys.executable, "-m", "pip", "download", "--quiet", "--dest", str(wheels), "--only-binary", ":all:", *reqs],
        "wheels (pip download)", timeout=1200)
    return wheels


def make_context(work: Path, wheels: Path) -> Path:
    """The build context: the packages as they are in the working tree, and the wheels (hard links)."""
    context = work / "context"
    context.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in CONTEXT_PATHS:
        source = REPO / name
        if source.is_dir():
            shutil.copytree(source, context / name, ignore=ignore)
        else:
            shutil.copy2(source, context / name)

    def link(src: str, dst: str) -> None:
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)

    shutil.copytree(wheels, context / "wheels", copy_function=link)
    return context


def credential_names() -> list[str]:
    """The names of the files `tt credentials` writes: none may be in the image."""
    from runtime.bus_config import IDENTITIES
    from runtime.credentials import CA_FILE, USERS_FILE

    return [CA_FILE, USERS_FILE, *(f"{i}.{ext}" for i in IDENTITIES for ext in ("pem", "key", "password"))]


def image_holds_no_credentials(image: str) -> None:
    """Search the built image for any file named like a credential (nothing secret is baked in)."""
    names = credential_names()
    expr = [a for i, name in enumerate(names) for a in ((["-o"] if i else []) + ["-name", name])]
    found = run(["docker", "run", "--rm", "--network", "none", image, "find", "/", "-xdev", "(", *expr, ")",
                 "-type", "f"], "image (credentials)", timeout=300).stdout.split()
    if found:
        raise SmokeError(f"image: {image} holds files named like credentials: {found}")
    say(f"image: no file named like a credential ({len(names)} names searched)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_credentials(directory: Path) -> None:
    run([sys.executable, "-m", "tt.cli", "credentials", str(directory)], "credentials (tt credentials)", timeout=120)


class Compose:
    """One compose project (its own name, so that parallel runs and a user's stack do not meet)."""

    def __init__(self, command: list[str], project: str, files: list[Path], env: dict[str, str]) -> None:
        self.command, self.project, self.env = command, project, env
        self.base = [*command, "--project-name", project, *(a for f in files for a in ("-f", str(f)))]

    def __call__(self, *args: str, step: str, timeout: float = 900.0, capture: bool = True,
                 check: bool = True) -> subprocess.CompletedProcess:
        return run([*self.base, *args], step, env=self.env, timeout=timeout, capture=capture, check=check)

    def containers(self) -> list[tuple[str, str, str]]:
        """(name, service, state) of every container of the project, running or not."""
        out = run(["docker", "ps", "-a", "--filter", f"label=com.docker.compose.project={self.project}", "--format",
                   '{{.Names}}\t{{.Label "com.docker.compose.service"}}\t{{.State}}'], "containers").stdout
        return [tuple(line.split("\t")) for line in out.splitlines() if line.strip()]  # type: ignore[misc]

    def exited(self) -> list[str]:
        return [f"{service} ({state})" for _, service, state in self.containers() if state != "running"]

    def logs(self, lines: int | None = 30) -> str:
        """The last `lines` (None: all) of every container's log (compose v1 needs the profiles named)."""
        tail = ["--tail", str(lines)] if lines is not None else ["--timestamps"]
        return self(*PROFILE_FLAGS, "logs", "--no-color", *tail, step="logs", check=False).stdout


# ---- on the bus ------------------------------------------------------------------------------------------
def bus_for(port: int, credentials: Path, timeout_ms: int = 5000) -> Any:
    from runtime.bus_config import BusConfig

    return BusConfig(mode="client", connect=(f"tls/127.0.0.1:{port}",), credentials=str(credentials),
                     connect_timeout_ms=timeout_ms)


def open_as(port: int, credentials: Path, identity: str, timeout_ms: int = 5000) -> Any:
    from runtime.bus import open_session

    return open_session(bus_for(port, credentials, timeout_ms), identity)


def wait_alive(session: Any, names: list[str], timeout_s: float, compose: Compose) -> float:
    """Wait for every name's liveliness token; a container that exits first fails the step at once."""
    t0 = time.monotonic()
    missing = list(names)
    while missing:
        missing = [n for n in missing
                   if not any(r.ok is not None for r in session.liveliness().get(keys.alive_key(n), timeout=1.0))]
        if not missing:
            break
        dead = compose.exited()
        if dead:
            raise SmokeError(f"liveliness: containers {dead} exited before {missing} came alive:\n{compose.logs()}")
        if time.monotonic() - t0 > timeout_s:
            raise SmokeError(f"liveliness: {missing} not alive within {timeout_s:.0f} s:\n{compose.logs()}")
        time.sleep(1.0)
    return time.monotonic() - t0


def count_outcomes(session: Any, balls: int, timeout_s: float, compose: Compose) -> Tally:
    """The referee's outcomes on tt/sim/outcome until `balls` balls were served."""
    from interfaces.codec import DecodeError

    tally, lock, bad = Tally(), threading.Lock(), [0]

    def on_sample(sample: Any) -> None:
        try:
            msg = keys.decode(str(sample.key_expr), sample.payload.to_bytes())
        except DecodeError:
            bad[0] += 1
            return
        with lock:
            tally.add(msg.ball_id, msg.outcome)
            say(f"ball {msg.ball_id}: {msg.outcome} ({tally.returned}/{tally.served} returned)")

    sub = session.declare_subscriber(keys.SIM_OUTCOME, on_sample)
    t0 = time.monotonic()
    try:
        while True:
            with lock:
                if tally.served >= balls:
                    return tally
            dead = compose.exited()
            if dead:
                raise SmokeError(f"outcomes: containers {dead} exited after {tally.served} balls:\n{compose.logs()}")
            if time.monotonic() - t0 > timeout_s:
                raise SmokeError(f"outcomes: only {tally.served} of {balls} balls served in {timeout_s:.0f} s")
            time.sleep(1.0)
    finally:
        sub.undeclare()


@dataclass
class SecurityCounts:
    """The security checks' counts: tt/security_check.py's attacks on the compose stack (bad logins, forged
    puts by every identity on every key it does not publish, exact and wildcard), then one control put per
    identity on a key it does publish."""

    logins_tried: int = 0
    logins_refused: int = 0
    forgeries_sent: int = 0
    forgeries_delivered: int = 0
    decode_errors_added: int = 0  #: in the services' counters during the attacks: a forgery that got in
    controls_tried: int = 0
    controls_arrived: int = 0
    failures: list[str] = field(default_factory=list)

    def ok(self) -> bool:
        return (not self.failures and self.logins_tried > 0 and self.logins_refused == self.logins_tried
                and self.forgeries_sent > 0 and self.forgeries_delivered == 0 and self.decode_errors_added == 0
                and self.controls_tried > 0 and self.controls_arrived == self.controls_tried)


def control_puts(port: int, credentials: Path, settle_s: float = 1.5) -> dict[str, bool]:
    """Each identity's put on a key it owns, and whether the operator's listener got it."""
    listener = open_as(port, credentials, graph.OPERATOR.name)
    seen: set[bytes] = set()
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        payload = sample.payload.to_bytes()
        if payload.startswith(CONTROL):
            with lock:
                seen.add(payload)

    subscriber = listener.declare_subscriber("tt/**", on_sample)
    arrived = {}
    try:
        time.sleep(settle_s)
        for identity in (*(s.name for s in graph.services_in("sim")), graph.OPERATOR.name):
            session = open_as(port, credentials, identity)
            marker = CONTROL + identity.encode()
            session.put(control_put(identity), marker)
            time.sleep(settle_s)
            session.close()
            with lock:
                arrived[identity] = marker in seen
    finally:
        subscriber.undeclare()
        listener.close()
    return arrived


def security_checks(port: int, credentials: Path) -> SecurityCounts:
    """The attacks of `tt security-check` on the running stack, then the control puts."""
    from tt.security_check import check

    report = check(bus_for(port, credentials), [s.name for s in graph.services_in("sim")])
    counts = SecurityCounts(logins_tried=report.logins_tried, logins_refused=report.logins_refused,
                            forgeries_sent=report.forgeries_sent, forgeries_delivered=report.forgeries_delivered,
                            decode_errors_added=report.decode_errors_added)
    counts.failures += [f"accepted login: {what}" for what in report.accepted_logins]
    counts.failures += [f"delivered: {what}" for what in report.delivered]
    for line in report.lines():
        say(f"security: {line.strip()}")
    arrived = control_puts(port, credentials)
    counts.controls_tried, counts.controls_arrived = len(arrived), sum(arrived.values())
    counts.failures += [f"{identity}'s own put on {control_put(identity)} did not arrive"
                        for identity, ok in arrived.items() if not ok]
    say(f"security: control puts arrived: {counts.controls_arrived}/{counts.controls_tried}")
    return counts


@dataclass
class LabCounts:
    """The lab profile on a machine without the arm and cameras: what ran and what was reported on the bus."""

    services: list[str] = field(default_factory=list)  #: the lab project's containers, by service
    driver_faults: int = 0  #: WamStatus messages with state fault naming the missing CAN interface
    driver_reason: str = ""
    vision_source_missing: bool = False  #: tt/admin/vision/counters answered camera_source_missing >= 1

    def failures(self) -> list[str]:
        out = []
        expected = sorted([graph.ROUTER, *(s.name for s in graph.services_in("lab"))])
        if sorted(self.services) != expected:
            out.append(f"lab: containers {sorted(self.services)}, expected {expected} (no sim_bridge)")
        if not self.driver_faults:
            out.append("lab: no WamStatus fault naming the missing CAN interface")
        if not self.vision_source_missing:
            out.append("lab: vision did not report camera_source_missing on its counters")
        return out


def lab_check(compose: Compose, port: int, credentials: Path, timeout_s: float) -> LabCounts:
    """`--profile lab up`: the router first, then the services; the driver's fault and vision's missing source
    are watched from the router's start on, since each says so for a short while before it exits."""
    from interfaces.codec import DecodeError
    from runtime.service import query_counters

    counts, lock = LabCounts(), threading.Lock()
    compose("--profile", "lab", "up", "-d", "--no-build", graph.ROUTER, step="lab up (router)", timeout=300)
    session = _open_when_up(port, credentials, compose)

    def on_status(sample: Any) -> None:
        try:
            msg = keys.decode(str(sample.key_expr), sample.payload.to_bytes())
        except DecodeError:
            return
        if msg.state == "fault" and "CAN" in msg.reason:
            with lock:
                counts.driver_faults += 1
                counts.driver_reason = msg.reason

    subscriber = session.declare_subscriber(keys.WAM_STATUS, on_status)
    try:
        compose("--profile", "lab", "up", "-d", "--no-build", step="lab up", timeout=300)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                if query_counters(session, "vision", timeout_s=1.0).get("camera_source_missing", 0) >= 1:
                    counts.vision_source_missing = True
            with lock:
                if counts.driver_faults and counts.vision_source_missing:
                    break
            time.sleep(0.2)
    finally:
        subscriber.undeclare()
        session.close()
    counts.services = sorted(service for _, service, _ in compose.containers())
    say(f"lab: containers {counts.services}; driver faults on the bus {counts.driver_faults} "
        f"({counts.driver_reason[:100]!r}); vision camera_source_missing reported: {counts.vision_source_missing}")
    return counts


# ---- the whole run ---------------------------------------------------------------------------------------
@dataclass
class Summary:
    served: int = 0
    returned: int = 0
    alive_s: float = 0.0
    balls_s: float = 0.0
    security: dict[str, Any] = field(default_factory=dict)
    lab: dict[str, Any] = field(default_factory=dict)
    left_after_down: list[str] = field(default_factory=list)
    elapsed_s: float = 0.0
    error: str = ""


def smoke(args: argparse.Namespace, summary: Summary) -> None:
    t0 = time.monotonic()
    cache = Path(os.environ.get("TT_COMPOSE_CACHE", Path.home() / ".cache" / "tt-compose"))
    cache.mkdir(parents=True, exist_ok=True)
    command = ensure_tools()
    daemon = ensure_daemon(cache / "dockerd.log")
    work = Path(tempfile.mkdtemp(prefix="tt-compose-smoke-"))  # 0700
    projects: list[tuple[Compose, str]] = []
    try:
        base = ensure_base(work)
        context = make_context(work, fetch_wheels(cache))
        credentials = work / "credentials"
        make_credentials(credentials)
        port = free_port()
        deployments = {name: work / f"{name}.toml" for name in (SMOKE_DEPLOYMENT, LAB_DEPLOYMENT)}
        deployments[SMOKE_DEPLOYMENT].write_text(smoke_overlay(port, args.run_mode))
        deployments[LAB_DEPLOYMENT].write_text(lab_overlay(port))
        for path in deployments.values():
            path.chmod(0o644)
        services = [graph.ROUTER, *(s.name for s in graph.SERVICES)]
        override = work / "compose.smoke.yaml"
        override.write_text(json.dumps(compose_override(services, context, base, "--no-index --find-links /deps",
                                                        deployments), indent=2))
        files = [REPO / "compose.yaml", override]

        def project(deployment: str, suffix: str) -> Compose:
            env = dict(os.environ, TT_DEPLOYMENT=deployment, TT_CREDENTIALS=str(credentials))
            return Compose(command, f"tt-smoke-{os.getpid()}{suffix}", files, env)

        sim = project(SMOKE_DEPLOYMENT, "")
        projects.append((sim, "sim"))
        say(f"{' '.join(command)}: build (base {base}), then --profile sim up on tls/127.0.0.1:{port}, {args.run_mode}")
        sim("--profile", "sim", "build", "--force-rm", graph.ROUTER, step="build", timeout=1800)
        image_holds_no_credentials(IMAGE)
        sim("--profile", "sim", "up", "-d", "--no-build", graph.ROUTER, step="up (router)", timeout=300)
        session = _open_when_up(port, credentials, sim)
        try:
            sim("--profile", "sim", "up", "-d", "--no-build", step="up", timeout=300)
            alive = [graph.ROUTER, *(s.name for s in graph.services_in("sim"))]
            summary.alive_s = wait_alive(session, alive, args.ready_timeout_s, sim)
            say(f"all alive after {summary.alive_s:.1f} s: {alive}")
            t_balls = time.monotonic()
            tally = count_outcomes(session, args.balls, args.timeout_s, sim)
            summary.balls_s = time.monotonic() - t_balls
            summary.served, summary.returned = tally.served, tally.returned
        finally:
            session.close()
        counts = security_checks(port, credentials)
        summary.security = dataclasses.asdict(counts)
        if not counts.ok():
            raise SmokeError("security: " + "; ".join(counts.failures or ["a count is off"]))
        if summary.returned < args.min_return * summary.served:
            raise SmokeError(f"outcomes: {summary.returned}/{summary.served} returned, below {args.min_return:.0%}")
        if not args.no_lab:
            down(sim, "sim", summary)
            projects.remove((sim, "sim"))
            lab = project(LAB_DEPLOYMENT, "-lab")
            projects.append((lab, "lab"))
            lab_counts = lab_check(lab, port, credentials, args.ready_timeout_s)
            summary.lab = dataclasses.asdict(lab_counts)
            if lab_counts.failures():
                raise SmokeError("; ".join(lab_counts.failures()))
    except SmokeError:
        for compose, _ in projects:  # what the containers said, for whoever reads the failure
            logs = cache / f"{compose.project}.log"
            logs.write_text(compose.logs(lines=None))
            say(f"the containers' logs: {logs}")
        raise
    finally:
        for compose, profile in projects:
            down(compose, profile, summary)
        shutil.rmtree(work, ignore_errors=True)
        stop_daemon(daemon)
        summary.elapsed_s = time.monotonic() - t0
    if summary.left_after_down:
        raise SmokeError(f"down: containers left: {summary.left_after_down}")


def down(compose: Compose, profile: str, summary: Summary) -> None:
    """`down`, then every container of the project that is still there goes into the summary."""
    compose("--profile", profile, "down", "--remove-orphans", "--timeout", "15", step="down", check=False)
    left = [f"{name} ({state})" for name, _, state in compose.containers()]
    summary.left_after_down = sorted({*summary.left_after_down, *left})
    say(f"{profile} down: {len(left)} containers left {left}")


def _open_when_up(port: int, credentials: Path, compose: Compose, timeout_s: float = 120.0) -> Any:
    """The operator's session, retried while the router's container starts."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return open_as(port, credentials, graph.OPERATOR.name, timeout_ms=2000)
        except ConnectionError as exc:
            dead = compose.exited()
            if dead or time.monotonic() > deadline:
                raise SmokeError(f"liveliness: cannot join the router ({exc}); exited: {dead}\n{compose.logs()}") \
                    from exc
            time.sleep(1.0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt compose-smoke", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--balls", type=int, default=10, help="launcher balls to serve (default 10)")
    parser.add_argument("--min-return", type=float, default=0.9, help="fraction that must be returned (0.9)")
    parser.add_argument("--run-mode", choices=graph.RUN_MODES, default="lockstep",
                        help="lockstep (default: deterministic, a loaded machine only slows it) or realtime")
    parser.add_argument("--ready-timeout-s", type=float, default=180.0, help="wait for liveliness [s]")
    parser.add_argument("--timeout-s", type=float, default=900.0, help="wall time for the balls [s]")
    parser.add_argument("--no-lab", action="store_true", help="skip the lab profile's check")
    args = parser.parse_args(argv)
    if args.balls < 1 or not 0.0 <= args.min_return <= 1.0 or not args.ready_timeout_s > 0 or not args.timeout_s > 0:
        print("tt compose-smoke: --balls >= 1, --min-return in [0, 1] and positive timeouts, please", file=sys.stderr)
        return 2
    summary = Summary()
    status = 0
    try:
        smoke(args, summary)
        sec = summary.security
        say(f"PASS: {summary.returned}/{summary.served} returned; bad logins refused {sec['logins_refused']}/"
            f"{sec['logins_tried']}; forgeries delivered {sec['forgeries_delivered']}/{sec['forgeries_sent']}; "
            f"controls arrived {sec['controls_arrived']}/{sec['controls_tried']}; lab: driver faults "
            f"{summary.lab.get('driver_faults', 'not run')}; 0 containers left; "
            f"{summary.elapsed_s:.0f} s")
    except NoEngineError as exc:
        summary.error, status = str(exc), 3
        say(f"SKIP: {exc}")
    except SmokeError as exc:
        summary.error, status = str(exc), 1
        say(f"FAIL: {exc}")
    except KeyboardInterrupt:
        summary.error, status = "interrupted", 1
    print(json.dumps(dataclasses.asdict(summary)), flush=True)
    return status


if __name__ == "__main__":
    with contextlib.suppress(BrokenPipeError):
        sys.exit(main())
