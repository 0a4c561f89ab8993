"""`gcs.ground.Ground` on a real Zenoh session: what it believes of the fleet, and what it keeps."""

from __future__ import annotations

import json
import time

import numpy as np
from conftest import wait_for

from agents.wire import Lifecycle, StateBeacon, ack_key, batch_key, encode_state
from gcs import ground as groundmod
from gcs.ground import Ground, free_tcp_port, session


def _beacon(aid: int, seq: int, stamp: float) -> StateBeacon:
    p = np.array([aid, seq * 0.01, 2.0])
    return StateBeacon(aid, seq, stamp, Lifecycle.FORMATION, p, np.zeros(3), p)


_wait = wait_for


def test_ground_keeps_checked_beacons_in_a_bounded_track(monkeypatch) -> None:
    """Batches decoded in bulk: an impersonating record (an id its key does not name), a
    garbled one and one stamped a day ahead are dropped and counted, never believed; the
    newest beacon per agent is kept, the track holds at most TRACK_MAX_RECORDS (then the
    oldest go), and a non-dict acknowledgement is ignored."""
    monkeypatch.setattr(groundmod, "TRACK_MAX_RECORDS", 40)
    port = free_tcp_port()
    router = session(mode="peer", listen=[f"tcp/127.0.0.1:{port}"])
    client = session(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
    g = Ground("f", router)
    try:
        time.sleep(0.5)  # the sessions meet
        pub = client.declare_publisher(batch_key("f", [1, 2], "all"))
        now = time.time()
        for k in range(30):
            pub.put(encode_state(_beacon(1, k, now + 0.02 * k)) +
                    encode_state(_beacon(2, k, now + 0.02 * k)))
        forged = bytearray(encode_state(_beacon(1, 99, now + 1.0)))
        forged[10] ^= 0xFF  # garbled: the checksum fails
        pub.put(bytes(forged) + encode_state(_beacon(3, 99, now + 1.0)) +  # 3: not in the key
                encode_state(_beacon(2, 100, now + 86400.0)))  # a day ahead
        client.put(ack_key("f", 1), json.dumps([1, 2, 3]))  # not a dict
        client.put(ack_key("f", 1), json.dumps({"id": "x", "agent": 1, "ok": True}))
        client.put(ack_key("f", 1), json.dumps({"id": "x", "agent": 1, "ok": True}))  # a copy's
        assert _wait(lambda: g.dropped >= 3 and len(g.acks_for("x")) == 1)
        time.sleep(0.2)
        assert g.ack_count == 1 and len(g.acks_for("x")) == 1  # one answer per agent
        b = g.beacons
        assert set(b) == {1, 2} and b[1].seq == 29 and b[2].seq == 29
        assert g.beacons[1] is b[1]  # converted once, while unchanged
        np.testing.assert_allclose(g.latest_positions([1, 2]), [[1, 0.29, 2], [2, 0.29, 2]],
                                   rtol=1e-6)
        assert g.latest_positions([1, 2, 3]) is None
        rec = g.track_records()
        assert 40 <= rec.size < 40 + 2  # bounded: the oldest batches went
        assert rec["seq"].max() == 29 and rec["seq"].min() >= 30 - 21
        assert g.dropped == 3
        assert all(isinstance(a, dict) for a in g.acks)
    finally:
        g.close()
        client.close()
        router.close()


def test_operator_commands_are_all_read_and_a_land_wins_over_a_hold() -> None:
    """Commands from another terminal (not this ground's own) are the mission's outcome: a
    hold and a land seen in one poll end the mission (the land), never a hold that waits for
    a land already taken."""
    import pytest

    from agents.wire import cmd_key
    from gcs.supervise import OperatorHold, OperatorStop, check_operator

    port = free_tcp_port()
    router = session(mode="peer", listen=[f"tcp/127.0.0.1:{port}"])
    client = session(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
    g = Ground("f", router)
    try:
        time.sleep(0.5)
        g.send("takeoff")  # our own: not an operator's
        client.put(cmd_key("f"), json.dumps({"cmd": "hold", "id": "a"}))
        client.put(cmd_key("f"), json.dumps({"cmd": "land", "id": "b"}))
        assert _wait(lambda: len(g.operator) == 2)
        with pytest.raises(OperatorStop, match="operator land"):
            check_operator(g)
        check_operator(g)  # nothing left
        client.put(cmd_key("f"), json.dumps({"cmd": "hold", "id": "c", "agents": [2]}))
        assert _wait(lambda: len(g.operator) == 1)
        with pytest.raises(OperatorHold, match=r"agents \[2\]"):
            check_operator(g)
    finally:
        g.close()
        client.close()
        router.close()


def test_the_terminal_view_says_the_phase_and_only_faults_as_faults() -> None:
    """The live view's phase line (which of the five phases, t − t0 against t_f in the
    formation) and its table: a FAULT's reason in the note, a landing's old reason not."""
    from conftest import CONFIGS
    from rich.console import Console

    from agents.config import load
    from gcs.view import LiveView, fleet_table, phase_line

    cfg = load(CONFIGS / "triangle_live.yaml")
    port = free_tcp_port()
    router = session(mode="peer", listen=[f"tcp/127.0.0.1:{port}"])
    g = Ground(cfg.fleet.name, router)
    try:
        g.status.update({
            1: {"agent": 1, "state": "FAULT", "reason": "vehicle left OFFBOARD (now AUTO.RTL)",
                "mode": "AUTO.RTL", "armed": True, "pos_enu_m": [0, 0, 2]},
            2: {"agent": 2, "state": "LANDING", "reason": "vehicle left OFFBOARD (now LAND)",
                "mode": "AUTO.LAND", "armed": True, "pos_enu_m": [4, 0, 1]},
            3: {"agent": 3, "state": "FORMATION", "paused": True, "paused_by": [1],
                "speed_cap_m_s": 0.4, "mode": "OFFBOARD", "armed": True, "pos_enu_m": [1, 4, 3]},
        })
        con = Console(record=True, width=200)
        con.print(phase_line(cfg, g, time.time() - 3.0, "formation"))
        con.print(fleet_table(cfg, g, None))
        text = con.export_text()
        assert "phase 4/5: formation" in text and "(t_f = 8 s)" in text
        assert "vehicle left OFFBOARD (now AUTO.RTL)" in text
        assert "(now LAND)" not in text  # a landing is its state, not a fault note
        assert "formation paused by 1" in text and "speed ≤ 0.40 m/s" in text
        shown = Console(record=True, width=200, force_terminal=True)
        view = LiveView(cfg, shown)
        client = session(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
        try:
            time.sleep(0.5)
            with view:
                view(g, None, "landing")
                g.status[3] = {**g.status[3], "state": "LANDING"}
                for _ in range(2):  # an answer, and the answer to a resent copy
                    client.put(ack_key(cfg.fleet.name, 3),
                               json.dumps({"agent": 3, "cmd": "land", "id": "x", "ok": True}))
                assert _wait(lambda: g.ack_count == 1)
                time.sleep(0.2)
                view._last = 0.0
                view(g, None)
        finally:
            client.close()
        events = [str(t) for t in view.events.lines]
        assert len(events) == 2, events
        assert events[0].endswith("agent 3: FORMATION → LANDING"), events
        assert events[1].endswith("land ok: agent 3"), events
        drawn = " ".join(shown.export_text().split())
        assert "phase 5/5: landing" in drawn and "land ok: agent 3" in drawn
    finally:
        g.close()
        router.close()


def test_the_launchers_watch_stops_on_contact_and_geofence_breach(tmp_path) -> None:
    """`gcs.supervise.Watch` on the fleet's reported positions, as the launcher's every tick
    sees them: fine apart and inside; two bodies closer than their radii; a body closer to a
    column than its radius; a vehicle 1 m above the fence (beyond the 0.5 m breach margin) —
    each named."""
    import pytest
    from conftest import CONFIGS

    from agents.config import load
    from gcs.supervise import MissionFailed, Watch

    cfg = load(CONFIGS / "triangle_live.yaml")  # bodies 0.25 m, fence up to z = 10 m
    text = (CONFIGS / "triangle_live.yaml").read_text()
    (tmp_path / "poles.yaml").write_text(text + "obstacles:\n"
        "  - {type: column, name: p1, center_xy_m: [9, 9], radius_m: 0.2}\n"
        "  - {type: column, name: p2, center_xy_m: [-3, 1], radius_m: 0.2}\n")
    poles = Watch(load(tmp_path / "poles.yaml"))
    port = free_tcp_port()
    router = session(mode="peer", listen=[f"tcp/127.0.0.1:{port}"])
    client = session(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
    g = Ground(cfg.fleet.name, router)
    watch = Watch(cfg)
    try:
        time.sleep(0.5)
        pub = client.declare_publisher(batch_key(cfg.fleet.name, [1, 2, 3], "all"))
        seq = iter(range(1, 100))

        def fly(*pos) -> None:
            k, now = next(seq), time.time()
            pub.put(b"".join(encode_state(StateBeacon(
                i + 1, k, now, Lifecycle.FORMATION, np.array(p, float), np.zeros(3),
                np.array(p, float))) for i, p in enumerate(pos)))
            assert _wait(lambda: all(g.beacons.get(i + 1) is not None and
                                     g.beacons[i + 1].seq == k for i in range(3)))

        fly([0, 0, 2], [4, 0, 2], [1, 4, 3])
        watch.check(g, "formation")  # apart and inside: nothing
        poles.check(g, "formation")
        fly([0, 0, 2], [4, 0, 2], [-3.3, 1.1, 3])  # 0.32 m from p2's axis: 0.12 m from it
        watch.check(g, "formation")
        with pytest.raises(MissionFailed, match=r"formation: contact: agent 3 with obstacle 1 "
                                                r"\(clearance 0.12 m, body 0.25 m\)"):
            poles.check(g, "formation")
        fly([0, 0, 2], [0.3, 0, 2], [1, 4, 3])
        with pytest.raises(MissionFailed, match=r"formation: contact: agents 1 and 2 0.30 m"):
            watch.check(g, "formation")
        fly([0, 0, 2], [4, 0, 2], [1, 4, 11.0])
        with pytest.raises(MissionFailed, match=r"geofence breach: agent 3 .* 1.00 m outside"):
            watch.check(g, "formation")
    finally:
        g.close()
        client.close()
        router.close()


def test_agents_faulted_for_one_reason_are_named_together() -> None:
    """A hundred-drone launch where 26 vehicles are unhealthy says so in one line per reason,
    the agents as runs of ids (before, 26 copies of the same sentence)."""
    import pytest

    from gcs.supervise import MissionFailed, check_faults

    slow = "vehicle not healthy after 30 s (failsafe confirmed=False)"

    class Reported:
        def __init__(self) -> None:
            self.status = {i: {"reason": slow} for i in [*range(3, 22), 27, 28, *range(35, 40)]}
            self.status[50] = {"reason": "vehicle silent"}

        def states(self, ids):
            return {i: "FAULT" if i in self.status else "ARMED" for i in ids}

    with pytest.raises(MissionFailed) as got:
        check_faults(Reported(), list(range(1, 101)), "vehicles healthy")
    assert str(got.value) == (f"vehicles healthy: agent fault agents 3-21,27-28,35-39: {slow}; "
                              "agent 50: vehicle silent")


def test_the_agent_a_key_names() -> None:
    """Every receiver (agent host, ground, dashboard) reads the agent id of a key with one
    function; a key that names none gives None, never an exception."""
    from agents.wire import anchor_key, key_agent_id, state_key, status_key

    assert key_agent_id(state_key("f", 3)) == 3 and key_agent_id(status_key("f", 12)) == 12
    assert key_agent_id(anchor_key("f", 1)) == 1
    assert key_agent_id("fleet/f/agent/x/state") is None
    assert key_agent_id("fleet/f") is None
