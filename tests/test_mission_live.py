"""Issue 17 on the live stack: configs/mission_ring_line.yaml flown by `gcs launch` on the mock
(real agent processes, Zenoh over mTLS, UDP MAVLink) — form a ring, move it 23 m past two
columns, reshape into a line, land — with one agent's process killed in the middle of the move.
The mission must go on without it (its vehicle landed by the ground, the graph repaired), every
step reach its formation, and no two vehicles, the lost one included, ever touch: judged from
the vehicles' own tlogs, the whole flight."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest
from conftest import CONFIGS, ROOT
from test_launch import _tlog_tracks

from agents.assemble import obstacle_shapes
from agents.config import load
from gcs.metrics import collisions
from gcs.trajectory import load_trajectory

pytestmark = pytest.mark.slow

CONFIG = CONFIGS / "mission_ring_line.yaml"
VICTIM = 3  # its path passes column o1 during the move
KILL_AFTER_MOVE_S = 8.0  # into the move (of 42.5 s): past the first column's encounter start


def _agent_process(launcher: psutil.Process, agent_id: int) -> psutil.Process | None:
    for p in launcher.children(recursive=True):
        try:
            cmd = p.cmdline()
        except psutil.Error:
            continue
        if "agents" in cmd and "--id" in cmd and cmd[cmd.index("--id") + 1] == str(agent_id):
            return p
    return None


@pytest.mark.xdist_group("heavy")
def test_a_mission_flies_on_when_one_agent_dies_mid_move(tmp_path) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs", "launch", str(CONFIG), "--headless", "--out", str(out),
         "--no-figures", "--agent-processes", "6"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)
    try:
        launcher = psutil.Process(proc.pid)
        log = out / "logs" / f"agent-{VICTIM}.log"
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if log.exists() and "mission step 1 (move) begins" in log.read_text(errors="replace"):
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        assert time.monotonic() < deadline, "the move never began"
        time.sleep(KILL_AFTER_MOVE_S)
        victim = _agent_process(launcher, VICTIM)
        assert victim is not None
        os.kill(victim.pid, signal.SIGKILL)
        text, _ = proc.communicate(timeout=420)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)
    tail = text[-4000:]
    assert proc.returncode == 0, tail
    m = json.loads((out / "metrics.json").read_text())
    print(f"\nlost {m['agents_lost']}")
    for st in m["mission"]:
        print({k: v for k, v in st.items() if k != "contacts"})
    assert list(m["agents_lost"]) == [str(VICTIM)], m["agents_lost"]
    assert m["collisions"] == [], m["collisions"]
    tol = load(CONFIG).vehicles.live_tolerance_m(load(CONFIG).simulation.tolerance_m)
    steps = {st["kind"]: st for st in m["mission"]}
    assert set(steps) == {"form", "move", "hold", "reshape"}
    for st in m["mission"]:
        assert st.get("flown", True), st
        assert st["contacts"] == [], st
    # each form / reshape in its predefined time: the shape within the tolerance at its t_f
    assert steps["form"]["formation_error_at_end_m"] <= tol, steps["form"]
    assert steps["reshape"]["formation_error_at_end_m"] <= tol, steps["reshape"]
    assert steps["reshape"]["slot_error_at_end_m"] <= 2 * tol, steps["reshape"]
    # reassign_slots: the ground amended the mission — at the move's end the five re-form the
    # ring without agent 3, then make the line for five (no gap where it flew)
    assert "slots reassigned among the others" in text, tail
    kinds = [st["kind"] for st in m["mission"]]
    assert kinds == ["form", "move", "reshape", "hold", "reshape"], kinds
    ring = m["mission"][2]
    assert ring["t0_s"] == steps["move"]["t1_s"], ring
    assert ring["formation_error_at_end_m"] <= tol, ring
    flight = load_trajectory(out / "trajectory.npz")
    others = [k for k, i in enumerate(flight.ids) if i != VICTIM]
    xs = np.sort(flight.q[-1, others, 0])
    print("the line of five, x:", np.round(xs, 2))
    np.testing.assert_allclose(np.diff(xs), 2.0, atol=2 * tol)
    assert (out / "mission_flown.yaml").is_file()
    # the agents' own judgement is not the whole truth: the vehicles' tlogs, the lost one's too
    cfg = load(out / "config.yaml")
    tracks = _tlog_tracks(out, len(cfg.agents))
    k = min(len(tr) for tr in tracks)
    q = np.stack([tr[:k] for tr in tracks], axis=1)
    body = np.array([a.body_radius_m for a in cfg.agents])
    contacts, centres, surface = collisions(np.arange(k) * 0.1, q, body, obstacle_shapes(cfg),
                                            cfg.ids)
    print(f"tlogs: centres {centres:.2f} m apart at the closest, {surface:.2f} m off a column")
    assert contacts == [], contacts
    # the lost agent's vehicle was landed by the ground: on the ground at the end
    z = q[-1, cfg.index_of(VICTIM), 2]
    assert z < 0.3, f"vehicle {VICTIM} at {z:.2f} m at the end"
