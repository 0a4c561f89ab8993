"""The pymavlink link is bound to its vehicle's address (issue 16's probe: after 2,000 one-byte
datagrams from other ports, pymavlink's `udpin` sent every setpoint to each of them, and a
foreign sender of our system id was heard as our vehicle)."""

from __future__ import annotations

import random
import socket
import time

import numpy as np
from mockfleet import free_port_block
from test_link_position import DATUM, _gpi

from agents.links import pymavlink_link
from agents.links.pymavlink_link import PymavlinkLink


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _drain(s: socket.socket) -> int:
    n = 0
    while True:
        try:
            s.recv(4096)
        except BlockingIOError:
            return n
        n += 1


def _poll_until(link: PymavlinkLink, pred, timeout: float = 2.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        link.poll()
        if pred():
            return True
        time.sleep(0.002)
    return False


def test_the_link_writes_to_its_vehicle_alone_and_hears_nobody_else(monkeypatch) -> None:
    monkeypatch.setattr(pymavlink_link, "REBIND_AFTER_S", 0.5)
    rng = random.Random(3)
    port = free_port_block(1)
    link = PymavlinkLink(f"udpin:127.0.0.1:{port}", DATUM, 1)
    vehicle, rogue, stray = _udp(), _udp(), _udp()
    to_link = ("127.0.0.1", port)
    try:
        for _ in range(200):  # before the vehicle: strays are neither heard nor answered
            stray.sendto(b"\x00", to_link)
        link.poll()
        link.send_velocity_enu(np.array([1.0, 0.0, 0.0]))
        assert link.vehicle_addr is None and not link.telemetry.connected
        assert _drain(stray) == 0

        first = _gpi(rng)
        vehicle.sendto(first, to_link)
        assert _poll_until(link, lambda: link.telemetry.connected)
        assert link.vehicle_addr == vehicle.getsockname()
        pos = link.telemetry.pos_enu_m.copy()
        for k in range(2000):  # in bursts the socket's buffer holds
            stray.sendto(b"\x00", to_link)
            if k % 200 == 199:
                assert _poll_until(link, lambda k=k: link.foreign_datagrams == k + 1)
        for _ in range(20):  # our system id, from elsewhere: a foreign vehicle or a liar
            rogue.sendto(_gpi(rng), to_link)
        assert _poll_until(link, lambda: link.foreign_datagrams == 2020)
        assert np.array_equal(link.telemetry.pos_enu_m, pos)  # not heard
        _drain(vehicle)
        for _ in range(5):
            link.send_velocity_enu(np.array([1.0, 0.0, 0.0]))
        time.sleep(0.05)
        assert _drain(vehicle) == 5  # each setpoint once, to the vehicle alone
        assert _drain(rogue) == 0 and _drain(stray) == 0

        # the vehicle silent past REBIND_AFTER_S (a SITL restarted on a new port): another
        # address sending from its system takes its place
        time.sleep(0.6)
        moved = _gpi(rng)
        rogue.sendto(moved, to_link)
        assert _poll_until(link, lambda: link.vehicle_addr == rogue.getsockname())
        assert not np.array_equal(link.telemetry.pos_enu_m, pos)
        link.send_velocity_enu(np.array([1.0, 0.0, 0.0]))
        time.sleep(0.05)
        assert _drain(rogue) == 1 and _drain(vehicle) == 0
    finally:
        for s in (vehicle, rogue, stray):
            s.close()
        link.close()
