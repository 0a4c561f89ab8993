"""Agent processes + one mock process + a ground harness over real Zenoh and real UDP."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import CONFIGS
from fleet_harness import live_fleet

pytestmark = pytest.mark.slow


def _formation_error(pos: dict[int, np.ndarray], offsets: dict[int, np.ndarray]) -> float:
    qv = np.array([pos[i] + offsets[i] for i in sorted(offsets)])
    return float(np.linalg.norm(qv - qv.mean(axis=0), axis=1).max())


@pytest.mark.parametrize("link", ["pymavlink", "mavsdk"])
def test_three_agents_form_the_triangle_and_land(link: str) -> None:
    with live_fleet(CONFIGS / "triangle_live.yaml", link=link) as f:
        g, w, ids = f["ground"], f["watcher"], f["ids"]
        offsets = {k + 1: np.array(a["offset_enu_m"], float)
                   for k, a in enumerate(f["data"]["agents"])}
        g.wait_states(ids, "HEALTHY", 30)
        g.send("takeoff")
        g.wait_states(ids, "HOLD", 40)
        g.send("goto_start")
        g.wait_states(ids, "READY", 30)
        t0 = time.time() + 1.0
        g.send("start_formation", t0=t0)
        g.wait_states(ids, "FORMATION", 5)
        tf = f["data"]["control"]["predefined"]["tf_s"]
        time.sleep(max(0.0, t0 + tf + 2.0 - time.time()))
        # judged from the vehicles' own telemetry (the mock's GCS link), not the agents
        err = _formation_error({i: w.pos[i] for i in ids}, offsets)
        assert err < 0.15, err
        g.send("hold")
        g.wait_states(ids, "HOLD", 5)
        g.send("land")
        g.wait_states(ids, "LANDED", 40)
        assert all(p.poll() is None for p in f["agents"])
        acks = [a for a in g.acks if a["cmd"] == "start_formation"]
        assert len(acks) == 3 and all(a["ok"] for a in acks)
