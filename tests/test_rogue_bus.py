"""A rogue Zenoh client beside a flying fleet (issue 16), with security on and off: wrong types
in commands, a beacon stamped an hour ahead with seq near 2³², absurd finite values, ids outside
the fleet, garbage, and a command flood for 5 s (4,000 a second; 10,000 with security on, as
issue 16 asks of each); with security on, also commands signed by another key and the
operator's own commands played back. No agent crashes or leaves OFFBOARD, the real agent stays
heard, the formation completes, every refusal is counted (by cause). Agent processes + the
mock + a ground harness, on real Zenoh and real UDP."""

from __future__ import annotations

import json
import time

import numpy as np
import psutil
import pytest
import zenoh
from conftest import CONFIGS
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from fleet_harness import convergence_s, fly_to_formation, live_fleet, settled_error

from agents.beaconseal import HostSigner
from agents.intake import BURST, RATE_PER_S
from agents.signed import seal
from agents.wire import StateBeacon, batch_key, cmd_key, encode_state, neighbour_key

pytestmark = pytest.mark.slow
OFFBOARD = 6 << 16


def _beacon(agent_id: int, seq: int, stamp: float, pos) -> bytes:
    p = np.asarray(pos, float)
    return encode_state(StateBeacon(agent_id, seq, stamp, 6, p, np.zeros(3), p))


