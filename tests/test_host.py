"""The agent host: batched control equals each agent alone, safe degradation, the batched bus
on real Zenoh sessions, the ground's tlog frame reader."""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest
from conftest import CONFIGS, wait_for

from agents.config import BusConfig, load
from agents.control.controller import ControllerState, split_state, stack_states
from agents.formation import degrade_scale, detour_at, solve_formation
from agents.ports import BusStats, Telemetry, snapshot_of
from agents.runtime import AgentRuntime
from agents.wire import Lifecycle, StateBeacon, batch_key, encode_state
from gcs.ground import free_tcp_port
from gcs.tlog import mavlink_frames

CFG = load(CONFIGS / "paper_predefined_live.yaml")


class MemBus:
    stats = BusStats()

    def __init__(self) -> None:
        self.latest_ = {}
        self.anchors_ = {}

    def publish_state(self, b) -> None:
        self.latest_[b.agent_id] = (b, time.monotonic())

    def publish_status(self, d) -> None:
        pass

    def publish_ack(self, d) -> None:
        pass

    def latest(self):
        return dict(self.latest_)

    def snapshot(self):
        return snapshot_of(self.latest_)

    def take_commands(self, limit):
        return []

    def publish_anchor(self, msg) -> None:
        self.anchors_[msg["agent"]] = msg

    def anchors(self):
        return dict(self.anchors_)


class FakeLink:
    failsafe_confirmed = True

    def __init__(self, pos) -> None:
        self.telemetry = Telemetry(connected=True, armed=True, mode="OFFBOARD", armable=True,
                                   home_set=True, pos_enu_m=np.array(pos, float),
                                   vel_enu_m_s=np.array([0.3, -0.2, 0.1]))
        self.results: dict = {}
        self.sent: list[np.ndarray] = []

    def poll(self):
        self.telemetry.last_position_s = time.monotonic()
        return self.telemetry

    def send_velocity_enu(self, u) -> None:
        self.sent.append(np.array(u))

    def configure_failsafe(self, action) -> None:
        pass


def _fleet(positions, t0):
    bus = MemBus()
    agents = [AgentRuntime(CFG, a.id, bus, FakeLink(p))
              for a, p in zip(CFG.agents, positions, strict=True)]
    for a in agents:
        a.state, a.t0, a.was_offboard = Lifecycle.FORMATION, t0, True
    for a in agents:  # everyone heard once
        a.begin_step()
        a.pending = None
        a.end_step()
    return agents


def test_degrade_scale_keeps_the_delay_margin() -> None:
    period = 0.02
    assert degrade_scale(0.0, period, period) == 1.0
    assert degrade_scale(0.02, period, period) == pytest.approx(1.0)  # one period: nominal
    nominal = 0.3 + 2 * period
    for age, dt in [(0.1, 0.02), (0.3, 0.02), (0.05, 0.2), (0.4, 0.4)]:
        s = degrade_scale(age, dt, period)
        assert 0 < s < 1
        # gain times total delay (the margin) is what it was at nominal timing
        assert s * (0.3 + age + dt) == pytest.approx(nominal)
    assert degrade_scale(0.5, period, period) < degrade_scale(0.2, period, period)


def test_stack_and_split_states_round_trip() -> None:
    states = [ControllerState.initial(1)._replace(e_v0=np.full((1, 3), float(k)))
              for k in range(4)]
    back = split_state(stack_states(states), 4)
    for a, b in zip(states, back, strict=True):
        np.testing.assert_array_equal(a.e_v0, b.e_v0)
        np.testing.assert_array_equal(a.transition.target, b.transition.target)


