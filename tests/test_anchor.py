"""The live agents' agreement on a tracking formation's start (agents/anchor.py,
agents/tracking_start.py): flooded over the graph, the same table and plan on every agent,
what a liar, a garbled table and a silent agent do, and the anchors on real Zenoh."""

from __future__ import annotations

import json
import time
import uuid

import numpy as np
from conftest import CONFIGS
from test_host import FakeLink, MemBus, _host, _wait

from agents.anchor import Agreement
from agents.assemble import tracking_reference
from agents.config import load, parse
from agents.runtime import AgentRuntime
from agents.wire import Lifecycle, anchor_key
from gcs.ground import free_tcp_port

CFG = load(CONFIGS / "paper_tracking_live.yaml")


def _fleet(t0: float, skip: set[int] = frozenset(), cfg=CFG):
    bus = MemBus()
    agents = [AgentRuntime(cfg, a.id, bus, FakeLink(a.start_enu_m)) for a in cfg.agents
              if a.id not in skip]
    for a in agents:
        a.link.telemetry.vel_enu_m_s = np.zeros(3)
        a.state, a.t0, a.was_offboard = Lifecycle.FORMATION, t0, True
    return agents


def _round(agents) -> None:
    for a in agents:
        a.begin_step()
        a.pending = None
        a.end_step()


def test_the_fleet_agrees_before_t0_on_one_table_and_one_plan() -> None:
    """Seven agents, each hearing only its graph neighbours' tables: within the graph's
    diameter of rounds every one holds all seven anchors, the same to the bit, and the plan
    each gets is the one `gcs sim` computes from the same starts."""
    agents = _fleet(time.time() + 60.0)
    _round(agents)
    rounds = 1
    while not all(a.tracking.agreement.complete for a in agents) and rounds < 6:
        _round(agents)
        rounds += 1
    assert rounds <= 3  # the ring of five with two spokes: diameter 3
    tables = [a.tracking.agreement.table() for a in agents]
    assert all(np.array_equal(t, tables[0]) for t in tables)
    np.testing.assert_array_equal(tables[0], CFG.starts_enu_m() + CFG.offsets_enu_m())
    plans = [a.tracking.plan.result(timeout=30) for a in agents]
    c0, b0 = tracking_reference(CFG, tables[0])
    for c, b in plans:
        assert np.array_equal(c, c0) and np.array_equal(b, b0)
    # only neighbours were merged: agent 6's first table came from agents 1 and 3 alone
    assert agents[5].tracking.agreement.neighbours == {1, 3}


def test_before_t0_every_agent_holds_its_anchor_and_after_t0_flies_its_own_row() -> None:
    agents = _fleet(time.time() + 3.0)
    for _ in range(4):
        _round(agents)
    for a in agents:
        a.tracking.plan.result(timeout=30)
    for _ in range(4):  # periods with the plan ready, before t0: its digest floods
        _round(agents)
    for a in agents:
        np.testing.assert_allclose(a.link.sent[-1], 0.0, atol=1e-12)  # at its anchor: still
        assert a.tracking.confirmed_before_t0, a.tracking.agreement.digests
    assert len({a.tracking.status()["digest"] for a in agents}) == 1
    while time.time() < agents[0].t0 + 0.05:
        time.sleep(0.01)
    from agents.formation import solve_formation

    for a in agents:
        a.begin_step()
    solve_formation(agents)
    for a in agents:
        a.end_step()
    c, b = agents[0].tracking.plan.result()
    for a in agents:
        st = a.ctrl
        assert st.ref_t0[0] == 0.0  # planned before t0: from t0 exactly, as `gcs sim`
        np.testing.assert_array_equal(st.ref_c[0], c)
        np.testing.assert_array_equal(st.ref_b[0], b[a.index])
        assert a.tracking.status()["flying"]


