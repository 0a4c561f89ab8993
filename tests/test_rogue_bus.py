"""A rogue Zenoh client beside a flying fleet, security off (issue 16's robustness line): wrong
types in commands, a beacon stamped an hour ahead with seq near 2³², absurd finite values, ids
outside the fleet, garbage, and a 4,000-a-second command flood for 5 s. No agent crashes or
leaves OFFBOARD, the real agent stays heard, the formation completes, every refusal is counted.
Agent processes + the mock + a ground harness, on real Zenoh and real UDP."""

from __future__ import annotations

import json
import time

import numpy as np
import psutil
import pytest
from conftest import CONFIGS
from fleet_harness import fly_to_formation, live_fleet
from test_agents_live import _formation_error

from agents.wire import StateBeacon, batch_key, cmd_key, encode_state, neighbour_key

pytestmark = pytest.mark.slow
OFFBOARD = 6 << 16


def _beacon(agent_id: int, seq: int, stamp: float, pos) -> bytes:
    p = np.asarray(pos, float)
    return encode_state(StateBeacon(agent_id, seq, stamp, 6, p, np.zeros(3), p))


def test_a_rogue_client_neither_crashes_stalls_nor_silences_the_fleet() -> None:
    with live_fleet(CONFIGS / "triangle_live.yaml") as f:
        g, w, ids, agents = f["ground"], f["watcher"], f["ids"], f["agents"]
        fleet, data = g.fleet, f["data"]
        offsets = {k + 1: np.array(a["offset_enu_m"], float)
                   for k, a in enumerate(data["agents"])}
        t0 = fly_to_formation(g, ids)
        g.wait_states(ids, "FORMATION", 5)
        time.sleep(max(0.0, t0 - time.time()))
        procs = [psutil.Process(p.pid) for p in agents]
        cpu0 = [sum(p.cpu_times()[:2]) for p in procs]
        time.sleep(1.5)  # the agents' own cost, for the comparison printed below
        quiet = [(sum(p.cpu_times()[:2]) - c) / 1.5 for p, c in zip(procs, cpu0, strict=True)]
        with g.lock:
            before = {i: dict(g.status[i]) for i in ids}
        rogue = g.session  # another session on the ground's router would do the same
        cmd = rogue.declare_publisher(cmd_key(fleet))
        # wrong types: each killed every agent before (TypeError in _on_command)
        for bad in ({"cmd": "hold", "agents": 5, "id": "r1"},
                    {"cmd": "hold", "agents": "2", "id": "r2"},
                    {"cmd": 3, "id": "r3"}, {"cmd": "land", "id": "r4", "sent_s": "now"},
                    [1, 2, 3], "hold"):
            cmd.put(json.dumps(bad))
        cmd.put(b"\xff\x00garbage")
        # agent 2 frozen out for good, before: seq near 2^32, stamp an hour ahead
        now = time.time()
        lockout = _beacon(2, 2**32 - 2, now + 3600.0, [0.0, 0.0, 10.0])
        absurd = _beacon(3, 2**31, now, [3e38, -3e38, 3e38])  # pulled two agents at full speed
        stranger = _beacon(99, 1, now, [1.0, 1.0, 10.0])  # not in the fleet
        for key in (neighbour_key(fleet, 2), batch_key(fleet, [2], "roster")):
            rogue.put(key, lockout)
        for key in (neighbour_key(fleet, 3), batch_key(fleet, [3], "roster")):
            rogue.put(key, absurd)
        rogue.put(batch_key(fleet, [99], "roster"), stranger)
        # the flood: well-formed commands the agents refuse (not READY), 4,000 a second, 5 s
        cpu0 = [sum(p.cpu_times()[:2]) for p in procs]
        start = time.monotonic()
        sent = 0
        while (el := time.monotonic() - start) < 5.0:
            for _ in range(40):
                cmd.put(json.dumps({"cmd": "start_formation", "id": f"f{sent}", "t0": now,
                                    "sent_s": now}))
                sent += 1
            time.sleep(max(0.0, start + sent / 4000 - time.monotonic()))
        flood_rate = sent / el
        cores = [(sum(p.cpu_times()[:2]) - c) / el for p, c in zip(procs, cpu0, strict=True)]
        tf = data["control"]["predefined"]["tf_s"]
        time.sleep(max(0.0, t0 + tf + 2.0 - time.time()))
        err = _formation_error({i: w.pos[i] for i in ids}, offsets)
        while err >= 0.15 and time.time() < t0 + tf + 8.0:
            time.sleep(0.1)
            err = _formation_error({i: w.pos[i] for i in ids}, offsets)
        with g.lock:
            st = {i: dict(g.status[i]) for i in ids}
        assert all(p.poll() is None for p in agents), [p.poll() for p in agents]
        assert all(s["state"] == "FORMATION" for s in st.values()), st
        assert err < 0.15, err
        assert all(w.modes.get(i) == OFFBOARD for i in ids), w.modes
        assert [c for c in w.mode_changes if c[0] >= t0] == []  # never out of OFFBOARD
        for i in ids:
            bus, old = st[i]["bus"], before[i]["bus"]
            # every bad command refused and counted; the flood cut to the host's rate
            assert bus["commands_rejected"] - old["commands_rejected"] >= 5, (i, bus)
            assert bus["commands_dropped"] - old["commands_dropped"] >= sent - 60 - 20 * el
            # agent 2 stays heard (by its stamps: fresh), the liar's beacons are refused
            if i != 2:
                assert st[i]["neighbour_age_s"].get("2") is not None
                assert st[i]["neighbour_age_s"]["2"] < 0.5, st[i]["neighbour_age_s"]
                assert bus["dropped_clock"] > old["dropped_clock"], bus
        assert sum(st[i]["bus"]["dropped_garbled"] - before[i]["bus"]["dropped_garbled"]
                   for i in (1, 2)) >= 2  # the absurd one, at both of its neighbours
        assert sum(st[i]["bus"]["dropped_unknown"] - before[i]["bus"]["dropped_unknown"]
                   for i in ids) >= 3
        late = {i: st[i]["missed_deadlines"] - before[i]["missed_deadlines"] for i in ids}
        periods = {i: st[i]["periods"] - before[i]["periods"] for i in ids}
        print(f"flood {flood_rate:.0f} commands/s for {el:.1f} s ({sent}); agents' cores "
              f"{[round(c, 3) for c in quiet]} before, {[round(c, 3) for c in cores]} during "
              f"it; late periods {late} of {periods}; formation error {err:.3f} m")