class Clock:
    """time.time and time.monotonic of agents.runtime, stepped by hand."""

    def __init__(self) -> None:
        self.t = 1000.0

    def time(self) -> float:
        return self.t

    def monotonic(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


@pytest.mark.parametrize("spread", [0.0, 1.0])
def test_batched_controller_commands_what_each_agent_would_alone(spread, monkeypatch) -> None:
    """One `control_step` for the host's seven agents gives each the command its own N = 1
    call gives, over many periods, avoidance included (starts squeezed near the columns)."""
    import agents.runtime

    clock = Clock()
    monkeypatch.setattr(agents.runtime, "time", clock)
    monkeypatch.setattr(time, "monotonic", clock.monotonic)
    rng = np.random.default_rng(3)
    starts = np.array([a.start_enu_m for a in CFG.agents]) * (1 - spread * 0.3) + \
        rng.normal(0, 0.2, (len(CFG.agents), 3))
    t0 = clock.time() - 1.0
    batched, alone = _fleet(starts, t0), _fleet(starts, t0)
    avoided = 0
    for _ in range(40):
        clock.sleep(0.02)
        for group in (batched, alone):
            for a in group:
                a.begin_step()
        solve_formation(batched)
        for a in alone:
            solve_formation([a])
        for ab, aa in zip(batched, alone, strict=True):
            np.testing.assert_allclose(ab.link.sent[-1], aa.link.sent[-1], atol=1e-9)
            assert ab.h == pytest.approx(aa.h, abs=1e-12)
            avoided += ab.h > 0
            # the two fleets fly the same: move both along their command
            for a in (ab, aa):
                a.link.telemetry.pos_enu_m = a.link.telemetry.pos_enu_m + 0.02 * a.link.sent[-1]
        for group in (batched, alone):
            for a in group:
                a.end_step()
    assert avoided > 0  # the comparison covered the hierarchy, not only the formation


def test_a_silent_agent_stays_an_obstacle_and_a_held_neighbour_pauses_the_formation() -> None:
    agents = _fleet([a.start_enu_m for a in CFG.agents], time.time() - 1.0)
    a1 = agents[0]
    bus = a1.bus
    b2, _ = bus.latest_[2]
    # agent 2 silent for 5 s (its last beacon sampled then), agent 5 holding
    bus.latest_[2] = (b2, time.monotonic() - 5.0)
    b5, rx5 = bus.latest_[5]
    bus.latest_[5] = (StateBeacon(5, b5.seq + 1, b5.stamp_s, Lifecycle.HOLD, b5.pos_enu_m,
                                  b5.vel_enu_m_s, b5.qv_enu_m), rx5)
    a1.begin_step()
    ins = a1.pending
    assert ins.gate == 0.0 and sorted(a1.paused_by) == [2, 5]
    # every other agent is still among the obstacles, agent 2 carried on by at most 1 s
    keys = set(ins.other_keys.tolist())
    assert {a1.key_of[j] for j in (2, 3, 4, 5, 6, 7)} <= keys
    k2 = list(ins.other_keys).index(a1.key_of[2])
    drift = ins.others[k2] - b2.pos_enu_m
    # (the look-ahead of the seed's scheme; the barriers take it as their lag margin instead)
    np.testing.assert_allclose(drift, (1.0 + a1.params.lookahead_s) * b2.vel_enu_m_s)


def test_a_batch_reads_each_rows_others_from_the_snapshot_that_row_read() -> None:
    """`solve_formation` builds every row's obstacles in one call per snapshot read: the
    host's agents sharing one (the live case), or, when a beacon came in between two agents'
    reads, one call for each; each row holds its own snapshot's agents, carried by its own
    period's time, and nothing of itself."""
    from agents.formation import SILENT_DRIFT_S, _others_of

    agents = _fleet([a.start_enu_m for a in CFG.agents], time.time() - 1.0)
    a1, a2, a3 = agents[:3]
    for a in (a1, a2, a3):
        a.begin_step()
    bus = a1.bus
    b7, _ = bus.latest_[7]
    del bus.latest_[7]  # then agent 2 reads a snapshot without agent 7
    a2.begin_step()
    bus.latest_[7] = (b7, time.monotonic())
    shared = a1.pending.snap  # agents 1 and 3 read the same one, as a live host's agents do
    cases = {"shared": [a1.pending, a3.pending._replace(snap=shared)],
             "mixed": [a1.pending, a2.pending]}
    assert 7 in shared[0].tolist() and 7 not in a2.pending.snap[0].tolist()
    for name, ins in cases.items():
        op, ok, keys, ages, ov = _others_of(ins)
        assert op.shape[:2] == ok.shape == keys.shape == ages.shape == ov.shape[:2], name
        for r, i in enumerate(ins):
            ids, pos, vel, sampled = i.snap
            heard = [j for j in ids.tolist() if j != i.agent_id]
            assert sorted(keys[r][ok[r]].tolist()) == sorted(a1.key_of[j] for j in heard)
            assert not ok[r][len(ids):].any() and np.isinf(ages[r][~ok[r]]).all()
            assert (keys[r][~ok[r]] == -2).all() and not op[r][~ok[r]].any()
            for c in np.flatnonzero(ok[r]):  # column c is the snapshot's agent c
                age = i.now_m - sampled[c]
                assert ages[r, c] == pytest.approx(age)
                want = pos[c] + (i.lookahead_s + min(age, SILENT_DRIFT_S)) * vel[c]
                np.testing.assert_allclose(op[r, c], want)
                np.testing.assert_allclose(ov[r, c], vel[c] if age <= SILENT_DRIFT_S else 0.0)
    assert a2.key_of[7] not in _others_of(cases["mixed"])[2][1].tolist()


def test_the_consensus_reads_positions_carried_on_over_their_age() -> None:
    """Own position streamed 30 ms before the period and a neighbour's beacon 80 ms old:
    the consensus reads both where their velocities have taken them since (uncarried, the
    ages add to the vehicle's lag, and the live config's loop rang on after t_f); the
    beacon published says where the vehicle is at its stamp."""
    agents = _fleet([a.start_enu_m for a in CFG.agents], time.time() - 1.0)
    a1, bus = agents[0], agents[0].bus
    b2, _ = bus.latest_[2]
    bus.latest_[2] = (b2, time.monotonic() - 0.08)
    tel = a1.link.telemetry
    a1.link.poll = lambda: tel  # no fresh position this period: the last one, 30 ms old
    tel.last_position_s = time.monotonic() - 0.03
    a1.begin_step()
    ins = a1.pending
    j = a1.neighbours.index(2)
    tf = a1.params.tf_s  # (less the planned detours clear_slots gives this config)
    own = ins.qv + detour_at(a1.detours, 1, ins.t_s, tf) - (tel.pos_enu_m + a1.offset)
    assert np.allclose(own, 0.03 * tel.vel_enu_m_s, atol=0.01 * np.abs(tel.vel_enu_m_s).max())
    assert np.linalg.norm(own) > 0.02 * np.linalg.norm(tel.vel_enu_m_s)  # carried, not raw
    moved = ins.nbrs[j] + detour_at(a1.detours, 2, ins.t_s, tf) - b2.qv_enu_m
    assert np.allclose(moved, 0.08 * b2.vel_enu_m_s, atol=0.01 * np.abs(b2.vel_enu_m_s).max())
    a1.pending = None
    a1.end_step()
    sent, _ = bus.latest_[1]
    assert np.allclose(sent.pos_enu_m - tel.pos_enu_m, own, atol=1e-3)
    assert np.allclose(sent.qv_enu_m, sent.pos_enu_m + a1.offset, atol=1e-5)
    assert abs(sent.stamp_s - time.time()) < 0.02
    # a stalled vehicle link (its position 0.3 s old): sent as it is, stamped when sampled,
    # so that the neighbours see its age, not a carried guess passed off as fresh
    tel.last_position_s = time.monotonic() - 0.3
    a1.begin_step()
    a1.pending = None
    a1.end_step()
    sent, _ = bus.latest_[1]
    assert np.allclose(sent.pos_enu_m, tel.pos_enu_m)
    assert sent.stamp_s == pytest.approx(time.time() - 0.3, abs=0.02)


def test_carried_data_is_never_carried_beyond_its_bound() -> None:
    from agents.formation import CARRY_MAX_S, carried

    p, v = np.array([1.0, 2.0, 3.0]), np.array([2.0, 0.0, -1.0])
    np.testing.assert_allclose(carried(p, v, 0.1), p + 0.1 * v)
    np.testing.assert_allclose(carried(p, v, 30.0), p + CARRY_MAX_S * v)  # stale: bounded
    np.testing.assert_allclose(carried(p, v, -1.0), p)  # a clock step back: not carried back
    many = carried(np.zeros((2, 3)), np.ones((2, 3)), np.array([0.1, 0.2]))
    np.testing.assert_allclose(many[:, 0], [0.1, 0.2])
    bad = carried(p, np.array([np.nan, 1.0, np.inf]), 0.2)  # never a NaN position from it
    np.testing.assert_allclose(bad, p + np.array([0.0, 0.2, 0.0]))
    np.testing.assert_allclose(carried(p, v, float("nan")), p)  # nor from a NaN age
    rows = carried(np.zeros((4, 3)), np.array([[1.0, 0, 0], [np.nan, 1, 0], [1, 0, 0], [1, 0, 0]]),
                   np.array([np.nan, 0.2, 30.0, -1.0]))  # a host's neighbours in one call
    np.testing.assert_allclose(rows, [[0, 0, 0], [0, 0.2, 0], [CARRY_MAX_S, 0, 0], [0, 0, 0]])


def test_a_hosts_neighbours_are_carried_as_carried_carries_them() -> None:
    """`carried_beacons` (Python floats, a host's hot path) gives exactly what `carried` gives
    on the stacked arrays (a zero's sign aside): NaN, negative and stale ages, as Python or
    numpy floats, NaN and infinite velocities, float32 fields as the wire decodes them."""
    from agents.control.consensus import carried_beacons
    from agents.formation import carried

    rng = np.random.default_rng(7)
    for trial in range(200):
        k = int(rng.integers(1, 9))
        ages = rng.uniform(-0.2, 0.8, k)
        ages[rng.random(k) < 0.1] = np.nan
        vel = rng.normal(0.0, 2.0, (k, 3))
        vel[rng.random((k, 3)) < 0.05] = np.nan
        vel[rng.random((k, 3)) < 0.05] = np.inf
        dtype = np.float32 if trial % 2 else np.float64
        used = [(j, StateBeacon(j, 1, 0.0, Lifecycle.FORMATION, rng.normal(size=3),
                                vel[j].astype(dtype), rng.normal(size=3).astype(dtype)),
                 (float(ages[j]), np.float64(ages[j]), np.float32(ages[j]))[trial % 3])
                for j in range(k)]
        want = carried(np.array([st.qv_enu_m for _, st, _ in used]),
                       np.array([st.vel_enu_m_s for _, st, _ in used]),
                       np.array([float(age) for _, _, age in used]))
        got = carried_beacons(used, "qv_enu_m")
        assert got.shape == (k, 3) and got.dtype == np.float64
        np.testing.assert_array_equal(got, want)
    assert carried_beacons([], "qv_enu_m").shape == (0, 3)


def _host(fleet, ids, port, listen: bool, namespace: str | None = None):
    from agents.bus.zenoh_bus import ZenohHost

    ep = f"tcp/127.0.0.1:{port}"
    bus = BusConfig(mode="peer", listen=[ep] if listen else [], connect=[] if listen else [ep],
                    namespace=namespace)
    return ZenohHost(fleet, ids, bus, fleet_ids=[1, 2, 3])


def _beacon(aid: int, stamp: float, seq: int = 1) -> StateBeacon:
    return StateBeacon(aid, seq, stamp, Lifecycle.FORMATION, np.array([aid, 0.0, 2.0]),
                       np.zeros(3), np.array([aid, 1.0, 2.0]))


_wait = wait_for


def test_hosts_exchange_batches_aged_by_their_stamps_on_real_zenoh() -> None:
    fleet = f"host-{uuid.uuid4().hex[:6]}"
    port = free_tcp_port()
    a = _host(fleet, [1, 2], port, listen=True)
    b = _host(fleet, [3], port, listen=False)
    try:
        time.sleep(0.5)
        now = time.time()
        # agent 1 sampled 0.3 s ago (a beacon that waited in a queue), agent 2 now
        a.publish_state(_beacon(1, now - 0.3))
        a.publish_state(_beacon(2, now))
        assert set(a.latest()) == {1, 2}  # local agents see each other at once, in memory
        a.flush()
        assert _wait(lambda: set(b.latest()) == {1, 2})
        got = b.latest()
        age1 = time.monotonic() - got[1][1]
        age2 = time.monotonic() - got[2][1]
        assert 0.29 < age1 < 0.6 and age2 < 0.25  # by stamp, not by arrival
        # a beacon from the future is refused: it cannot claim freshness
        before = b.stats.dropped_clock
        a.publish_state(_beacon(1, time.time() + 3600.0, seq=2))
        a.flush()
        assert _wait(lambda: b.stats.dropped_clock > before)
        assert b.latest()[1][0].seq == 1
        # a record the key does not name, and an id outside the fleet, are refused
        pub = a.session.declare_publisher(batch_key(fleet, [2], "all"))
        pub.put(encode_state(_beacon(1, time.time(), seq=9)))
        assert _wait(lambda: b.stats.dropped_impersonating > 0)
        pub9 = a.session.declare_publisher(batch_key(fleet, [9], "all"))
        pub9.put(encode_state(_beacon(9, time.time())))
        assert _wait(lambda: b.stats.dropped_unknown > 0)
        pub.put(b"\x00" * 50)  # not a whole number of records
        assert _wait(lambda: b.stats.dropped_garbled > 0)
        assert 9 not in b.latest() and b.latest()[1][0].seq == 1
    finally:
        b.close()
        a.close()


def test_a_flushing_hosts_statuses_wait_for_its_flush_on_real_zenoh() -> None:
    """Before any flush a status goes out at once (a host stepped by hand); once a loop
    flushes, statuses and answers go with the period's flush, so that the publisher thread
    runs while the loop sleeps (it took the GIL from the loop's socket calls mid-period)."""
    from agents.wire import status_key

    fleet = f"host-{uuid.uuid4().hex[:6]}"
    port = free_tcp_port()
    a = _host(fleet, [1, 2], port, listen=True)
    b = _host(fleet, [3], port, listen=False)
    got: list[bytes] = []
    sub = b.session.declare_subscriber(status_key(fleet, 1),
                                       lambda s: got.append(s.payload.to_bytes()))
    try:
        time.sleep(0.5)
        a.publish_json(status_key(fleet, 1), {"agent": 1, "n": 0})
        assert _wait(lambda: len(got) == 1)  # no loop yet: at once
        a.flush()
        time.sleep(0.3)  # the publisher has sent the flush's (nothing) and waits again
        a.publish_json(status_key(fleet, 1), {"agent": 1, "n": 1})
        time.sleep(0.5)
        assert len(got) == 1  # held for the flush
        a.flush()
        assert _wait(lambda: len(got) == 2)
        assert b'"n": 1' in got[1]
    finally:
        sub.undeclare()
        b.close()
        a.close()


def test_a_hosts_agents_spread_their_statuses_over_the_periods() -> None:
    """100 agents at 4 Hz in 20 ms periods: about 8 statuses a period, never all 100 in one
    (they were, every 13th period), each agent at its rate; after a 1 s stall one period
    carries them all, and the next ones are spread again."""
    from types import SimpleNamespace

    due = AgentRuntime._status_due
    agents = [SimpleNamespace(agent_id=i, cfg=CFG, next_status_m=0.0) for i in range(1, 101)]
    assert CFG.bus.status_hz == 4.0
    period, counts, per_agent = 0.02, [], np.zeros(100)
    times = [1000.0 + k * period for k in range(500)]
    times += [times[-1] + 1.0 + k * period for k in range(500)]  # a 1 s stall
    for t in times:
        sent = [due(a, t) for a in agents]
        counts.append(sum(sent))
        per_agent += sent
    counts = np.array(counts)
    assert counts[0] == 100  # the first period: every agent says where it is at once
    steady, after = counts[50:500], counts[502:]
    assert steady.max() <= 20 and after.max() <= 20, (steady.max(), after.max())
    assert 7.0 < steady.mean() < 9.0
    assert counts[500] >= 90  # the stall's end: all were due
    rate = per_agent / (len(times) * period)  # about 4 Hz each, over the flown periods
    assert np.all((rate > 3.5) & (rate < 4.5)), rate


def test_two_launches_of_one_fleet_on_one_router_never_hear_each_other() -> None:
    """Same fleet name, same ids, one shared Zenoh router (the worst case: a user who points
    both at one bus): each launch's namespace keeps its beacons and commands to itself."""
    from gcs.ground import Ground, session

    fleet = f"twins-{uuid.uuid4().hex[:6]}"
    port = free_tcp_port()
    router = session(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    hosts = {ns: (_host(fleet, [1, 2], port, False, ns), _host(fleet, [3], port, False, ns))
             for ns in ("run-aaaa", "run-bbbb")}
    grounds = {ns: Ground(fleet, session(mode="client", connect=[f"tcp/127.0.0.1:{port}"],
                                         namespace=ns), keep_track=False) for ns in hosts}
    try:
        time.sleep(0.7)
        for k, (a, _) in enumerate(hosts.values()):
            a.publish_state(_beacon(1, time.time(), seq=10 + k))
            a.flush()
        for k, (_, b) in enumerate(hosts.values()):
            assert _wait(lambda b=b: 1 in b.latest())
            time.sleep(0.3)  # time for the other launch's beacon, were it to come through
            assert b.latest()[1][0].seq == 10 + k and b.stats.received == 1
        grounds["run-aaaa"].send("hold")
        assert _wait(lambda: hosts["run-aaaa"][1].stats.commands == 1)
        time.sleep(0.3)
        assert hosts["run-bbbb"][1].stats.commands == 0
        assert hosts["run-bbbb"][0].ports[1].take_commands(9) == []
    finally:
        for g in grounds.values():
            g.close()
            g.session.close()
        for pair in hosts.values():
            for h in pair:
                h.close()
        router.close()


def test_tlog_frames_are_read_from_headers_alone() -> None:
    from pymavlink.dialects.v20 import common as mav

    m2 = mav.MAVLink(None, srcSystem=4, srcComponent=1)
    hb = mav.MAVLink_heartbeat_message(2, 12, 129, (6 << 16), 4, 3).pack(m2)
    gpi = mav.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9).pack(m2)
    frames = list(mavlink_frames(hb + gpi))
    assert [(s, i) for s, i, _, _ in frames] == [(4, 0), (4, 33)]
    assert frames[0][3] == hb and frames[1][3] == gpi
    assert int.from_bytes(bytes(frames[0][2][:4]).ljust(4, b"\0"), "little") == 6 << 16
    assert list(mavlink_frames(hb + gpi[:-3])) == frames[:1]  # a cut frame is not kept
    assert list(mavlink_frames(b"\x01\x02" + hb)) == []  # garbage: stop, never misread


def test_tlog_recorder_stamps_arrivals_and_sees_offboard_left(tmp_path) -> None:
    """Real UDP: the recorder drains its socket every 50 ms, yet stamps each frame with its
    own arrival, keeps the frames byte for byte, and sees a vehicle leave OFFBOARD."""
    import socket
    import struct

    from pymavlink.dialects.v20 import common as mav

    from gcs.tlog import TlogRecorder

    port = free_tcp_port()  # a free number; the recorder binds UDP on it
    rec = TlogRecorder(port, tmp_path)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    enc = mav.MAVLink(None, srcSystem=3, srcComponent=1)
    sent, frames = [], []
    try:
        for k in range(6):  # OFFBOARD (main mode 6) three times, then AUTO (4)
            f = bytes(mav.MAVLink_heartbeat_message(2, 12, 129, (6 if k < 3 else 4) << 16, 4,
                                                    3).pack(enc))
            sent.append(time.time())
            tx.sendto(f, ("127.0.0.1", port))
            frames.append(f)
            time.sleep(0.013)
        time.sleep(0.2)
    finally:
        tx.close()
        rec.close()
    data = (tmp_path / "vehicle-3.tlog").read_bytes()
    stamps, got, i = [], [], 0
    while i < len(data):
        stamps.append(struct.unpack(">Q", data[i:i + 8])[0] * 1e-6)
        n = 12 + data[i + 9]  # MAVLink 2: header 10 + payload + CRC 2
        got.append(data[i + 8:i + 8 + n])
        i += 8 + n
    assert got == frames
    assert max(abs(a - b) for a, b in zip(stamps, sent, strict=True)) < 0.01
    assert len(rec.left_offboard) == 1
    when, sysid, mode = rec.left_offboard[0]
    assert sysid == 3 and (mode >> 16) == 4 and abs(when - sent[3]) < 0.01


def test_the_recorder_believes_only_what_a_signing_vehicles_key_signed(tmp_path) -> None:
    """Review of issue 16: one unsigned HEARTBEAT from any local process to the GCS port said
    a signing vehicle was disarmed (the ground's fallback landing then skipped it) and moved
    its address (the signed LAND went to the forger). Now the forgery, a wrongly signed copy
    and a replay are dropped and counted; the tlog holds the vehicle's own frames."""
    import socket

    from pymavlink.dialects.v20 import common as mav

    from gcs.tlog import TlogRecorder

    key = bytes(range(32))
    port = free_tcp_port()
    rec = TlogRecorder(port, tmp_path, keys={3: key})
    vehicle, rogue = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    vehicle.bind(("127.0.0.1", 0))

    def heartbeat(armed: bool, signing_key: bytes | None) -> bytes:
        enc = mav.MAVLink(None, srcSystem=3, srcComponent=1)
        if signing_key is not None:
            enc.signing.secret_key, enc.signing.sign_outgoing = signing_key, True
            enc.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        return bytes(mav.MAVLink_heartbeat_message(2, 12, 129 if armed else 1, 6 << 16, 4,
                                                   3).pack(enc))

    try:
        genuine = heartbeat(True, key)
        vehicle.sendto(genuine, ("127.0.0.1", port))
        time.sleep(0.2)
        assert rec.armed.get(3) is True and rec._addr[3] == vehicle.getsockname()
        for f in (heartbeat(False, None), heartbeat(False, bytes(32)), genuine):
            rogue.sendto(f, ("127.0.0.1", port))
        time.sleep(0.2)
        assert rec.armed[3] is True and rec._addr[3] == vehicle.getsockname()
        assert rec.rejected == 3, rec.rejected
    finally:
        vehicle.close()
        rogue.close()
        rec.close()
    assert (tmp_path / "vehicle-3.tlog").read_bytes()[8:] == genuine


def test_port_claims_keep_two_launches_off_each_others_ports(tmp_path) -> None:
    """A port one process has claimed is not handed to another until that process is gone;
    a dead process's claim is taken over."""
    import subprocess
    import sys

    from gcs.portclaim import PortClaims

    mine = PortClaims(tmp_path)
    base = mine.udp_block(4, [41000, 42000])
    assert base == 41000 or base == 42000
    # the same directory, another process: it must skip our block
    code = ("import sys; from pathlib import Path; from gcs.portclaim import PortClaims; "
            f"c = PortClaims(Path({str(tmp_path)!r})); "
            f"print(c.udp_block(4, [{base}, {base} + 500]))")
    got = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=30)
    assert got.stdout.strip() == str(base + 500), got.stderr
    # that process has exited: its claim is stale, ours is not
    assert PortClaims(tmp_path).claim("udp", base + 500)
    mine.release()
    assert PortClaims(tmp_path).udp_block(4, [base]) == base