def test_a_garbled_or_foreign_table_is_dropped_and_a_liar_is_counted_not_believed() -> None:
    ag = Agreement([1, 2, 3], 1, [2], 100.0, np.array([1.0, 0.0, 2.0]),
                   np.array([[1.0, 0.0, 2.0], [2.0, 0.0, 2.0], [3.0, 0.0, 2.0]]), 0.8)
    ag.merge(3, {"agent": 3, "t0": 100.0, "known": {"3": [0, 0, 0]}})  # not a neighbour
    ag.merge(2, {"agent": 2, "t0": 99.0, "known": {"2": [0, 0, 0]}})  # another start
    assert ag.known.keys() == {1}
    for bad in ("x", {"agent": 2, "t0": 100.0, "known": {"2": [1, 2]}},
                {"agent": 2, "t0": 100.0, "known": {"2": "123"}},
                {"agent": 2, "t0": 100.0, "known": {"2": [True, 0, 2]}},
                {"agent": 2, "t0": 100.0, "known": {"2": [2.0, 5.0, 2.0]}},  # 5 m off its start
                {"agent": 2, "t0": 100.0, "known": {"2": [float("nan"), 0, 0]}},
                {"agent": 2, "t0": 100.0, "known": {"9": [0, 0, 0]}},
                {"agent": 2, "t0": 100.0, "known": {"two": [0, 0, 0]}},
                {"agent": 2, "t0": 100.0, "known": {"2": [1e9, 0, 0]}}):
        ag.merge(2, bad)
    assert ag.known.keys() == {1} and ag.rejected == 8  # "x" is not even a table
    ag.merge(2, {"agent": 2, "t0": 100.0, "known": {"1": [1.5, 0.0, 2.0], "2": [2.0, 0, 2],
                                                     "3": [3.0, 0, 2]}})
    assert ag.complete and ag.known[1] == (1.0, 0.0, 2.0)  # our own anchor is ours
    assert ag.conflicts == 1
    ag.merge(2, {"agent": 2, "t0": 100.0, "known": {"2": [2.5, 0, 2]}})
    assert ag.known[2] == (2.0, 0.0, 2.0)  # the first heard stays


def _stepped(agents, rounds: int, pause_s: float = 0.0) -> None:
    from agents.formation import solve_formation

    for _ in range(rounds):
        for a in agents:
            a.begin_step()
        solve_formation(agents)
        for a in agents:
            a.end_step()
        time.sleep(pause_s)


def test_agents_that_disagree_about_an_anchor_do_not_plan_and_hold() -> None:
    """A neighbour that lies about agent 1's anchor (within its start's tolerance, so not
    dropped as absurd): agent 2 hears two values, keeps the first, and neither plans nor
    moves; it says why."""
    agents = _fleet(time.time() + 30.0)
    _stepped(agents, 1)
    liar = agents[2].tracking.agreement.message()  # agent 3, a neighbour of 2
    liar["known"]["1"] = [v + 0.2 for v in liar["known"].get("1", CFG.agents[0].start_enu_m)]
    a2 = agents[1]
    a2.tracking.agreement.merge(1, agents[0].tracking.agreement.message())
    a2.tracking.agreement.merge(3, liar)
    assert a2.tracking.agreement.conflicts >= 1
    _stepped(agents, 4)
    assert a2.tracking.plan is None
    assert "disagree" in a2.status(a2.link.poll(), time.monotonic())["agreement"]["error"]


def test_a_plan_ready_only_after_t0_is_not_flown() -> None:
    """The agents agree when t0 is already past (a start_formation that arrived late): they
    would start apart in time on a steeper reference than was checked, so they hold, and say
    so."""
    agents = _fleet(time.time() - 0.2)
    _stepped(agents, 5)
    for a in agents:
        a.tracking.plan.result(timeout=30)
    _stepped(agents, 1)
    for a in agents:
        assert np.isnan(a.ctrl.ref_t0[0])  # no reference latched: holding at the anchor
        assert np.abs(a.link.sent[-1]).max() < 1e-9
        assert "too late: holding" in a.tracking.status()["error"]