@pytest.mark.parametrize("secure", [True, False], ids=["signed", "insecure"])
def test_a_rogue_client_neither_crashes_stalls_nor_silences_the_fleet(secure: bool) -> None:
    with live_fleet(CONFIGS / "triangle_live.yaml", insecure=not secure) as f:
        g, w, ids, agents = f["ground"], f["watcher"], f["ids"], f["agents"]
        fleet, data = g.fleet, f["data"]
        offsets = {k + 1: np.array(a["offset_enu_m"], float)
                   for k, a in enumerate(data["agents"])}
        heard: list[bytes] = []  # the operator's commands, recorded to be played back
        tap = g.session.declare_subscriber(cmd_key(fleet),
                                           lambda s: heard.append(s.payload.to_bytes()))
        genuine: list[tuple[str, bytes]] = []  # agent 2's rosters as sealed, to play back
        tap2 = g.session.declare_subscriber(
            batch_key(fleet, [2], "roster"),
            lambda s: genuine.append((str(s.key_expr), s.payload.to_bytes())))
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
        # (BLOCK: every payload is delivered, so that each can be counted where it lands;
        # with DROP a loaded machine's queues shed a few of a 10,000-a-second flood)
        cmd = rogue.declare_publisher(cmd_key(fleet),
                                      congestion_control=zenoh.CongestionControl.BLOCK)
        # wrong types: each killed every agent before (TypeError in _on_command)
        for bad in ({"cmd": "hold", "agents": 5, "id": "r1"},
                    {"cmd": "hold", "agents": "2", "id": "r2"},
                    {"cmd": 3, "id": "r3"}, {"cmd": "land", "id": "r4", "sent_s": "now"},
                    [1, 2, 3], "hold"):
            cmd.put(json.dumps(bad))
        cmd.put(b"\xff\x00garbage")
        forger = Ed25519PrivateKey.generate()  # not the operator's (security off: anyone's)
        forged = [seal({"cmd": "land", "id": "x1", "sent_s": time.time()}, forger),
                  seal({"cmd": "hold", "id": "x2", "sent_s": time.time()}, forger)
                  ] if secure else []
        replayed = list(heard)  # takeoff, goto_start, start_formation: as the operator sent them
        tap.undeclare()
        tap2.undeclare()
        assert genuine  # every second
        for payload in forged + replayed:
            cmd.put(payload)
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
        if secure:  # agent 2's beacons sealed by a session of the rogue's, endorsed by a key
            # that is not agent 2's, and agent 2's own roster of a second ago played back
            liar = HostSigner(fleet, {2: Ed25519PrivateKey.generate()})
            rogue.put(liar.key, liar.endorsement)
            for key in (neighbour_key(fleet, 2), batch_key(fleet, [2], "roster")):
                rogue.put(key, liar.seal(key, _beacon(2, 2**31, time.time(), [0, 0, 30])))
            rogue.put(*genuine[-1])
        # the flood: well-formed commands the agents refuse (unsigned, or with security off
        # not READY), 10,000 or 4,000 a second, 5 s
        rate = 10_000 if secure else 4_000
        cpu0 = [sum(p.cpu_times()[:2]) for p in procs]
        start = time.monotonic()
        sent = 0
        while (el := time.monotonic() - start) < 5.0:
            for _ in range(40):
                cmd.put(json.dumps({"cmd": "start_formation", "id": f"f{sent}", "t0": now,
                                    "sent_s": now}))
                sent += 1
            time.sleep(max(0.0, start + sent / rate - time.monotonic()))
        flood_rate = sent / el
        cores = [(sum(p.cpu_times()[:2]) - c) / el for p, c in zip(procs, cpu0, strict=True)]
        tf, tol = data["control"]["predefined"]["tf_s"], 0.05  # simulation.tolerance_m
        err = settled_error(w, offsets, t0, tf, 0.15)
        with g.lock:
            st = {i: dict(g.status[i]) for i in ids}
        assert all(p.poll() is None for p in agents), [p.poll() for p in agents]
        assert all(s["state"] == "FORMATION" for s in st.values()), st
        assert err < 0.15, err
        assert all(w.modes.get(i) == OFFBOARD for i in ids), w.modes
        assert [c for c in w.mode_changes if c[0] >= t0] == []  # never out of OFFBOARD
        bad = 7 + len(forged)
        for i in ids:
            bus, old = st[i]["bus"], before[i]["bus"]
            d = {k: bus[k] - old[k] for k in ("commands", "commands_rejected",
                                               "commands_dropped")}
            # every payload counted: taken (the replays, and with security off some of the
            # flood, as the host's rate lets), refused (by cause) or dropped
            assert sum(d.values()) >= sent + bad + len(replayed), (i, d)
            assert d["commands_rejected"] >= bad, (i, d)
            assert d["commands"] <= len(replayed) + (0 if secure else BURST + RATE_PER_S * el)
            causes = bus["commands_refused_by"]
            if secure:  # unsigned first: its content is not read
                assert causes.get("bad signature", 0) == len(forged), causes
                assert causes.get("unsigned", 0) >= 6 and causes.get("malformed", 0) >= 1
            else:
                assert causes.get("malformed", 0) >= 7, causes
            # agent 2 stays heard (by its stamps: fresh), the liar's beacons are refused
            if i != 2:
                assert st[i]["neighbour_age_s"].get("2") is not None
                assert st[i]["neighbour_age_s"]["2"] < 0.5, st[i]["neighbour_age_s"]
                if secure:  # 2's beacons: unsigned (the lockout), sealed by a session no key
                    # of 2's endorsed, played back; each heard at least by its roster (by its
                    # id too where the host has not left that to 2's cell: agents/bus/cells.py)
                    by, was = bus["beacons_refused_by"], old["beacons_refused_by"]
                    grew = {c: by.get(c, 0) - was.get(c, 0) for c in by}
                    assert grew.get("unsigned", 0) >= 1 and grew.get("replayed", 0) >= 1 and \
                        grew.get("unknown session", 0) >= 1, grew
                    assert bus["endorsements_refused_by"].get("bad signature", 0) >= 1, bus
                else:
                    assert bus["dropped_clock"] > old["dropped_clock"], bus
        if not secure:  # (with security on: unsigned, above, before their content is read)
            assert sum(st[i]["bus"]["dropped_garbled"] - before[i]["bus"]["dropped_garbled"]
                       for i in (1, 2)) >= 2  # the absurd one, at both of its neighbours
            assert sum(st[i]["bus"]["dropped_unknown"] - before[i]["bus"]["dropped_unknown"]
                       for i in ids) >= 3
        late = {i: st[i]["missed_deadlines"] - before[i]["missed_deadlines"] for i in ids}
        periods = {i: st[i]["periods"] - before[i]["periods"] for i in ids}
        print(f"flood {flood_rate:.0f} commands/s for {el:.1f} s ({sent}); agents' cores "
              f"{[round(c, 3) for c in quiet]} before, {[round(c, 3) for c in cores]} during "
              f"it; late periods {late} of {periods}; formation error {err:.3f} m, within "
              f"{tol} m {convergence_s(w, offsets, t0, tol)} s after t0 (t_f {tf} s)")
