"""The simulated pucks' cross-process wire (runtime/can_unix.py): frames go through, and only this user's
processes get to send them (a private directory, and the peer's kernel-reported uid)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import tempfile
import threading
from pathlib import Path

import can
import pytest

from runtime import can_unix

PLAIN_PYTHON = "/usr/bin/python3"  #: another user cannot run the venv's (it lives under /root)


def test_frames_round_trip_between_two_buses(tmp_path):
    directory = tmp_path / "pucks"
    server = can_unix.listen(directory)
    assert oct(os.stat(directory).st_mode & 0o777) == "0o700"
    assert oct(os.stat(directory / can_unix.SOCKET_NAME).st_mode & 0o777) == "0o600"
    accepted = []
    thread = threading.Thread(target=lambda: accepted.append(can_unix.accept(server)))
    thread.start()
    host = can_unix.UnixCanBus(channel=str(directory))
    thread.join(5.0)
    pucks = can_unix.UnixCanBus(channel=str(directory), sock=accepted[0])
    try:
        frames = [(0x404, b"\x30"), (0x403 | (3 << 5), b"\x01\x02\x03"), (0x7FF, bytes(range(8))), (0x001, b"")]
        for can_id, data in frames:
            host.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        got = [pucks.recv(1.0) for _ in frames]
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == frames
        pucks.send(can.Message(arbitration_id=0x123, data=b"\x80\x00", is_extended_id=False))
        assert bytes(host.recv(1.0).data) == b"\x80\x00"
        assert host.recv(0.01) is None
    finally:
        host.shutdown()
        pucks.shutdown()
        server.close()


def test_a_directory_others_can_enter_is_refused(tmp_path):
    directory = tmp_path / "open"
    directory.mkdir()
    os.chmod(directory, 0o755)
    with pytest.raises(can_unix.CanSocketError, match="mode 0755; it must be 0700"):
        can_unix.listen(directory)
    with pytest.raises(can_unix.CanSocketError, match="0700"):
        can_unix.connect(directory, timeout_s=0.1)


def test_a_symlinked_directory_is_refused(tmp_path):
    real = tmp_path / "real"
    real.mkdir(mode=0o700)
    link = tmp_path / "link"
    link.symlink_to(real)
    with pytest.raises(can_unix.CanSocketError, match="symlink"):
        can_unix.private_dir(link)


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to make a directory of another user")
def test_a_directory_of_another_user_is_refused(tmp_path):
    directory = tmp_path / "theirs"
    directory.mkdir(mode=0o700)
    os.chown(directory, 4321, 4321)
    with pytest.raises(can_unix.CanSocketError, match="belongs to uid 4321"):
        can_unix.private_dir(directory)


@pytest.mark.skipif(os.getuid() != 0 or not os.access(PLAIN_PYTHON, os.X_OK),
                    reason="needs root to start a process as another user, and a system python it can run")
def test_a_peer_of_another_user_is_turned_away():
    """Even past the directory (opened up here on purpose), a connection whose kernel-reported uid is not ours
    is closed before a frame is read."""
    base = Path(tempfile.mkdtemp(prefix="tt-pucks-"))  # pytest's tmp_path is private to root
    directory = base / "pucks"
    os.chmod(base, 0o711)
    server = can_unix.listen(directory)
    os.chmod(directory, 0o711)  # let the other user reach the socket file, to test the uid check itself
    os.chmod(directory / can_unix.SOCKET_NAME, 0o666)
    code = ("import socket, sys\n"
            "s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)\n"
            f"s.connect({str(directory / can_unix.SOCKET_NAME)!r})\n"
            "try:\n"
            "    s.send(b'\\x04\\x04\\x30')\n"
            "    print('closed' if s.recv(16) == b'' else 'answered')\n"
            "except (BrokenPipeError, ConnectionResetError):\n"
            "    print('closed')\n")
    proc = subprocess.Popen([PLAIN_PYTHON, "-c", code], user=4321, group=4321, stdout=subprocess.PIPE, text=True)
    try:
        assert can_unix.accept(server) is None  # refused: the peer is uid 4321
        out, _ = proc.communicate(timeout=10)
        assert out.strip() == "closed"  # the other side saw the connection closed, nothing answered
    finally:
        proc.kill()
        server.close()
        shutil.rmtree(base)


def test_connect_waits_for_the_listener_and_then_gives_up(tmp_path):
    with pytest.raises(can_unix.CanSocketError, match="does not exist"):
        can_unix.connect(tmp_path / "nobody", timeout_s=0.2)
    directory = tmp_path / "late"
    listeners = []
    threading.Timer(0.3, lambda: listeners.append(can_unix.listen(directory))).start()
    sock = can_unix.connect(directory, timeout_s=5.0)
    assert sock.family == socket.AF_UNIX
    sock.close()
    listeners[0].close()


def test_junk_datagrams_are_not_frames():
    assert can_unix.decode_frame(b"") is None and can_unix.decode_frame(b"\x01") is None
    assert can_unix.decode_frame(b"\xff\xff\x00") is None  # identifier beyond 11 bits
    assert can_unix.decode_frame(bytes(11)) is None  # more than 8 data bytes
    with pytest.raises(ValueError, match="11 bits"):
        can_unix.encode_frame(0x800, b"")
