"""How a mock vehicle's sockets are read (a mixin of MockServer): in turns across vehicles,
each datagram parsed on its own, nothing unauthenticated or cut taken for a client's word."""

from __future__ import annotations

import bisect
import logging
import math
import time

from pymavlink.dialects.v20 import development as mav

from agents import kernelstamp, mavfast
from sitl_mock.link import Link

log = logging.getLogger("sitl_mock.server")

RX_BATCH = 16  # datagrams read from one socket before the next readable socket's turn
RECV_BYTES = 1600 * 5  # PX4 SITL reads UDP into buf[1600 * 5]; the rest of a datagram is lost


class Receiving:
    """Mixed into MockServer: uses its vehicles, clock and `_handle`."""

    def _receive_ready(self, ready: list[tuple[int, int]], deadline: float) -> None:
        """Read the readable sockets (sorted) in turns of RX_BATCH datagrams until all are
        drained or `deadline` (RX_SLICE_S from now) has come; each wake-up starts at the socket
        after the last one it read (`_rr`), so that on an overloaded host every socket is read
        within a few wake-ups. (Rotating the start by one a wake-up left a socket at the back
        unread for as many wake-ups as the slice fell short of sockets: a second or more for
        some of 100 vehicles, whose setpoints then aged past COM_OF_LOSS_T unread.)"""
        k = bisect.bisect_right(ready, self._rr)
        ready = ready[k:] + ready[:k]
        while ready:
            more = []
            for key in ready:
                if self._receive(*key, RX_BATCH, deadline):
                    more.append(key)
                self._rr = key
                if self.now() >= deadline:
                    return
            ready = more

    def _receive(self, row: int, li: int, limit: int = RX_BATCH,
                 deadline: float = math.inf) -> bool:
        """Read up to `limit` datagrams from one socket; False once it is drained."""
        v = self.vehicles[row]
        link = v.links[li]
        mock_minus_wall = self.now() - time.time()  # the kernel's stamps on the mock's clock
        for _ in range(limit):
            try:
                data, addr, stamp = kernelstamp.recv(link.sock, RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return False
            except OSError:  # e.g. ICMP port unreachable reported on a UDP socket
                continue
            link.stats.rx_datagrams += 1
            now = self.now()
            # when it came: a mock behind on its reading (a loaded machine) takes a setpoint
            # as PX4, on its own processor, would have taken it then
            arrived = now if stamp is None else min(now, stamp + mock_minus_wall)
            for msg in self._parse(link, data):
                if link.peer is None:  # PX4 keeps its first partner (see Link.peer)
                    link.peer = addr
                link.stats.rx_messages += 1
                if msg.get_msgId() == mav.MAVLINK_MSG_ID_HEARTBEAT:
                    link.heard_heartbeat = True
                try:
                    self._handle(v, link, msg, arrived)
                except Exception:
                    link.stats.rx_bad += 1
                    log.debug("message %s from %s rejected", msg.get_type(), addr,
                              exc_info=True)
            if self.now() >= deadline:
                break
        return True

    _fast = mavfast.Decoder(mav)

    @classmethod
    def _parse(cls, link: Link, data: bytes) -> list:
        """The valid messages of one datagram, parsed on its own: a frame cut at the end of a
        datagram is dropped, not glued to the next datagram (another client's, maybe). Frames
        of unknown message ids are dropped too: pymavlink returns them before it checks their
        CRC or signature, so they must not count as a client having spoken."""
        m = link.mav
        # whole, valid frames of the hot messages only (signed ones checked as pymavlink's
        # parser checks them, `Codec.check_signature`), the rest by pymavlink
        fast = cls._fast.decode(data, None if m.signing.secret_key is None else
                                m.check_signature)
        if fast is not None:
            return fast
        m.buf, m.buf_index, m.expected_length = bytearray(), 0, mav.HEADER_LEN_V1 + 2
        try:
            msgs = m.parse_buffer(data) or []
            if m.buf_len() > 0:
                link.stats.rx_bad += 1  # a truncated frame
        except Exception:  # the parser must never take the loop down
            link.stats.rx_bad += 1
            msgs = []
        m.buf, m.buf_index, m.expected_length = bytearray(), 0, mav.HEADER_LEN_V1 + 2
        good = []
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")):
                    link.stats.rx_rejected += 1
                else:
                    link.stats.rx_bad += 1
            elif isinstance(msg, mav.MAVLink_unknown):
                link.stats.rx_bad += 1
            else:
                good.append(msg)
        return good
