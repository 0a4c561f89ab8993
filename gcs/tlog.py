"""The ground's tlog recorder: every vehicle's GCS-link stream kept as it came, as bytes.

A tlog is what QGroundControl and MAVProxy write: each record an 8-byte big-endian
microsecond stamp and one raw MAVLink frame. Frames are cut from each datagram by their headers
alone (`mavlink_frames`): no message is decoded, so recording costs next to nothing; only the
HEARTBEAT's mode is read, to report vehicles that left OFFBOARD.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from pathlib import Path

from agents import kernelstamp, mavfast


def mavlink_frames(data: bytes):
    """(system id, message id, payload, frame bytes) of each MAVLink 1 or 2 frame in a
    datagram, from the headers alone: no CRC check, no decoding (the tlog keeps the bytes as
    they came). Stops at the first byte that does not start a whole frame."""
    i, n = 0, len(data)
    while i + 8 <= n:
        magic, length = data[i], data[i + 1]
        if magic == 0xFD:
            size = 12 + length + (13 if data[i + 2] & 1 else 0)
            sysid, msgid = data[i + 5], int.from_bytes(data[i + 7:i + 10], "little")
            payload = data[i + 10:i + 10 + length]
        elif magic == 0xFE:
            size = 8 + length
            sysid, msgid, payload = data[i + 3], data[i + 5], data[i + 6:i + 6 + length]
        else:
            return
        if i + size > n:
            return
        yield sysid, msgid, payload, data[i:i + size]
        i += size


# what the ground asks of each vehicle's GCS link (PX4 sends ATTITUDE and GLOBAL_POSITION_INT
# at 50 Hz there by default, LOCAL_POSITION_NED at 10): the tlog is for looking back, and the
# agents' own 50 Hz beacons are in run.rrd; 5 Hz here, and off (-1) what repeats them:
# LOCAL_POSITION_NED, VFR_HUD (4 Hz: speeds, heading, altitude, climb) and ALTITUDE
GCS_STREAM_HZ = {30: 5.0, 33: 5.0, 32: -1.0, 74: -1.0, 141: -1.0}
DRAIN_S = 0.05  # the socket is read this often, everything waiting at once


class TlogRecorder:
    """Keeps every vehicle's GCS-link stream as a tlog (8-byte big-endian µs stamp + frame),
    as bytes, without parsing messages: only the frame headers are read (system id, and the
    mode from HEARTBEAT). Asks each vehicle it hears for the GCS_STREAM_HZ rates (signed with
    the vehicle's key, `keys`, where it signs MAVLink: from such a vehicle only frames its key
    signed, never replayed, are kept and believed, the rest counted in `rejected`; an unsigned
    HEARTBEAT from anyone else would say the vehicle is disarmed, or take the signed LAND of
    `land`). Wakes every
    DRAIN_S and reads all that waits (not once a datagram: a fleet sends a few hundred a
    second); each frame is stamped with its datagram's arrival time as the kernel took it."""

    def __init__(self, port: int, out_dir: Path, keys: dict[int, bytes] | None = None):
        from pymavlink.dialects.v20 import common as mav

        self._mav, self._keys = mav, dict(keys or {})  # system id → its MAVLink signing key
        self._signed: dict[int, object] = {}

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        kernelstamp.enable(self.sock)  # else each frame is stamped when read (≤ DRAIN_S late)
        self.out_dir = out_dir
        self.files: dict[int, object] = {}
        self._enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        self._stop = False
        self.modes: dict[int, int] = {}
        self.armed: dict[int, bool] = {}  # from each vehicle's HEARTBEAT on its GCS link
        self._addr: dict[int, object] = {}  # where each vehicle's GCS link speaks from
        self.left_offboard: list[tuple[float, int, int]] = []  # (wall s, system id, mode)
        self._asked: dict[int, float] = {}
        self.rejected = 0  # frames for a signing vehicle that its key did not sign (dropped)
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _ask_rates(self, sysid: int, addr) -> None:
        now = time.monotonic()
        if now - self._asked.get(sysid, -1e9) < 5.0:
            return
        self._asked[sysid] = now
        for msg_id, hz in GCS_STREAM_HZ.items():
            interval = 1e6 / hz if hz > 0 else -1.0
            enc = self._encoder(sysid)
            m = enc.command_long_encode(sysid, 1, 511, 0, msg_id, interval, 0, 0, 0, 0, 0)
            try:
                self.sock.sendto(m.pack(enc), addr)
            except OSError:
                pass

    def _encoder(self, sysid: int):
        """What speaks to vehicle `sysid`: signed with its key where it has one (a signing
        vehicle refuses the rest), the shared unsigned encoder otherwise."""
        key = self._keys.get(sysid)
        if key is None:
            return self._enc
        enc = self._signed.get(sysid)
        if enc is None:
            enc = self._signed[sysid] = self._mav.MAVLink(None, srcSystem=255, srcComponent=190)
            enc.signing.secret_key, enc.signing.link_id = key, 1
            enc.signing.sign_outgoing = True
            enc.signing.timestamp = int((time.time() - 1420070400) * 1e5)  # 10 µs since 2015
        return enc

    def _recv(self) -> tuple[bytes, object, float] | None:
        """The next waiting datagram, its sender and its arrival (wall s); None if none."""
        try:
            data, addr, stamp = kernelstamp.recv(self.sock, 65536)
        except (BlockingIOError, InterruptedError):
            return None
        return data, addr, time.time() if stamp is None else stamp

    def _run(self) -> None:
        while not self._stop:
            time.sleep(DRAIN_S)
            while not self._stop:
                try:
                    got = self._recv()
                except OSError:  # e.g. ICMP port unreachable reported on a UDP socket
                    continue
                if got is None:
                    break
                self._record(*got)

    def _record(self, data: bytes, addr, arrived_s: float) -> None:
        stamp = struct.pack(">Q", int(arrived_s * 1e6))
        for sysid, msgid, payload, frame in mavlink_frames(data):
            if sysid in self._keys and not (frame[0] == 0xFD and mavfast.check_signature(
                    self._encoder(sysid).signing, frame, sysid, frame[6])):
                self.rejected += 1
                continue
            f = self.files.get(sysid)
            if f is None:
                path = self.out_dir / f"vehicle-{sysid}.tlog"
                f = self.files[sysid] = open(path, "wb")  # closed in close()
            f.write(stamp + frame)
            if msgid == 0:  # HEARTBEAT: custom_mode (uint32), type, autopilot, base_mode
                hb = bytes(payload[:9]).ljust(9, b"\0")  # MAVLink 2 cuts trailing zeros
                mode = int.from_bytes(hb[:4], "little")
                self.armed[sysid] = bool(hb[6] & 128)
                self._addr[sysid] = addr
                old = self.modes.get(sysid)
                if old is not None and (old >> 16) & 0xFF == 6 and (mode >> 16) & 0xFF != 6:
                    self.left_offboard.append((arrived_s, sysid, mode))
                self.modes[sysid] = mode
                self._ask_rates(sysid, addr)

    def land(self, sysid: int) -> bool:
        """MAV_CMD_NAV_LAND to vehicle `sysid` over its GCS link — the ground's own way to a
        vehicle whose agent is gone. False if that vehicle has not been heard."""
        addr = self._addr.get(sysid)
        if addr is None:
            return False
        nan = float("nan")
        enc = self._encoder(sysid)
        m = enc.command_long_encode(sysid, 1, 21, 0, nan, nan, nan, nan, nan, nan, nan)
        try:
            self.sock.sendto(m.pack(enc), addr)
        except OSError:
            return False
        return True

    def close(self) -> None:
        self._stop = True
        self._t.join(timeout=2)
        self.sock.close()
        for f in self.files.values():
            f.close()