def test_a_plan_that_is_not_finite_is_not_flown(monkeypatch) -> None:
    import agents.assemble

    monkeypatch.setattr(agents.assemble, "tracking_reference",
                        lambda cfg, table, shapes=None: (np.full(3, np.nan),
                                                         np.zeros((7, 3))))
    data = CFG.model_dump(by_alias=True)
    data["fleet"]["name"] = "nan-plan"  # its own cache entry
    fleet = _fleet(time.time() + 0.8, cfg=parse(data))
    _stepped(fleet, 5)
    while time.time() < fleet[0].t0 + 0.05:
        time.sleep(0.02)
    _stepped(fleet, 2)
    for a in fleet:
        assert np.isnan(a.ctrl.ref_t0[0]) and np.abs(a.link.sent[-1]).max() < 1e-9
        assert "planning failed" in a.tracking.status()["error"]


def test_with_an_agent_silent_the_others_hold_at_their_anchors_and_say_why() -> None:
    """Agent 7 never answers: nobody's table completes, so nobody plans or moves; after the
    agreement's timeout the agents say which agent is missing. Holding is safe: the seed's
    avoidance still runs on top of the hold."""
    data = CFG.model_dump(by_alias=True)
    data["control"]["tracking"]["agree_timeout_s"] = 0.3
    agents = _fleet(time.time(), skip={7}, cfg=parse(data))
    for k in range(5):
        if k == 4:
            time.sleep(0.4)  # past the timeout
        for a in agents:
            a.begin_step()
        from agents.formation import solve_formation

        solve_formation(agents)
        for a in agents:
            a.end_step()
    for a in agents:
        assert a.tracking.plan is None
        assert np.abs(a.link.sent[-1]).max() < 1e-9  # held at its anchor
        st = a.status(a.link.poll(), time.monotonic())["agreement"]
        assert st["missing"] == [7] and "no anchor from agents [7]" in st["error"]


def test_anchors_cross_real_zenoh_and_garbage_is_counted() -> None:
    fleet = f"anchor-{uuid.uuid4().hex[:6]}"
    port = free_tcp_port()
    a = _host(fleet, [1, 2], port, listen=True)
    b = _host(fleet, [3], port, listen=False)
    try:
        time.sleep(0.5)
        msg = {"agent": 1, "t0": 12.5, "known": {"1": [0.1, 0.2, 1.0 / 3.0]}}
        a.ports[1].publish_anchor(msg)
        assert a.ports[2].anchors()[1] == msg  # the host's own agents: at once
        assert _wait(lambda: 1 in b.anchors())
        assert b.anchors()[1] == msg  # JSON floats round-trip to the bit
        before = b.stats.dropped_garbled
        pub = a.session.declare_publisher(anchor_key(fleet, 2))
        pub.put(b"{not json")
        assert _wait(lambda: b.stats.dropped_garbled > before)
        pub9 = a.session.declare_publisher(anchor_key(fleet, 9))
        pub9.put(json.dumps({"agent": 9}).encode())
        assert _wait(lambda: b.stats.dropped_unknown > 0)
        assert set(b.anchors()) == {1}
    finally:
        b.close()
        a.close()


