"""Real processes on a private loopback port for integration tests: a deployment file, process start and
stop by pid, waiting for liveliness, and a test session on the same bus."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from runtime.bus import open_session
from runtime.bus_config import IDENTITIES, BusConfig
from tt.credentials import write_credentials

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: The credentials of the deployment written for each port (write_config), for the tests' own sessions.
_CREDENTIALS: dict[int, Path] = {}


def credentials_for(tmp_path: Path) -> Path:
    """This test's credentials (one CA, every identity), made once per tmp_path, as a user's `tt credentials`."""
    directory = tmp_path / "credentials"
    if not (directory / "ca.pem").exists():
        write_credentials(directory, IDENTITIES)
    return directory


def write_config(tmp_path: Path, port: int, extra: str = "", auth: str = "tls") -> Path:
    """A deployment on a private loopback port, secured as the shipped ones are (`auth = "none"`: open)."""
    path = tmp_path / "deployment.toml"
    scheme = "tls" if auth == "tls" else "tcp"
    bus = f'[bus]\nmode = "client"\nconnect = ["{scheme}/127.0.0.1:{port}"]\nauth = "{auth}"\n'
    if auth == "tls":
        _CREDENTIALS[port] = credentials_for(tmp_path)
        bus += f'credentials = "{_CREDENTIALS[port]}"\n'
    path.write_text(bus + f'\n[router]\nlisten = ["{scheme}/127.0.0.1:{port}"]\n\n' + extra)
    return path


def use_credentials(port: int, directory: Path) -> None:
    """The tests' sessions on `port` join with these credentials (a deployment not written by write_config)."""
    _CREDENTIALS[port] = directory


def bus_for(port: int, mode: str = "client") -> BusConfig:
    """The bus of the deployment that write_config wrote for `port` (open if it wrote none)."""
    credentials = _CREDENTIALS.get(port)
    scheme = "tcp" if credentials is None else "tls"
    return BusConfig(mode=mode, connect=(f"{scheme}/127.0.0.1:{port}",),
                     listen=(f"{scheme}/127.0.0.1:0",) if mode == "peer" else (),
                     auth="none" if credentials is None else "tls", credentials=str(credentials or ""))


class Processes:
    """Started processes, ended by their own pids (never anything else)."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = open(self.tmp_path / f"{name}.log", "w")  # noqa: SIM115 (closed with the process)
        env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONUNBUFFERED="1")
        proc = subprocess.Popen([sys.executable, "-m", *args], cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                                env=env)
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.tmp_path / f"{name}.log").read_text()

    def stop(self, name: str, timeout: float = 5.0) -> int:
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)


def session(port: int, identity: str = "tt") -> zenoh.Session:
    """A session on the bus of `port` as `identity` (the operator's tools by default)."""
    return open_session(bus_for(port), identity)


def session_when_up(port: int, timeout: float = 20.0, identity: str = "tt") -> zenoh.Session:
    """A session, retried while the router process is still starting."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return session(port, identity)
        except ConnectionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def wait_alive(s: zenoh.Session, service: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in s.liveliness().get(f"tt/alive/{service}", timeout=1.0)):
            return
        time.sleep(0.1)
    raise TimeoutError(f"{service} did not come alive within {timeout} s")


def is_alive(s: zenoh.Session, service: str) -> bool:
    return any(r.ok is not None for r in s.liveliness().get(f"tt/alive/{service}", timeout=1.0))
