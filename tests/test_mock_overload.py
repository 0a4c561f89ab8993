"""An overloaded mock keeps answering: when its telemetry falls behind (a big fleet's PX4
default streams at boot, a starved machine), one wake-up sends at most `TX_SLICE_S` of it and
the next reads what came first, so a command is acknowledged before the backlog is out (before,
every due message went first, and 60 vehicles' agents waited 11 s to switch streams off)."""

from __future__ import annotations

import socket
import time

import numpy as np
from mockfleet import free_port_block
from pymavlink.dialects.v20 import development as mav

from sitl_mock.server import TX_SLICE_S, MockServer, Ports

SEND_S = 0.001  # what one telemetry message costs the slow machine of this test


def test_a_command_is_answered_before_a_telemetry_backlog_is_sent() -> None:
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    client.settimeout(2.0)
    base = free_port_block(2)
    ports = Ports(onboard_port=base, onboard_target=client.getsockname()[1], gcs_port=base + 1,
                  gcs_target=9, target_cap=None)  # the GCS link's telemetry goes nowhere
    server = MockServer(np.zeros((1, 3)), (47.397742, 8.545594, 488.0), ports=ports,
                        boot_time_s=0.1)
    due = len(server._heap)  # every stream is due at once at boot
    assert due > 2 * 16
    enc = mav.MAVLink(None, srcSystem=245, srcComponent=190)
    command = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                               mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                               0, 0, 0, 0, 0, 0).pack(enc)
    send = server._send_stream
    calls = []

    def slow_send(*args) -> None:
        calls.append(args)
        if len(calls) == 3:  # the command comes while the backlog is being sent
            client.sendto(command, ("127.0.0.1", base))
        time.sleep(SEND_S)
        send(*args)

    server._send_stream = slow_send
    try:
        server.step()
        first = len(calls)
        # 16 messages take longer than the slice here: the wake-up stops at its first check
        assert SEND_S * 16 > TX_SLICE_S and first < 16 < due / 2
        server.step()
        got = []
        decoder = mav.MAVLink(None)
        while True:
            try:
                data = client.recv(2048)
            except TimeoutError:
                break
            got += [m.get_type() for m in decoder.parse_buffer(data) or []]
            if "COMMAND_ACK" in got:
                break
        assert "COMMAND_ACK" in got
        # what the first wake-up had sent of the onboard link, then the answer: the rest of
        # the backlog (still due) is sent after it
        assert got.index("COMMAND_ACK") <= first
        assert server._tx_behind and server._heap[0][0] <= server.now()
        server._send_stream = send  # the machine is fast again: the backlog goes out
        for _ in range(50):
            server.step()
            if not server._tx_behind:
                break
        assert not server._tx_behind
        # and no stream was lost or doubled on the way: one live entry per running stream
        assert sorted(_live(server)) == sorted(
            (0, li, name) for li, link in enumerate(server.vehicles[0].links)
            for name, hz in link.rates_hz.items() if hz > 0)
    finally:
        server.close()
        client.close()


def _live(server: MockServer) -> list:
    return [e[2] for e in server._heap if e[3] == server._stream_gen.get(e[2], 0)]


def test_interval_churn_keeps_the_stream_heap_small() -> None:
    """SET_MESSAGE_INTERVAL voids a stream's heap entry rather than searching the heap for it;
    thousands of them, with intervals so long the old entries would never come up by
    themselves, leave the heap as small as the streams, each stream once."""
    base = free_port_block(2)
    server = MockServer(np.zeros((1, 3)), (47.397742, 8.545594, 488.0),
                        ports=Ports(onboard_port=base, onboard_target=9, gcs_port=base + 1,
                                    gcs_target=9, target_cap=None), boot_time_s=0.1)
    v = server.vehicles[0]
    streams_running = len(server._heap)
    try:
        for k in range(5000):
            interval = 1e30 if k % 2 else 250_000.0  # 1e24 s, then 4 Hz, and again
            msg = mav.MAVLink_command_long_message(1, 1, 511, 0, mav.MAVLINK_MSG_ID_VFR_HUD,
                                                   interval, 0, 0, 0, 0, 0)
            server._handle(v, v.links[0], msg)
            if k % 100 == 0:
                server.step(max_wait_s=0.0)
        assert len(server._heap) <= streams_running + max(64, streams_running)
        live = _live(server)
        assert len(live) == len(set(live)) == streams_running
    finally:
        server.close()


