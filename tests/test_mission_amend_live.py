"""Issue 17's commands at run time on the live stack: a three-vehicle mission (one `form`) flown
by `gcs launch` on the mock, amended from another terminal while it flies — `gcs goto` moves
the formation once it has formed, then `gcs reshape` turns it into a line — as authenticated as
the other fleet commands (signed, the agents' answers printed). The launcher follows the
amendments (its mission's end moves) and judges every step."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from conftest import CONFIGS, ROOT

from agents.config import load

pytestmark = pytest.mark.slow


def _wait_log(path, text: str, proc, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        time.sleep(0.2)
    raise AssertionError(f"{text!r} not in {path.name} (launcher exit {proc.poll()})")


def _gcs(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)


def _launch_triangle(tmp_path, name: str, mission: list):
    """triangle_live.yaml with `mission`, launched headless: (its config, run dir, process)."""
    data = yaml.safe_load((CONFIGS / "triangle_live.yaml").read_text())
    data["fleet"]["name"] = name
    data["mission"] = mission
    fleet = tmp_path / f"{name}.yaml"
    fleet.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs", "launch", str(fleet), "--headless", "--out", str(out),
         "--no-figures"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, start_new_session=True)
    return load(fleet), out, proc


@pytest.mark.xdist_group("heavy")
def test_goto_and_reshape_amend_a_flying_mission(tmp_path) -> None:
    cfg, out, proc = _launch_triangle(tmp_path, "amend-live", [{"form": {"tf_s": 8.0}}])
    try:
        log = out / "logs" / "agents-1.log"
        _wait_log(log, "mission step 0 (form) begins", proc, 240)
        point = (cfg.starts_enu_m() + cfg.offsets_enu_m()).mean(axis=0)
        goal = point + np.array([3.0, 1.0, 0.0])
        got = _gcs("goto", str(out), "--enu", *map(str, goal), "--speed", "1.0")
        print(got.stdout, got.stderr)
        assert got.returncode == 0, got.stdout + got.stderr
        assert got.stdout.count("mission ok") == 3, got.stdout
        _wait_log(log, "mission step 1 (move) begins", proc, 30)
        got = _gcs("reshape", str(out), "--formation", "line", "--spacing", "2.0", "--tf",
                   "8")
        assert got.returncode == 0, got.stdout + got.stderr
        # refused by every agent, said why: a slot outside the geofence
        bad = _gcs("goto", str(out), "--enu", "100", "0", "3")
        assert bad.returncode == 1 and bad.stdout.count("geofence") == 3, bad.stdout
        text, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)
    assert proc.returncode == 0, text[-3000:]
    assert "mission amended by the operator" in text
    m = json.loads((out / "metrics.json").read_text())
    for st in m["mission"]:
        print({k: v for k, v in st.items() if k != "contacts"})
    assert [st["kind"] for st in m["mission"]] == ["form", "move", "reshape"]
    assert m["collisions"] == []
    tol = cfg.vehicles.live_tolerance_m(cfg.simulation.tolerance_m)
    # the triangle's t_f = 8 s is short for PX4's lag: its form ends 0.11 m from the shape
    # (`gcs sim --dynamics px4` of the same file: 0.107 m; the seed's law without a mission:
    # 0.29 m at t_f), the move and the reshape within 0.05 m
    assert m["mission"][0]["formation_error_at_end_m"] <= 3 * tol, m["mission"][0]
    for st in m["mission"][1:]:
        assert st["formation_error_at_end_m"] <= tol, st
    assert m["mission"][2]["slot_error_at_end_m"] <= 2 * tol, m["mission"][2]
    # where the operator sent it, in a line along x
    final = np.array(m["consensus_point_m"])
    np.testing.assert_allclose(final, goal, atol=2 * tol)


@pytest.mark.xdist_group("heavy")
def test_a_hold_of_one_agent_holds_a_flying_mission_whole(tmp_path) -> None:
    """`gcs hold --agents 1` while the mission moves: the reference moves on, so only its
    neighbours pausing would tear the formation apart — the launcher holds the whole fleet,
    then lands it on the operator's `gcs land`."""
    _, out, proc = _launch_triangle(tmp_path, "hold-live", [
        {"form": {"tf_s": 8.0}},
        {"move": {"through_enu_m": [[6.0, 3.0, 2.5]], "speed_m_s": 0.5}}])
    try:
        log = out / "logs" / "agents-1.log"
        _wait_log(log, "mission step 1 (move) begins", proc, 240)
        time.sleep(2.0)
        got = _gcs("hold", str(out), "--agents", "1")
        assert got.returncode == 0, got.stdout + got.stderr
        _wait_log(log, "agent 3: FORMATION -> HOLD", proc, 20)  # not named, held all the same
        assert "agent 2: FORMATION -> HOLD" in log.read_text()
        got = _gcs("land", str(out))
        assert got.returncode == 0, got.stdout + got.stderr
        text, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)
    assert proc.returncode == 3, text[-3000:]  # an operator's command ended it
    assert "NOT LANDED" not in text
