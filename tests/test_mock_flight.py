"""Real clients fly the mock over real UDP: MAVSDK (its native API) and pymavlink. The same
tests fly PX4 SITL (marker `px4`, when PX4_BIN is set): the mock is held to what PX4 does."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time

import pytest
from mockfleet import ROOT, backends, running_vehicles
from pymavlink import mavutil

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("backend", backends())
def test_mavsdk_flies_several_vehicles_of_one_mock_at_once(backend: str) -> None:
    n = 3
    with running_vehicles(n, backend) as (ports, proc):
        clients = [subprocess.Popen(
            [sys.executable, str(ROOT / "tests/clients/mavsdk_flight.py"), ports.client_url(i),
             "120"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for i in range(n)]
        results = []
        for c in clients:
            out, err = c.communicate(timeout=150)
            assert c.returncode == 0, err[-3000:]
            results.append(json.loads(out.strip().splitlines()[-1]))
        assert proc.poll() is None, "the mock died"
    assert sorted(r["system_id"] for r in results) == [1, 2, 3]
    for r in results:
        assert r["armed"] is True
        assert r["takeoff_alt_m"] > 2.0
        assert "OFFBOARD" in r["offboard_mode"]
        assert 0.6 < r["vel_north_m_s"] < 1.05, json.dumps(results)  # PX4 creeps: ~80 % at first
        assert 2.0 < r["moved_north_m"] < 4.5
        assert "ON_GROUND" in r["landed_state"]


def _ack(c, cmd: int, timeout: float = 3.0) -> int | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.command == cmd:
            return m.result
    return None


def _wait(c, pred, timeout: float, types=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = c.recv_match(type=types, blocking=True, timeout=0.2)
        if m is not None and pred(m):
            return m
    return None


def _heartbeats(c) -> threading.Event:
    """Send a GCS HEARTBEAT at 1 Hz on `c` until the returned event is set."""
    stop = threading.Event()

    def beat() -> None:
        while not stop.is_set():
            c.mav.heartbeat_send(6, 8, 0, 0, 4)  # GCS, INVALID autopilot, ACTIVE
            stop.wait(1.0)

    threading.Thread(target=beat, daemon=True).start()
    return stop


@pytest.mark.parametrize("backend", backends())
def test_pymavlink_flies_the_stock_flow(backend: str) -> None:
    with running_vehicles(2, backend) as (ports, proc):
        for i in range(2):  # each vehicle answers as its own system; the second one flies
            c = mavutil.mavlink_connection(ports.client_url(i, "udpin:"), source_system=245,
                                           source_component=190)
            hb = c.wait_heartbeat(timeout=5)
            assert hb is not None and hb.get_srcSystem() == i + 1
            c.target_system, c.target_component = i + 1, 1
            beats = _heartbeats(c)  # a GCS: PX4 sends its texts only to a link that has one
            assert _wait(c, lambda m: m.onboard_control_sensors_health & 0x10000000, 5,
                         "SYS_STATUS") is not None
            c.mav.command_long_send(i + 1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            assert _ack(c, 400) == 0
            if i == 0:
                c.mav.command_long_send(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
                assert _ack(c, 400) == 0
                assert _wait(c, lambda m: not m.base_mode & 128, 3, "HEARTBEAT") is not None
                beats.set()
                c.close()
                continue
            c.mav.command_long_send(i + 1, 1, 22, 0, *([math.nan] * 7))
            assert _ack(c, 22) == 0
            up = _wait(c, lambda m: m.relative_alt > 2200, 20, "GLOBAL_POSITION_INT")
            assert up is not None

            def sp(vn: float, c=c, sysid=i + 1) -> None:
                c.mav.set_position_target_local_ned_send(0, sysid, 1, 1, 0x09C7, 0, 0, 0,
                                                         vn, 0, 0, 0, 0, 0, 0, 0)

            sp(0.0)
            c.mav.command_long_send(i + 1, 1, 176, 0, 129, 6, 0, 0, 0, 0, 0)
            assert _ack(c, 176) == 0
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                sp(1.0)
                while c.recv_match(blocking=False) is not None:  # keep the socket drained
                    pass
                time.sleep(0.02)
            hb = _wait(c, lambda m: True, 2, "HEARTBEAT")
            assert hb.custom_mode == 6 << 16 and hb.base_mode == 145
            vel = _wait(c, lambda m: m.vx > 0.5, 2, "LOCAL_POSITION_NED")
            assert vel is not None
            c.mav.command_long_send(i + 1, 1, 21, 0, *([math.nan] * 7))
            assert _ack(c, 21) == 0
            t = _wait(c, lambda m: "Disarmed by landing" in m.text, 30, "STATUSTEXT")
            assert t is not None
            beats.set()
            c.close()
        assert proc.poll() is None


@pytest.mark.parametrize("backend", backends())
def test_texts_go_only_to_a_link_that_sent_a_heartbeat(backend: str) -> None:
    """PX4 (checked on SITL) says nothing on a link until it has heard a HEARTBEAT there; and
    it takes a take-off command while disarmed as a mode change."""
    with running_vehicles(1, backend) as (ports, proc):
        c = mavutil.mavlink_connection(ports.client_url(0, "udpin:"), source_system=245,
                                       source_component=190)
        assert c.wait_heartbeat(timeout=5) is not None
        c.target_system, c.target_component = 1, 1

        def drain(seconds: float) -> None:  # an unread socket's buffer fills and the kernel
            deadline = time.monotonic() + seconds  # then drops what comes next (the reply)
            while time.monotonic() < deadline:
                c.recv_match(blocking=True, timeout=0.1)

        def arm_disarm_texts() -> list[str]:  # PX4 says "Armed/Disarmed by external command"
            drain(0.3)
            got = []
            for arm in (1, 0):
                c.mav.command_long_send(1, 1, 400, 0, arm, 0, 0, 0, 0, 0, 0)
                deadline = time.monotonic() + 1.5
                while time.monotonic() < deadline:
                    m = c.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
                    if m is not None:
                        got.append(m.text.strip())
            return got

        drain(3.0)  # booted: arming is accepted
        assert arm_disarm_texts() == []
        beats = _heartbeats(c)
        drain(1.5)
        said = arm_disarm_texts()
        # PX4 also takes NAV_TAKEOFF while disarmed: the mode changes, nothing else (measured)
        drain(0.3)
        c.mav.command_long_send(1, 1, 22, 0, *([math.nan] * 7))
        assert _ack(c, 22) == 0
        hb = _wait(c, lambda m: m.get_srcSystem() == 1 and (m.custom_mode >> 24) == 2, 3,
                   "HEARTBEAT")
        beats.set()
        c.close()
        assert proc.poll() is None
        assert "Armed by external command" in said, said
        assert "Disarmed by external command" in said, said
        assert hb is not None and (hb.custom_mode >> 16) & 0xFF == 4, "not in AUTO.TAKEOFF"
        assert not hb.base_mode & 128, "armed by a take-off command"


def test_the_agent_link_hears_only_the_streams_it_reads() -> None:
    """PymavlinkLink switches off every stream it does not read, those with ids above 255
    (ODOMETRY, OPEN_DRONE_ID_*) and those its dialect does not know (CURRENT_MODE) included,
    and gets GLOBAL_POSITION_INT at the control rate. What the vehicle sends is counted both
    where the link decodes it and where it leaves a frame undecoded (`_wanted_only`)."""
    import collections

    import numpy as np
    from mockfleet import running_mock

    from agents.links.pymavlink_link import WANTED_IDS, PymavlinkLink

    with running_mock(1) as (ports, _proc):
        link = PymavlinkLink(ports.client_url(0), (47.397742, 8.545594, 488.0), 1,
                             position_hz=50.0)
        heard: collections.Counter = collections.Counter()
        read, wanted_only, position = link._read, link._wanted_only, link._position_frame

        def counting(now):
            got = read(now)
            for m in got or ():
                heard[m.get_type()] += 1
            return got

        def positions(data, now):  # the short path: a position frame, no message object
            taken = position(data, now)
            if taken:
                heard["GLOBAL_POSITION_INT"] += 1
            return taken

        def skipping(data, parts, now):
            for msg_id, system, *_ in parts:
                if msg_id not in WANTED_IDS and system == 1:
                    heard[f"undecoded #{msg_id}"] += 1
            return wanted_only(data, parts, now)

        link._read, link._wanted_only, link._position_frame = counting, skipping, positions
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 9.0:
                if time.monotonic() - t0 < 6.0:
                    heard.clear()  # settling: streams are switched off as they show up
                link.poll()
                link.send_velocity_enu(np.zeros(3))
                time.sleep(0.02)
        finally:
            link.close()
    per_s = {k: v / 3.0 for k, v in heard.items()}
    assert 40.0 <= per_s.get("GLOBAL_POSITION_INT", 0.0) <= 60.0, per_s
    allowed = {"GLOBAL_POSITION_INT", "SYS_STATUS", "EXTENDED_SYS_STATE", "HEARTBEAT",
               "HOME_POSITION", "COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE"}
    assert set(per_s) <= allowed, per_s
    assert sum(per_s.values()) < 60.0, per_s


def test_fifteen_vehicles_of_one_mock_pair_with_their_fifteen_agent_links() -> None:
    """Over 10 vehicles (PX4 SITL sends instances from 9 on to one port, 14549): the mock as
    `gcs launch` runs it gives each vehicle its own agent port, the config's URL for the mock
    names it, and every one of 15 agent links hears its own vehicle (system id) and only it;
    `gcs check` refuses such a fleet on PX4 SITL, which cannot do it."""
    from mockfleet import running_mock

    from agents.config import VehiclesConfig
    from agents.links.pymavlink_link import PymavlinkLink

    n = 15
    with running_mock(n, "--one-port-per-vehicle") as (ports, _proc):
        vc = VehiclesConfig(backend="mock", base_port=ports.onboard_target)
        assert len({vc.url_for(i) for i in range(n)}) == n
        links = [PymavlinkLink(vc.url_for(i), (47.397742, 8.545594, 488.0), i + 1,
                               position_hz=10.0) for i in range(n)]
        try:
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:
                tels = [link.poll() for link in links]
                if all(t.connected and t.last_position_s > 0 for t in tels):
                    break
                time.sleep(0.05)
            assert [t.system_id for t in tels] == list(range(1, n + 1)), \
                [(t.connected, t.system_id) for t in tels]
            assert all(t.last_position_s > 0 for t in tels)
        finally:
            for link in links:
                link.close()
    px4 = VehiclesConfig(backend="px4_sitl")
    assert px4.url_for(12) == px4.url_for(9)  # PX4's convention, kept for PX4