def test_agents_whose_plans_differ_hold_and_say_which() -> None:
    """A plan digest that is not ours (an agent on another build of numpy whose plan differs in
    a last bit, or a liar): nobody who heard it moves at t0; each says which agents differ. A
    digest that is not one (garbage) is dropped and counted, and a digest for ourselves is
    never taken from anyone."""
    agents = _fleet(time.time() + 1.5)
    _stepped(agents, 1)  # agreeing, not yet planned
    ag6 = agents[5].tracking.agreement
    assert agents[5].tracking.plan is None
    # agent 6's plan comes out another way (to the bit, that is all it takes)
    ag6.set_digest = lambda d: Agreement.set_digest(ag6, "0123456789abcdef")
    _stepped(agents, 8)
    for a in agents:
        a.tracking.plan.result(timeout=30)
    _stepped(agents, 2)
    ag1 = agents[0].tracking.agreement
    assert ag1.digests[6] == "0123456789abcdef" and ag1.disagreeing == [6], ag1.digests
    assert len(ag1.digests) == 7
    before = ag1.rejected
    for bad in ({"6": "zz"}, {"6": 5}, {"9": "0123456789abcdef"}, "x"):
        ag1.merge(6, {"agent": 6, "t0": ag1.t0, "known": {}, "digests": bad})
    assert ag1.rejected == before + 4
    own = ag1.digests[1]
    ag1.merge(6, {"agent": 6, "t0": ag1.t0, "known": {},
                  "digests": {"1": "ffffffffffffffff", "6": "fedcba9876543210"}})
    assert ag1.digests[1] == own  # our own digest is ours
    assert ag1.digests[6] == "0123456789abcdef" and ag1.digest_conflicts == 1  # first stays
    while time.time() < agents[0].t0 + 0.05:
        time.sleep(0.01)
    _stepped(agents, 2)
    for a in agents:
        assert np.isnan(a.ctrl.ref_t0[0]), a.agent_id  # nobody flies: all heard agent 6
        assert np.abs(a.link.sent[-1]).max() < 1e-9
        st = a.tracking.status()
        assert not st["flying"] and "plans differ" in st["error"], (a.agent_id, st)
    assert "agents [6]" in agents[0].tracking.status()["error"]



def _planned_past_t0(agents) -> None:
    """Every plan done, then periods until just past t0, then two more."""
    for a in agents:
        a.tracking.plan.result(timeout=30)
    while time.time() < agents[0].t0 + 0.05:
        _stepped(agents, 1, 0.02)
    _stepped(agents, 2)


def test_a_plan_not_confirmed_by_the_margin_before_t0_is_not_flown() -> None:
    """Agreed and planned, but less than CONFIRM_LEAD_S before t0: nobody can be sure in time
    that everyone will fly, so nobody does; each says so."""
    from agents.tracking_start import CONFIRM_LEAD_S

    agents = _fleet(time.time() + 0.6 * CONFIRM_LEAD_S)
    _stepped(agents, 4)
    _planned_past_t0(agents)
    for a in agents:
        st = a.tracking.status()
        assert not st["confirmed"] and not st["flying"], st
        assert np.isnan(a.ctrl.ref_t0[0]) and np.abs(a.link.sent[-1]).max() < 1e-9
        assert "not confirmed" in st["error"], st


def test_an_agent_that_never_confirms_keeps_everyone_holding() -> None:
    """Agent 4 plans and floods its digest but never confirms (its loop, say, stalled at the
    margin): the others confirm, but none knows by t0 that all did, so none flies; they name
    agent 4. A new formation start (another t0) begins the agreement afresh."""
    agents = _fleet(time.time() + 1.5)
    _stepped(agents, 1)
    a4 = agents[3]
    a4.tracking.agreement.confirmed = type("NoAdd", (set,), {"add": lambda self, x: None})()
    _stepped(agents, 8)
    _planned_past_t0(agents)
    for a in agents:
        st = a.tracking.status()
        assert not st["flying"] and np.isnan(a.ctrl.ref_t0[0]), (a.agent_id, st)
        if a is not a4:
            assert st["confirmed"] and not st["all_confirmed"], st
            assert "agents [4]" in st["error"], st
    old = agents[0].tracking.agreement
    for a in agents:
        a.t0 = time.time() + 30.0
    _stepped(agents, 1)
    assert agents[0].tracking.agreement is not old
    assert agents[0].tracking.status()["error"] == ""
