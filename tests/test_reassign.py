"""Issue 17: the slots reassigned after a loss (`reassign_slots`): the amendment the ground makes
(`agents.mission_amend.reassigned`), the `without` it carries and how the plan and the checks
read it, and the agents' refusal to be left out while they fly."""

from __future__ import annotations

import copy
import dataclasses
import time

import numpy as np
import pytest
import yaml
from conftest import CONFIGS
from test_host import FakeLink, MemBus

from agents.assemble import mission_plan
from agents.config import ConfigError, load, parse
from agents.mission_amend import amend, digest, kind_of, reassigned
from agents.runtime import AgentRuntime
from agents.wire import Lifecycle

CONFIG = CONFIGS / "mission_ring_line.yaml"
DATA = yaml.safe_load(CONFIG.read_text())


def test_reassign_slots_needs_a_mission_flown_on_and_without_is_the_grounds() -> None:
    d = copy.deepcopy(DATA)
    d["on_agent_loss"] = "land"
    with pytest.raises(ConfigError) as e:
        parse(d)
    assert any(w == "reassign_slots" for w, _ in e.value.problems), e.value.problems
    d = copy.deepcopy(DATA)
    d["mission"][3]["reshape"]["without"] = [3]
    with pytest.raises(ConfigError) as e:
        parse(d)
    assert ("mission[3].reshape.without", "leaves out agents lost in flight (the ground's "
            "reassign_slots): a fleet file's mission flies them all") in e.value.problems


def test_the_ground_reforms_the_shape_flown_without_the_lost_at_the_next_boundary() -> None:
    cfg = load(CONFIG)
    plan = mission_plan(cfg)
    t0 = 1000.0
    nb = t0 + plan.steps[1].t0_s + 8.0  # 8 s into the move
    new = reassigned(cfg, cfg.mission, t0, nb, {3})
    assert [kind_of(s) for s in new] == ["reshape", "hold", "reshape"]
    assert new[0].reshape.shape.kind == "ring" and new[0].reshape.without == [3]
    assert new[2].reshape.shape.kind == "line" and new[2].reshape.without == [3]
    _, flown = amend(cfg, cfg.mission, t0, nb, new, nb - 2.0, digest(cfg.mission))
    ring = flown.steps[2]
    assert ring.kind == "reshape" and ring.t0_s == plan.steps[1].t1_s  # at the move's end
    assert ring.out == (cfg.index_of(3),) and flown.steps[-1].out == ring.out
    others = [k for k in range(6) if k != cfg.index_of(3)]
    slots = ring.point[None] - ring.offsets[others]
    r = np.linalg.norm(slots[:, :2] - ring.point[:2], axis=1)
    np.testing.assert_allclose(r, 2.0 / (2.0 * np.sin(np.pi / 5)), atol=1e-9)  # five, 2 m apart
    np.testing.assert_array_equal(ring.offsets[cfg.index_of(3)],
                                  plan.steps[1].offsets[cfg.index_of(3)])  # kept, not flown
    line = flown.steps[4]
    xs = np.sort((line.point[None] - line.offsets[others])[:, 0])
    np.testing.assert_allclose(np.diff(xs), 2.0)
    # nothing to reassign once the mission is flown, or with no loss
    assert reassigned(cfg, cfg.mission, t0, t0 + plan.end_s + 1.0, {3}) is None
    assert reassigned(cfg, cfg.mission, t0, nb, set()) is None


def test_shapes_given_as_offsets_are_left_as_they_are() -> None:
    """A mission whose shapes are all offsets has no shape to make for fewer agents."""
    cfg = load(CONFIG)
    d = copy.deepcopy(DATA)
    d["mission"][0]["form"].pop("shape")
    d["mission"][3]["reshape"] = {"offsets": {a["id"]: [-2.0 * k, 0.0, 0.0]
                                              for k, a in enumerate(d["agents"])},
                                  "tf_s": 15}
    cfg = parse(d)
    plan = mission_plan(cfg)
    assert reassigned(cfg, cfg.mission, 0.0, plan.steps[1].t0_s + 8.0, {3}) is None


def test_an_agent_left_out_while_it_flies_refuses_and_one_left_out_pauses() -> None:
    cfg = load(CONFIG)
    plan = mission_plan(cfg)
    bus = MemBus()
    acks = []
    bus.publish_ack = acks.append
    a3 = AgentRuntime(cfg, 3, bus, FakeLink(plan.steps[0].point - cfg.offsets_enu_m()[2]))
    a3.state, a3.t0, a3.was_offboard = Lifecycle.FORMATION, time.time() - 20.0, True
    new = reassigned(cfg, cfg.mission, a3.t0, time.time() + 2.0, {3})
    a3._on_command({"cmd": "mission", "id": "r1", "sent_s": time.time(),
                    "not_before": time.time() + 2.0, "base": a3.mission_digest,
                    "steps": [s.model_dump(mode="json") for s in new]}, time.time())
    assert not acks[-1]["ok"] and "leaves this agent out" in acks[-1]["reason"], acks[-1]
    # flown all the same (its status said another digest, the fleet was landed...): an agent
    # in a step's `without` has no slot, and its formation motion pauses
    _, flown = amend(cfg, cfg.mission, a3.t0, time.time() + 2.0, new, time.time())
    a3.params = dataclasses.replace(a3.params, mission=flown)
    a3.t0 -= flown.steps[2].t0_s - 20.0 + 1.0  # 1 s into the ring of five
    a3.begin_step()
    assert a3.pending is not None and a3.pending.gate == 0.0