def test_stale_beacons_cap_the_live_agents_commands() -> None:
    """The live path of the stale-data cap (`solve_formation` with `StaleGuard`): every other
    agent's beacon 0.4 s old (within the neighbour timeout, so the formation runs) caps each
    agent's command at margin / (2 · 0.3 s), the cap is in the status, the flag `degraded`
    goes up the next period; fresh data again and the cap decays away (1 s of age per s)."""
    from agents.formation import NOMINAL_DATA_AGE_S, avoidance_margin
    from agents.wire import FLAG_DEGRADED

    # 12 s into the 20 s formation: the law asks more than the cap allows
    agents = _fleet(np.array([a.start_enu_m for a in CFG.agents]), time.time() - 12.0)
    bus = agents[0].bus
    seen = np.zeros(len(agents))
    for _ in range(2):
        now = time.monotonic()
        bus.latest_ = {aid: (b, now - 0.4) for aid, (b, _) in bus.latest_.items()}
        for k, a in enumerate(agents):
            a.begin_step()
            # the age each agent read: 0.4 s, and the time this process took to get there
            # (tens of ms on a loaded machine); the guard holds the larger of the two passes
            ages = a.pending.other_ages
            seen[k] = max(seen[k], float(ages[np.isfinite(ages)].max()))
        solve_formation(agents)
    speeds = [float(np.linalg.norm(a.link.sent[-1])) for a in agents]
    for a, v, age in zip(agents, speeds, seen, strict=True):
        assert a.age_held == pytest.approx(age - NOMINAL_DATA_AGE_S, abs=0.02)
        want = avoidance_margin(CFG) / (2 * a.age_held)
        assert want == pytest.approx(avoidance_margin(CFG) / (2 * (0.4 - NOMINAL_DATA_AGE_S)),
                                     rel=0.25)  # 0.4 s old, give or take this process's delays
        assert a.speed_cap == pytest.approx(want, rel=1e-9)
        assert v <= a.speed_cap + 1e-9
        assert a.status(a.link.telemetry, time.monotonic())["speed_cap_m_s"] == \
            pytest.approx(a.speed_cap, abs=1e-3)
        assert a.flags & FLAG_DEGRADED
    # it did hold a command back: some agent flies at its cap
    assert any(v >= 0.95 * a.speed_cap for a, v in zip(agents, speeds, strict=True)), speeds
    for _ in range(3):  # fresh data, 0.5 s apart: the held age comes down, then the cap goes
        for a in agents:
            a.last_step_m -= 0.5  # the period before was 0.5 s ago
            a.begin_step()
        solve_formation(agents)
        for a in agents:
            a.end_step()
    assert all(np.isinf(a.speed_cap) for a in agents)

