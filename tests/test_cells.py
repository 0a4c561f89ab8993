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
    HANDOVER_S,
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
    assert a.neighbours == {4, 6} and a.shared == {1, 3} and not a.hear_all
    # sensing range, two drones closing at the speed bound over the silent drift, margin
    assert a.reach_m == a.cell_m == default_reach_m(cfg) > cfg.control.sensing_range_m + 6


def _scope(neighbours=(), shared=()) -> BusScope:
    return BusScope(cell_m=10.0, reach_m=10.0, neighbours=frozenset(neighbours),
                    shared=frozenset(shared), hear_all=False)


def test_a_drone_that_crosses_a_cell_is_published_in_both_for_the_handover() -> None:
    book = CellBook("f", _scope(shared=[1]))
    book.moved(1, np.array([9.0, 0, 0]), 0.0)
    assert [batch_key_ids(k) for k, _ in book.puts({1: b"x"}, 0.0)] == [{1}, None]
    book.moved(1, np.array([10.5, 0, 0]), 1.0)
    keys = [k for k, _ in book.puts({1: b"x"}, 1.0)]
    assert keys == ["fleet/f/host/1/states/1_0_0", "fleet/f/host/1/states/0_0_0",
                    "fleet/f/agent/1/state"]
    later = [k for k, _ in book.puts({1: b"x"}, 1.0 + HANDOVER_S + 0.01)]
    assert later == ["fleet/f/host/1/states/1_0_0", "fleet/f/agent/1/state"]


def _beacon(aid: int, seq: int, pos) -> StateBeacon:
    return StateBeacon(aid, seq, time.time(), Lifecycle.FORMATION, np.asarray(pos, float),
                       np.zeros(3), np.asarray(pos, float))


def test_two_hosts_hear_what_is_near_and_their_neighbours_and_forget_who_flew_off() -> None:
    """Host a: agent 1 flying along y through the origin. Host b: agent 2 flying along x past
    it at 10 m/s, agent 3 far off (not a neighbour of 1), agent 4 far off (a graph neighbour
    of 1). Real Zenoh sessions on loopback, beacons at 50 Hz."""
    from agents.bus.zenoh_bus import ZenohHost

    fleet, port = f"cells-{uuid.uuid4().hex[:6]}", free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    a = ZenohHost(fleet, [1], BusConfig(listen=[ep]), fleet_ids=[1, 2, 3, 4],
                  scope=_scope(neighbours=[4], shared=[1]))
    b = ZenohHost(fleet, [2, 3, 4], BusConfig(connect=[ep]), fleet_ids=[1, 2, 3, 4],
                  scope=_scope(neighbours=[1], shared=[4]))
    try:
        gaps, heard_near, far_seen, seq = [], 0, 0, 0
        last_new, last_seq = None, -1
        t_start = time.monotonic()
        while (t := time.monotonic() - t_start) < 7.0:
            seq += 1
            p1 = np.array([0.0, -8.0 + 3.0 * t, 2.0])
            p2 = np.array([-30.0 + 10.0 * t, 1.0, 2.0])
            a.publish_state(_beacon(1, seq, p1))
            for aid, pos in ((2, p2), (3, [150.0, 150.0, 2.0]), (4, [-200.0, 0.0, 2.0])):
                b.publish_state(_beacon(aid, seq, pos))
            a.flush()
            b.flush()
            time.sleep(0.02)
            seen = a.latest()
            far_seen += 3 in seen
            near = np.linalg.norm(p2 - p1) < 8.0  # within reach, less what 0.2 s can close
            got = seen.get(2)
            if got is not None and got[0].seq != last_seq:
                last_seq, last_new = got[0].seq, time.monotonic()
            if near and t > 1.5:  # (after the subscriptions' first round)
                heard_near += 1
                gaps.append(time.monotonic() - (last_new or t_start))
        assert heard_near > 20, heard_near
        # within reach, agent 2 was never silent to agent 1 for as long as a neighbour timeout
        assert max(gaps) < 0.5, max(gaps)
        assert far_seen == 0  # agent 3: neither near nor a neighbour
        assert 4 in a.latest() and 1 in b.latest()  # graph neighbours, 200 m apart
        # agent 2 has flown on, 40 m past agent 1: forgotten, no phantom where it was heard
        assert 2 not in a.latest() and a.stats.forgotten >= 1, (a.latest().keys(),
                                                                  vars(a.stats))
        assert a.stats.cell_subscriptions > 8  # agent 1's cells followed it along y
    finally:
        a.close()
        b.close()
