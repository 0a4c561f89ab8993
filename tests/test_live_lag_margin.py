"""The barriers' lag margin in the live agents (`solve_formation`, `AgentRuntime._others`):
what reaches the filter is each vehicle's own reported velocity, each other agent's in its own
column, and a silent neighbour at rest; the command brakes on it (docs/barrier.md)."""

from __future__ import annotations

import time

import numpy as np
from test_host import CFG, FakeLink, MemBus

from agents.config import parse
from agents.formation import solve_formation
from agents.runtime import AgentRuntime
from agents.wire import Lifecycle


def test_the_live_agents_judge_barriers_by_the_velocity_their_vehicle_reports() -> None:
    """The barriers' lag margin in the live path (`solve_formation`): the same agent at the
    same place, 0.2 m outside column o2's barrier (R = 1.0 m), while its vehicle reports
    2 m/s straight at the column: it brakes (its command moves away from the column), where
    with the vehicle at rest the filter lets it keep closing."""
    data = CFG.model_dump(by_alias=True)
    data["control"]["avoidance"] = "barrier"
    cfg = parse(data)
    centre = np.array([6.0, 2.0])  # o2, radius 0.2 m
    out_dir = np.array([0.5, 0.866])  # agent 1 beyond it from where the formation pulls it

    def command(vel) -> np.ndarray:
        starts = np.array([a.start_enu_m for a in cfg.agents], float)
        starts[0, :2] = centre + (0.2 + 1.0 + 0.2) * out_dir
        bus = MemBus()
        agents = [AgentRuntime(cfg, a.id, bus, FakeLink(p))
                  for a, p in zip(cfg.agents, starts, strict=True)]
        agents[0].link.telemetry.vel_enu_m_s = np.array(vel, float)
        for a in agents:
            a.state, a.t0, a.was_offboard = Lifecycle.FORMATION, time.time() - 12.0, True
        for a in agents:
            a.begin_step()
            a.pending = None
            a.end_step()
        for a in agents:
            a.begin_step()
        solve_formation(agents)
        return agents[0].link.sent[-1]

    towards = -out_dir  # the column's direction, horizontally
    at_rest = command([0.0, 0.0, 0.0])
    closing = command([2.0 * towards[0], 2.0 * towards[1], 0.0])
    assert at_rest[:2] @ towards > 0.1, at_rest  # at rest it may close on the column
    assert closing[:2] @ towards < -0.1, (at_rest, closing)  # running at it: brakes


def test_each_others_velocity_reaches_the_barriers_in_its_own_column(monkeypatch) -> None:
    """What `solve_formation` hands the barriers for the lag margin: each agent's own reported
    velocity in its row, and in each column the velocity of the agent whose key it carries
    (every vehicle reporting its own), with a neighbour silent for over 1 s at rest."""
    data = CFG.model_dump(by_alias=True)
    data["control"]["avoidance"] = "barrier"
    cfg = parse(data)
    bus = MemBus()
    agents = [AgentRuntime(cfg, a.id, bus, FakeLink(a.start_enu_m)) for a in cfg.agents]
    vel_of = {}
    for k, a in enumerate(agents):
        vel_of[a.key_of[a.agent_id]] = a.link.telemetry.vel_enu_m_s = np.array([k, -k, 0.5 * k])
        a.state, a.t0, a.was_offboard = Lifecycle.FORMATION, time.time() - 5.0, True
    for a in agents:
        a.begin_step()
        a.pending = None
        a.end_step()
    silent = agents[3]
    b, _ = bus.latest_[silent.agent_id]
    bus.latest_[silent.agent_id] = (b, time.monotonic() - 1.5)  # heard 1.5 s ago
    seen = {}
    lead = agents[0].attention
    real = type(lead).attend

    def spy(self, pos, other, valid, other_key, self_key, vel=None, other_vel=None):
        seen.update(keys=other_key, valid=valid, vel=vel, other_vel=other_vel, self_key=self_key)
        return real(self, pos, other, valid, other_key, self_key, vel, other_vel)

    monkeypatch.setattr(type(lead), "attend", spy)
    live = [a for a in agents if a is not silent]
    for a in live:
        a.begin_step()
    solve_formation(live)
    assert seen["vel"] is not None
    for r, me in enumerate(seen["self_key"]):
        np.testing.assert_array_equal(seen["vel"][r], vel_of[me])
        for c in np.nonzero(seen["valid"][r])[0]:
            key = seen["keys"][r, c]
            want = np.zeros(3) if key == silent.key_of[silent.agent_id] else vel_of[key]
            np.testing.assert_allclose(seen["other_vel"][r, c], want, atol=1e-6)
