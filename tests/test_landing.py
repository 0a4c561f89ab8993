"""Landing out of a formation (agents/landing.py): a drone above another steps aside before it
lands, and never into an obstacle."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import CONFIGS
from test_host import FakeLink, MemBus

from agents.config import load
from agents.runtime import AgentRuntime
from agents.wire import Lifecycle, StateBeacon


@pytest.mark.parametrize("below_xy", [(4.95, 2.0), (4.9, 2.0), (4.8, 2.05)])
def test_stepping_aside_from_a_drone_below_never_enters_a_columns_security_distance(
        below_xy) -> None:
    """The tracking config's formation has agent 6 2 m above agent 7, 0.85 m from column o2's
    surface. A mock flight landed agent 6 through o2: agent 7 a few centimetres to its west,
    it stepped east, straight at the column (the side-step ignored the columns). Now, stepping
    aside at the goto speed until clear of the drone below (kinematically, 0.1 s steps), it
    keeps R from every column's surface, and it does clear the drone below."""
    cfg = load(CONFIGS / "paper_tracking_live.yaml")
    bus = MemBus()
    pos = np.array([4.95, 2.0, 3.2])
    link = FakeLink(pos)
    link.land = lambda: None
    a = AgentRuntime(cfg, 6, bus, link)
    a.link.telemetry.vel_enu_m_s = np.zeros(3)
    below = np.array([*below_xy, 1.2])
    bus.publish_state(StateBeacon(7, 1, time.time(), Lifecycle.FORMATION, below, np.zeros(3),
                                  below + cfg.agents[6].offset_enu_m))
    a.state, a.was_offboard = Lifecycle.LANDING, True
    a.clearing_until = time.monotonic() + 30.0
    lowest = np.inf
    for _ in range(200):
        a.link.telemetry.pos_enu_m = pos.copy()
        tel = a.link.poll()
        a._clear_below(tel, time.monotonic())
        if a.clearing_until is None:
            break
        pos = pos + 0.1 * a.link.sent[-1]
        lowest = min(lowest, float(a.obstacles.query(pos[None])[0].min()))
    assert a.clearing_until is None  # cleared, then asked to land
    assert np.hypot(*(pos[:2] - below[:2])) >= a.land_clearance_m - 1e-6
    assert lowest >= cfg.control.security_distance_m, lowest
