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
