"""Beacons keyed by spatial cell and by graph neighbour (`agents.bus.cells`): a host hears
every drone within its reach and its drones' graph neighbours wherever they are, nothing
else, and the hand-over as drones cross cells loses nobody and leaves no phantom."""

from __future__ import annotations

import time
import uuid

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.bus.cells import (
    CELL_LINGER_S,
    ROSTER_S,
    BusScope,
    CellBook,
    cell_of,
    cells_near,
    default_reach_m,
    scope_of,
)
from agents.config import BusConfig, load
from agents.wire import Lifecycle, StateBeacon, batch_key_ids
from gcs.ground import free_tcp_port

coord = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(p=st.tuples(coord, coord, coord), d=st.tuples(*[st.floats(-1, 1)] * 3),
       reach=st.floats(0.5, 30), ratio=st.floats(0.3, 3))
def test_every_point_within_reach_lies_in_a_wanted_cell(p, d, reach, ratio) -> None:
    p, cell = np.array(p), reach * ratio
    q = p + reach * np.array(d)  # within the cube of half-side reach
    assert cell_of(q, cell) in cells_near([p], reach, cell)


def test_the_fleet_files_scope() -> None:
    cfg = load("configs/two_hosts.yaml")
    a = scope_of(cfg, [1, 2, 3])
    assert a.neighbours == {4, 6} and a.shared == {1, 3} and not a.hear_all and not a.alone
    # sensing range, two drones closing at the speed bound over the silent drift, margin
    assert a.reach_m == a.cell_m == default_reach_m(cfg) > cfg.control.sensing_range_m + 6
    assert scope_of(cfg, cfg.ids).alone  # nobody else flies: no subscriptions at all


def test_reach_covers_what_freeze_safe_cuts_closing_speeds_toward() -> None:
    cfg = load("configs/two_hosts.yaml")
    slow = default_reach_m(cfg)
    frozen = cfg.model_copy(update={"runtime": cfg.runtime.model_copy(
        update={"freeze_safe_s": 4.0})})
    assert default_reach_m(frozen) >= 2 * 3.0 * 4.0 > slow  # 3 m/s for 4 s, both drones


def _scope(neighbours=(), shared=()) -> BusScope:
    return BusScope(cell_m=10.0, reach_m=10.0, neighbours=frozenset(neighbours),
                    shared=frozenset(shared), hear_all=False, speed_m_s=3.0)


def test_a_host_publishes_by_cell_by_id_and_its_roster_once_a_second() -> None:
    book = CellBook("f", _scope(shared=[1]), host_ids=[2, 1])
    book.moved(1, np.array([4.0, 0, 0]))  # cells are centred on multiples of 10 m
    book.moved(2, np.array([5.5, 0, 0]))
    got = book.puts({1: b"a", 2: b"b"}, 0.0)
    keys = [k for k, _ in got]
    # every batch key names all of the host's agents (one key space per host, which a TLS
    # router holds it to), whichever the payload holds
    assert keys == ["fleet/f/host/1-2/states/10m_0_0_0", "fleet/f/host/1-2/states/10m_1_0_0",
                    "fleet/f/agent/1/to-neighbours", "fleet/f/host/1-2/states/roster",
                    "fleet/f/host/1-2/states/all"]
    assert [p for _, p in got] == [b"a", b"b", b"a", b"ab", b"ab"]
    assert [batch_key_ids(k) for k in keys] == [{1, 2}, {1, 2}, None, {1, 2}, {1, 2}]
    later = [k for k, _ in book.puts({1: b"a"}, ROSTER_S - 0.01)]
    assert "roster" not in " ".join(later) and later[-1] == "fleet/f/host/1-2/states/all"
    assert keys[-2] in [k for k, _ in book.puts({1: b"a", 2: b"b"}, ROSTER_S)]
    # a host that runs the whole fleet puts its observers' batch alone
    alone = CellBook("f", BusScope(cell_m=10.0, reach_m=10.0, alone=True))
    alone.moved(1, np.array([4.0, 0, 0]))
    assert alone.puts({1: b"a", 2: b"b"}, 0.0) == [("fleet/f/host/1-2/states/all", b"ab")]


