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
from runtime.bus_config import BusConfig

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(tmp_path: Path, port: int, extra: str = "") -> Path:
    path = tmp_path / "deployment.toml"
    path.write_text(f'[bus]\nmode = "client"\nconnect = ["tcp/127.0.0.1:{port}"]\n\n'
                    f'[router]\nlisten = ["tcp/127.0.0.1:{port}"]\n\n' + extra)
    return path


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


def session(port: int) -> zenoh.Session:
    return open_session(BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))


def session_when_up(port: int, timeout: float = 20.0) -> zenoh.Session:
    """A session, retried while the router process is still starting."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return session(port)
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
