"""Issue 17: a drone joins a running fleet, on the live stack. Three vehicles of a four-slot
square fly a mission (`gcs launch` on the mock); the fourth, a reserve (`agents[i].reserve`),
waits on the ground under its start. During the move an operator's `gcs join` (signed, as
every command) takes it off: it climbs, flies onto its moving slot pinned to the reference,
and its neighbours take it back into their graph. The launcher judges every step with it from
then on; nothing touches, and every vehicle lands."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import yaml
from conftest import CONFIGS, ROOT
from test_mission_amend_live import _gcs, _wait_log

from agents.config import load
from gcs.trajectory import load_trajectory

pytestmark = pytest.mark.slow
RESERVE = 4


def _square_with_a_reserve(tmp_path):
    data = yaml.safe_load((CONFIGS / "triangle_live.yaml").read_text())
    data["fleet"]["name"] = "join-live"
    # a 1.5 m square about (1.5, 1.5, 2.5); agent 4 waits under (-3, 2)
    offsets = {1: [0.75, 0.75, 0.0], 2: [-0.75, 0.75, 0.0], 3: [-0.75, -0.75, 0.0],
               4: [0.75, -0.75, 0.0]}
    data["agents"].append({"id": 4, "start_enu_m": [-3.0, 2.0, 2.0],
                           "offset_enu_m": [0.0, 0.0, 0.0], "reserve": True})
    for a in data["agents"]:
        a["offset_enu_m"] = offsets[a["id"]]
    data["graph"]["edges"] = [[1, 2], [2, 3], [3, 4], [4, 1]]
    data["mission"] = [{"form": {"at_enu_m": [1.5, 1.5, 2.5], "tf_s": 8.0}},
                       {"move": {"through_enu_m": [[4.5, 1.5, 2.5]], "speed_m_s": 0.4}},
                       {"hold": {"s": 30.0}}, {"land": None}]
    data["on_agent_loss"] = "continue"
    fleet = tmp_path / "join.yaml"
    fleet.write_text(yaml.safe_dump(data))
    return fleet


@pytest.mark.xdist_group("heavy")
def test_a_reserve_joins_a_flying_mission_on_the_operators_join(tmp_path) -> None:
    fleet = _square_with_a_reserve(tmp_path)
    cfg = load(fleet)
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs", "launch", str(fleet), "--headless", "--out", str(out),
         "--no-figures"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, start_new_session=True)
    try:
        log = out / "logs" / "agents-1.log"
        _wait_log(log, "mission step 1 (move) begins", proc, 240)
        # flying without it, not paused: its neighbours' graph repaired around it
        status = _gcs("status", str(out))
        assert "HEALTHY" in status.stdout, status.stdout
        refused = _gcs("join", str(out), "--agents", "1")  # not a reserve: said why
        assert refused.returncode == 1 and "not a reserve" in refused.stdout, refused.stdout
        got = _gcs("join", str(out), "--agents", str(RESERVE))
        print(got.stdout, got.stderr)
        assert got.returncode == 0 and "join ok" in got.stdout, got.stdout + got.stderr
        _wait_log(log, f"agent {RESERVE}: join ended: joined the formation", proc, 60)
        text, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)
    print(text[-2000:])
    assert proc.returncode == 0, text[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    for st in m["mission"]:
        print({k: v for k, v in st.items() if k != "contacts"})
    assert m["collisions"] == []
    joined = m["agents_joined"][str(RESERVE)]
    hold = m["mission"][2]
    assert hold["kind"] == "hold" and hold["t1_s"] > joined, (hold, joined)
    tol = cfg.vehicles.live_tolerance_m(cfg.simulation.tolerance_m)
    # the square whole at the hold's end, the joiner in it
    assert hold["formation_error_at_end_m"] <= tol, hold
    assert hold["slot_error_at_end_m"] <= 2 * tol, hold
    # the joiner's commands, as its beacons carried them: from the hover's 0, no jump
    flight = load_trajectory(out / "trajectory.npz")
    k = list(flight.ids).index(RESERVE)
    u = flight.u[:, k]
    moving = np.flatnonzero(np.linalg.norm(u, axis=1) > 0)
    assert moving.size, "the reserve never commanded its vehicle"
    first = moving[0]
    print("first command", u[first], "largest change per sample",
          np.linalg.norm(np.diff(u[first - 1:], axis=0), axis=1).max())
    assert np.linalg.norm(u[first]) < 0.1, u[first]
    log_text = (out / "logs" / "agents-1.log").read_text()
    assert "joining the flying mission: taking off" in log_text