def test_agents_see_a_neighbour_that_flies_another_mission(monkeypatch) -> None:
    """Every beacon tags its mission (16 bits of its digest): a neighbour that missed an
    amendment — its tag another for MISSION_APART_S — is lost to the others (their graph
    repaired around it, the mission flown on); it, hearing no neighbour of its own mission,
    pauses. They fly on together again once the tags agree."""
    import test_host
    from test_host import Clock

    import agents.runtime as runtime
    from agents.formation import solve_formation
    from agents.mission_inputs import MISSION_APART_S
    from agents.wire import FLAG_FORMATION_PAUSED, decode_state, encode_state, mission_tag

    clock = Clock()
    for mod in (runtime, test_host):
        monkeypatch.setattr(mod, "time", clock)
    cfg = load(CONFIG)
    plan = mission_plan(cfg)
    bus = MemBus()
    slots = plan.steps[0].point - cfg.offsets_enu_m()
    agents = [AgentRuntime(cfg, a.id, bus, FakeLink(p)) for a, p in
              zip(cfg.agents, slots, strict=True)]
    for a in agents:
        a.state, a.t0, a.was_offboard = Lifecycle.FORMATION, clock.time() - 20.0, True

    def period():
        for a in agents:
            a.begin_step()
        solve_formation([a for a in agents if a.pending is not None])
        for a in agents:
            a.end_step()
        clock.sleep(0.04)

    period()
    b = bus.latest_[3][0]
    assert b.mission_tag == mission_tag(agents[2].mission_digest) != 0
    assert decode_state(encode_state(b)).mission_tag == b.mission_tag  # on the wire
    a2, a3, a4 = agents[1], agents[2], agents[3]
    a3.mission_digest = "ffff" + a3.mission_digest[4:]  # it missed an amendment
    period()
    assert 3 in a2.mission_used  # within the grace: amendments reach agents apart
    for _ in range(int(MISSION_APART_S / 0.04) + 2):
        period()
    assert 3 in a2.lost and a2.mission_used == [1, 4]  # repaired around it, flying
    assert not a2.flags & FLAG_FORMATION_PAUSED
    assert a3.mission_used == [] and a3.flags & FLAG_FORMATION_PAUSED
    a3.mission_digest = a2.mission_digest  # the same mission again
    for _ in range(3):
        period()
    assert 3 in a2.mission_used and 3 not in a2.lost and a4.mission_used == [3, 5]
    assert not a3.flags & FLAG_FORMATION_PAUSED
    # a whole host that missed an amendment (here agents 3 and 4 together: they hear their
    # own tag from each other) sees its neighbours' higher count: each pauses, for good (a
    # later amendment names a mission it does not fly); the others fly on around them
    for a in agents:
        if a.agent_id not in (3, 4):
            a.mission_amendments += 1
    for _ in range(int(2 * MISSION_APART_S / 0.04) + 4):  # (4 judged once 3 is lost: later)
        period()
    for a in (a3, a4):
        assert a.mission_behind and a.flags & FLAG_FORMATION_PAUSED, a.agent_id
    assert {3, 4} <= a2.lost and a2.mission_used == [1, 5]
    assert not a2.flags & FLAG_FORMATION_PAUSED


def test_no_slot_is_reassigned_onto_where_a_lost_agent_was_and_none_twice() -> None:
    """Agent 3 lost as the move ends: the ring of five would put a survivor within the safety
    distance of where it was (the others' avoidance keeps a dead agent's last beacon there):
    `keep_out_problems` says so (the ground then does not amend); landed 3 m below, it is
    clear. A second loss before the boundary adds to the reshape already coming, not a second
    one; and before a reshape of the mission's own, none is inserted (that one reassigns)."""
    from agents.checks_mission import keep_out_problems

    cfg = load(CONFIG)
    plan = mission_plan(cfg)
    k3 = cfg.index_of(3)
    mid_move = plan.steps[1].t0_s + 8.0
    new = reassigned(cfg, cfg.mission, 0.0, mid_move, {3})
    steps, flown = amend(cfg, cfg.mission, 0.0, mid_move, new, mid_move - 2.0)
    where3 = plan.steps[1].end_point - plan.steps[1].offsets[k3]  # its slot at the move's end
    first = len(steps) - len(new) - 1
    bad = keep_out_problems(cfg, flown, first, where3[None])
    assert bad and "inside the agents' safety distance" in bad[0][1], bad
    assert keep_out_problems(cfg, flown, first, (where3 - [0.0, 0.0, 3.0])[None]) == []
    again = reassigned(cfg, steps, 0.0, mid_move + 3.0, {3, 5})
    assert [kind_of(s) for s in again] == ["reshape", "hold", "reshape"]
    assert again[0].reshape.without == [3, 5]
    in_hold = reassigned(cfg, cfg.mission, 0.0, plan.steps[2].t0_s + 0.5, {3})
    assert [kind_of(s) for s in in_hold] == ["reshape"]
    assert in_hold[0].reshape.shape.kind == "line" and in_hold[0].reshape.without == [3]
