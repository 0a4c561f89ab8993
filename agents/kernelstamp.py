"""The kernel's arrival time of each UDP datagram (Linux: SO_TIMESTAMPNS, whose ancillary data
is a struct timespec on the realtime clock; Python's socket module does not name it, 35).

A reader that is late (a loaded machine) still knows when each datagram came: the ground's
tlog stamps frames with it, and the mock judges a vehicle's setpoints by it, as PX4 on its own
processor would have read them then.
"""

from __future__ import annotations

import socket
import struct
import sys

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform == "linux" else None)
_TIMESPEC = struct.Struct("@qq")


def enable(sock: socket.socket) -> bool:
    """Ask the kernel to stamp `sock`'s datagrams; False where it cannot (then `recv` gives
    None for the stamp and the reader uses its own clock)."""
    if SO_TIMESTAMPNS is None:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def recv(sock: socket.socket, bufsize: int) -> tuple[bytes, object, float | None]:
    """The next datagram, its sender, and its arrival (wall clock s) or None unstamped.
    Raises as `socket.recvfrom` does (BlockingIOError when none waits)."""
    data, anc, _, addr = sock.recvmsg(bufsize, 64)
    for level, kind, raw in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(raw) >= 16:
            sec, nsec = _TIMESPEC.unpack(raw[:16])
            return data, addr, sec + nsec * 1e-9
    return data, addr, None
