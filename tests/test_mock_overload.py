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
        for _ in range(3):
            server.step()
        assert not server._tx_behind
    finally:
        server.close()
        client.close()