def test_cells_are_worked_out_again_only_when_a_cube_meets_other_cells() -> None:
    book, made = CellBook("f", _scope()), []

    class Sub:
        def __init__(self, cell):
            made.append(cell)

        def undeclare(self):
            made.remove(self.cell)

    def subscribe(cell):
        s = Sub(cell)
        s.cell = cell
        return s

    book.update([np.array([0.0, 0, 2])], subscribe, 0.0)
    first = set(made)
    assert first == cells_near([np.array([0.0, 0, 2])], 10.0, 10.0) and len(first) == 27
    book.update([np.array([0.5, 0, 2])], subscribe, 0.1)  # the same cells
    assert set(made) == first
    book.update([np.array([6.0, 0, 2])], subscribe, 0.2)  # one column more, none dropped yet
    assert set(made) > first
    book.update([np.array([6.0, 0, 2])], subscribe, 0.2 + CELL_LINGER_S)
    assert set(made) == cells_near([np.array([6.0, 0, 2])], 10.0, 10.0)


def _beacon(aid: int, seq: int, pos) -> StateBeacon:
    return StateBeacon(aid, seq, time.time(), Lifecycle.FORMATION, np.asarray(pos, float),
                       np.zeros(3), np.asarray(pos, float))


def test_two_hosts_hear_what_is_near_their_neighbours_and_the_rest_once_a_second() -> None:
    """Host a: agent 1 flying along y through the origin. Host b: agent 2 flying along x past
    it at 10 m/s, agent 3 far off (not a neighbour of 1), agent 4 far off (a graph neighbour
    of 1). Host a hears nothing from 3.9 s to 5.6 s (a partition, as agent 2 flies out of its
    reach). Real Zenoh sessions on loopback, beacons at 50 Hz."""
    from agents.bus.zenoh_bus import ZenohHost

    fleet, port = f"cells-{uuid.uuid4().hex[:6]}", free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    cut = [False]
    a = ZenohHost(fleet, [1], BusConfig(listen=[ep]), fleet_ids=[1, 2, 3, 4],
                  scope=_scope(neighbours=[4], shared=[1]), inbound_drop=lambda: cut[0])
    b = ZenohHost(fleet, [2, 3, 4], BusConfig(connect=[ep]), fleet_ids=[1, 2, 3, 4],
                  scope=_scope(neighbours=[1], shared=[4]))
    try:
        gaps, seqs = [], {3: set(), 4: set()}
        last_new, last_seq = None, -1
        t_start = time.monotonic()
        seq = 0
        while (t := time.monotonic() - t_start) < 7.0:
            seq += 1
            cut[0] = 3.9 <= t < 5.6
            p1 = np.array([0.0, -8.0 + 3.0 * t, 2.0])
            p2 = np.array([-30.0 + 10.0 * t, 1.0, 2.0])
            a.publish_state(_beacon(1, seq, p1))
            for aid, pos in ((2, p2), (3, [150.0, 150.0, 2.0]), (4, [-200.0, 0.0, 2.0])):
                b.publish_state(_beacon(aid, seq, pos))
            a.flush()
            b.flush()
            time.sleep(0.02)
            seen = a.latest()
            for j in (3, 4):
                if j in seen and t > 1.0:
                    seqs[j].add(seen[j][0].seq)
            got = seen.get(2)
            if got is not None and got[0].seq != last_seq:
                last_seq, last_new = got[0].seq, time.monotonic()
            if np.linalg.norm(p2 - p1) < 8.0 and t > 1.5 and not cut[0]:
                gaps.append(time.monotonic() - (last_new or t_start))
        assert len(gaps) > 20, len(gaps)
        # within reach, agent 2 was never silent to agent 1 for as long as a neighbour timeout
        assert max(gaps) < 0.5, max(gaps)
        # agent 4, a graph neighbour 200 m off, at the beacons' rate; agent 3 by the roster
        assert len(seqs[4]) > 100 and len(seqs[3]) <= 6.0 / ROSTER_S + 2, \
            (len(seqs[4]), len(seqs[3]))
        assert 1 in b.latest()
        # agent 2 flew out of reach during the cut: known where it is from the roster, not
        # kept where it was last heard near agent 1 (x about 9 m)
        pos2, sampled = a.latest()[2]
        assert pos2.pos_enu_m[0] > 40.0 - 10.0 * (ROSTER_S + 0.5), pos2.pos_enu_m
        assert time.monotonic() - sampled < ROSTER_S + 0.5
        assert a.stats.cell_subscriptions > 8  # agent 1's cells followed it along y
    finally:
        a.close()
        b.close()
