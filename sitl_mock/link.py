"""One MAVLink link of one mock vehicle: its socket, codec (with signing) and counters."""

from __future__ import annotations

import logging
import socket
import struct
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import development as mav

from agents import mavfast

log = logging.getLogger(__name__)
signing_clock = mavfast.signing_clock


class Codec(mav.MAVLink):
    """pymavlink's MAVLink, with a signature check that verifies before it remembers
    (`mavfast.check_signature`)."""

    def check_signature(self, msgbuf, srcSystem: int, srcComponent: int) -> bool:
        return mavfast.check_signature(self.signing, msgbuf, srcSystem, srcComponent)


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
            # by struct: pymavlink's bytes at a fraction of its cost; where the link signs,
            # the timestamp follows the clock, not the count
            sg = m.signing if m.signing.sign_outgoing else None
            if sg is not None:
                sg.timestamp = max(sg.timestamp, signing_clock())
            buf = mavfast.encode_message(msg, m.seq, m.srcSystem, m.srcComponent, sg)
        except Exception:  # a builder produced a field out of its type's range
            log.exception("cannot pack %s", msg.get_type())
            self.stats.tx_errors += 1
            return
        self._sendto(buf)

    def send_fields(self, msg_id: int, fields: tuple) -> None:
        """`send` of a `mavfast` message given its fields in wire order."""
        m = self.mav
        sg = m.signing if m.signing.sign_outgoing else None
        if sg is not None:
            sg.timestamp = max(sg.timestamp, signing_clock())
        try:
            buf = mavfast.encode(msg_id, m.seq, m.srcSystem, m.srcComponent, fields, sg)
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
