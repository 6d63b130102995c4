"""A CAN bus between two processes of one user over a Unix socket: the simulated WAM's wire.

This kernel has no vcan, and python-can's own cross-process interfaces (udp_multicast, TCP bridges) are open
to every user of the machine, or to the network: whoever can send to them can command the arm. This
transport is not: the socket lives in a directory that must be owned by this user with mode 0700 (checked
on both ends, created so if missing), the socket file is 0600, and the listening side also refuses a peer
whose kernel-reported uid (SO_PEERCRED) is not its own. So only this user's processes can reach the
simulated pucks, as only the host on the WAM's cable can reach the real ones.

One frame per SOCK_SEQPACKET datagram (message boundaries kept): the 11-bit identifier as 2 bytes little
endian, then 0..8 data bytes. `UnixCanBus` is a python-can bus (BusABC) over one connected socket, so the
barrett backend uses it exactly as it uses SocketCAN.
"""

from __future__ import annotations

import contextlib
import os
import socket
import stat
import struct
import time
from pathlib import Path

import can

SOCKET_NAME = "pucks.sock"  #: the listening socket inside the directory
_ID = struct.Struct("<H")


class CanSocketError(OSError):
    """The socket directory is not private to this user, or nothing listens there."""


def private_dir(directory: str | Path, create: bool = False) -> Path:
    """`directory` after checking that only this user can use it (owner = us, no group/other bits, not a
    symlink); with create, make it with mode 0700 first if it does not exist."""
    path = Path(directory)
    if create and not path.exists():
        path.mkdir(mode=0o700, parents=True)
        os.chmod(path, 0o700)  # mkdir's mode is masked by the umask
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        raise CanSocketError(f"CAN socket directory {path} does not exist (is sim_bridge with pucks running?)") \
            from None
    if stat.S_ISLNK(info.st_mode) or not stat.S_ISDIR(info.st_mode):
        raise CanSocketError(f"CAN socket directory {path} is not a directory (a symlink is refused)")
    if info.st_uid != os.getuid():
        raise CanSocketError(f"CAN socket directory {path} belongs to uid {info.st_uid}, not to this user "
                             f"({os.getuid()}): refused, another user could command the arm")
    if info.st_mode & 0o077:
        raise CanSocketError(f"CAN socket directory {path} has mode {stat.S_IMODE(info.st_mode):04o}; it must be "
                             f"0700 (chmod 700 {path}): others could command the arm")
    return path


def listen(directory: str | Path) -> socket.socket:
    """A listening socket in the private `directory` (created 0700 if missing; a stale socket is replaced)."""
    path = private_dir(directory, create=True) / SOCKET_NAME
    if path.exists() or path.is_symlink():
        path.unlink()
    server = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    old = os.umask(0o177)
    try:
        server.bind(str(path))
    finally:
        os.umask(old)
    os.chmod(path, 0o600)
    server.listen(1)
    return server


def peer_uid(sock: socket.socket) -> int:
    """The uid of the process at the other end, as the kernel reports it (SO_PEERCRED)."""
    creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", creds)[1]


def accept(server: socket.socket) -> socket.socket | None:
    """The next connection, or None (and closed) if its peer is another user."""
    conn, _ = server.accept()
    if peer_uid(conn) != os.getuid():
        conn.close()
        return None
    return conn


def connect(directory: str | Path, timeout_s: float = 30.0) -> socket.socket:
    """A socket connected to the listener in the private `directory`, waiting up to timeout_s for it to appear
    (the processes of a stack start in any order); a directory that is not private fails at once."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            path = private_dir(directory) / SOCKET_NAME
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                sock.connect(str(path))
            except (FileNotFoundError, ConnectionRefusedError) as exc:
                sock.close()
                raise CanSocketError(f"nothing listens on {path}: {exc.strerror or exc}") from None
            return sock
        except CanSocketError as exc:
            if Path(directory).exists() and "listens" not in str(exc) or time.monotonic() >= deadline:
                raise
            time.sleep(0.1)


def encode_frame(can_id: int, data: bytes) -> bytes:
    if not 0 <= can_id <= 0x7FF or len(data) > 8:
        raise ValueError(f"CAN frame: identifier {can_id:#x} (11 bits) and at most 8 bytes, got {len(data)}")
    return _ID.pack(can_id) + bytes(data)


def decode_frame(datagram: bytes) -> tuple[int, bytes] | None:
    """(identifier, data) of a datagram; None if it cannot be a frame."""
    if not 2 <= len(datagram) <= 10:
        return None
    (can_id,) = _ID.unpack_from(datagram)
    if can_id > 0x7FF:
        return None
    return can_id, bytes(datagram[2:])


class UnixCanBus(can.BusABC):
    """python-can bus over a connected Unix socket: `UnixCanBus(channel=directory)` connects to the listener
    there; `UnixCanBus(channel=..., sock=conn)` wraps an accepted connection (the puck simulator's side)."""

    def __init__(self, channel: str, sock: socket.socket | None = None, connect_timeout_s: float = 30.0,
                 **kwargs: object) -> None:
        self._sock = sock if sock is not None else connect(channel, connect_timeout_s)
        self.channel_info = f"unix:{channel}"
        self.closed_by_peer = False
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self._sock.send(encode_frame(msg.arbitration_id, bytes(msg.data)))
        except OSError as exc:
            raise can.CanOperationError(f"CAN over {self.channel_info}: send failed: {exc}") from None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.closed_by_peer:
            return None, False
        try:
            self._sock.settimeout(timeout)
            datagram = self._sock.recv(16)
        except (TimeoutError, BlockingIOError):
            return None, False
        except OSError as exc:
            raise can.CanOperationError(f"CAN over {self.channel_info}: receive failed: {exc}") from None
        if not datagram:
            self.closed_by_peer = True
            return None, False
        frame = decode_frame(datagram)
        if frame is None:
            return None, False
        can_id, data = frame
        return can.Message(arbitration_id=can_id, data=data, is_extended_id=False), False

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()
