"""One MAVLink link of one mock vehicle: its socket, codec (with signing) and counters."""

from __future__ import annotations

import hashlib
import hmac
import logging
import socket
import struct
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import development as mav

from agents import mavfast

log = logging.getLogger(__name__)
SIGNING_EPOCH_S = 1420070400  # MAVLink 2 signing timestamps count 10 µs since 2015-01-01
NEW_STREAM_MAX_AGE = 6_000_000  # a new signed stream may be a minute behind our clock, no more


def signing_clock() -> int:
    """Now, as a MAVLink 2 signing timestamp."""
    return int((time.time() - SIGNING_EPOCH_S) * 1e5)


class Codec(mav.MAVLink):
    """pymavlink's MAVLink, with a signature check that verifies before it remembers.

    pymavlink (2.4.x) records a stream's timestamp before it checks the signature, so one
    forged frame with a far-future timestamp locks the real sender out for good, and forged
    frames from made-up (link, system, component) streams grow its table without bound. Here
    only an authenticated frame touches that state; replays and stale new streams are refused
    as the MAVLink 2 signing spec says.
    """

    def check_signature(self, msgbuf, srcSystem: int, srcComponent: int) -> bool:
        sg = self.signing
        digest = hashlib.sha256(sg.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            return False
        low, high = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        stamp = low + (high << 32)
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = sg.stream_timestamps.get(stream)
        if last is not None:
            if stamp <= last:
                return False  # a replay, or older than what this stream sent already
        elif stamp + NEW_STREAM_MAX_AGE < max(sg.timestamp, signing_clock()):
            return False  # a new stream, over a minute old: a replay of an old capture
        sg.stream_timestamps[stream] = stamp
        sg.timestamp = max(sg.timestamp, stamp)
        return True


@dataclass
class LinkStats:
    rx_datagrams: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    rx_rejected: int = 0  # unsigned or wrongly signed where signing is on
    tx_messages: int = 0
    tx_errors: int = 0


@dataclass
class Link:
    name: str  # "onboard" | "gcs"
    sock: socket.socket
    default_peer: tuple[str, int]
    rates_hz: dict[str, float]
    mav: mav.MAVLink
    # where the link sends once it has heard a valid message: the first sender, kept for good,
    # as PX4 does (mavlink_receiver: with a localhost default partner, the first datagram's
    # address is taken and `_src_addr_initialized` is never reset); messages from anyone else
    # are still obeyed, as unsigned PX4 obeys them
    peer: tuple[str, int] | None = None
    stats: LinkStats = field(default_factory=LinkStats)
    # PX4 sends STATUSTEXT on a link only once it has heard a HEARTBEAT there (checked on PX4
    # SITL: a client that never sends one gets no text, "Disarmed by landing" included)
    heard_heartbeat: bool = False

    def send(self, msg: mav.MAVLink_message) -> None:
        m = self.mav
        try:
            if m.signing.sign_outgoing:  # the timestamp follows the clock, not the count
                m.signing.timestamp = max(m.signing.timestamp, signing_clock())
                buf = msg.pack(m)
            else:  # by struct: pymavlink's bytes at a fraction of its cost
                buf = mavfast.encode_message(msg, m.seq, m.srcSystem, m.srcComponent)
        except Exception:  # a builder produced a field out of its type's range
            log.exception("cannot pack %s", msg.get_type())
            self.stats.tx_errors += 1
            return
        self._sendto(buf)

    def send_fields(self, msg_id: int, fields: tuple) -> None:
        """`send` of a `mavfast` message given its fields in wire order (unsigned links only:
        the caller checks `mav.signing.sign_outgoing`)."""
        m = self.mav
        try:
            buf = mavfast.encode(msg_id, m.seq, m.srcSystem, m.srcComponent, fields)
        except Exception:  # a builder produced a field out of its type's range
            log.exception("cannot pack message %d", msg_id)
            self.stats.tx_errors += 1
            return
        self._sendto(buf)

    def _sendto(self, buf: bytes) -> None:
        self.mav.seq = (self.mav.seq + 1) % 256
        try:
            self.sock.sendto(buf, self.peer or self.default_peer)
            self.stats.tx_messages += 1
        except OSError:
            self.stats.tx_errors += 1


def bytewise_int(v: float) -> float:
    """PX4 sends INT32 parameters bytewise in PARAM_VALUE's float field."""
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


def int_from_bytewise(f: float) -> int:
    return struct.unpack("<i", struct.pack("<f", f))[0]