def test_every_vehicles_socket_is_read_within_a_few_wake_ups_when_the_slice_falls_short() -> None:
    """40 vehicles, each with datagrams waiting, and a receive slice that reads about 8
    sockets a wake-up (each `_receive` made slow): every socket is read within 6 wake-ups, as
    a true round-robin does (starting each wake-up one socket on from the last, the socket at
    the back waited 32 wake-ups: at 100 vehicles, seconds, and their setpoints aged past
    COM_OF_LOSS_T unread)."""
    n = 40
    base = free_port_block(2 * n)
    ports = Ports(onboard_port=base, onboard_target=9, gcs_port=base + n, gcs_target=9,
                  target_cap=None)
    server = MockServer(np.zeros((n, 3)), (47.397742, 8.545594, 488.0), ports=ports,
                        boot_time_s=0.1)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    enc = mav.MAVLink(None, srcSystem=245, srcComponent=190)
    ping = mav.MAVLink_ping_message(0, 0, 0, 0).pack(enc)
    receive, read = server._receive, []
    clock = [0.0]  # each read takes 1 ms of the mock's clock (not of this busy machine's)

    def slow_receive(row, li, limit, deadline):
        read.append(row)
        clock[0] += 0.001
        return receive(row, li, 1, deadline)  # one datagram a turn: the socket stays readable

    server._receive = slow_receive
    server.now = lambda: clock[0]
    try:
        for i in range(n):
            for _ in range(20):
                tx.sendto(ping, ("127.0.0.1", base + i))
        time.sleep(0.2)
        ready = sorted((i, 0) for i in range(n))
        seen_by: dict[int, int] = {}
        for wake in range(12):
            read.clear()
            server._receive_ready(ready, server.now() + 0.008)
            assert len(read) == 8, len(read)  # the slice falls short of the sockets
            for row in read:
                seen_by.setdefault(row, wake)
        assert sorted(seen_by) == list(range(n))
        assert max(seen_by.values()) <= 6, seen_by
    finally:
        tx.close()
        server.close()


def _offboard_vehicle():
    """A one-vehicle mock whose vehicle flies OFFBOARD, and a client that streams to it."""
    from sitl_mock.px4 import Mode

    base = free_port_block(2)
    server = MockServer(np.zeros((1, 3)), (47.397742, 8.545594, 488.0),
                        ports=Ports(onboard_port=base, onboard_target=9, gcs_port=base + 1,
                                    gcs_target=9, target_cap=None), boot_time_s=0.1)
    ap = server.vehicles[0].ap
    ap.armed, ap.mode = True, Mode.OFFBOARD
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    enc = mav.MAVLink(None, srcSystem=245, srcComponent=190)
    setpoint = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0b110111000111, 0, 0, 0, 0.2, 0.0, 0.0, 0, 0, 0, 0, 0).pack(enc)

    def send() -> None:
        client.sendto(setpoint, ("127.0.0.1", base))

    send()
    for _ in range(5):
        server.step(max_wait_s=0.02)
    assert ap.setpoint is not None and ap.mode is Mode.OFFBOARD
    return server, client, send, ap, Mode


def test_a_stalled_mock_keeps_offboard_for_setpoints_that_came_in_time() -> None:
    """The mock's loop stalls 1.5 s (> COM_OF_LOSS_T) while the agent's setpoints keep coming
    at 50 Hz: they wait unread. Its next physics tick reads them before it judges the stream
    and, by their kernel stamps, finds the newest a few ms old: the vehicle stays in OFFBOARD,
    as PX4 on its own processor does. (Judged by when the mock got round to reading them, a
    100-drone CI run lost a vehicle's OFFBOARD this way.)"""
    server, client, send, ap, Mode = _offboard_vehicle()
    try:
        end = time.monotonic() + 1.5
        while time.monotonic() < end:  # the mock does nothing meanwhile
            send()
            time.sleep(0.02)
        now = server.now()
        server._tick(now)  # the tick first, before any read of the wake-up
        assert ap.mode is Mode.OFFBOARD
        assert now - ap.setpoint.t_s < 0.2
    finally:
        server.close()
        client.close()


def test_a_stalled_mock_still_fails_over_a_stream_that_stopped() -> None:
    """The stream's last setpoint came 1.5 s ago and waited unread through the stall: read
    now, it is judged by when it came, and the vehicle leaves OFFBOARD (its failsafe) at once,
    never kept on by a late read."""
    server, client, send, ap, Mode = _offboard_vehicle()
    try:
        send()  # the last one; then the agent is gone
        time.sleep(1.5)
        server._tick(server.now())
        assert ap.mode is not Mode.OFFBOARD
        assert server.vehicles[0].links[0].stats.rx_datagrams >= 2  # it was read, and refused
    finally:
        server.close()
        client.close()
