"""A hundred drones live on one machine: a fleet file from `gcs new-fleet --count 100`, flown by
`gcs launch` on the mock with the dashboard on, as a user runs it — one agent host, real Zenoh,
real UDP MAVLink. It must form, touch nothing and keep every vehicle in OFFBOARD.

The loop's timing (late periods, neighbour data age) is printed, not asserted: it depends on
how busy this shared machine is. `bench/fleet_scale.py` holds it to issue 15's bar."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import ROOT

from agents.config import load

N = 100


@pytest.mark.slow
@pytest.mark.xdist_group("heavy")
def test_a_generated_hundred_drone_fleet_flies_live_with_the_dashboard(tmp_path) -> None:
    fleet = tmp_path / "fleet-100.yaml"
    made = subprocess.run([sys.executable, "-m", "gcs", "new-fleet", "--count", str(N),
                           "--formation", "grid", "--name", "hundred", "--out", str(fleet)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stdout + made.stderr
    assert len(load(fleet).ids) == N
    out = tmp_path / "run"
    run = subprocess.run([sys.executable, "-m", "gcs", "launch", str(fleet), "--headless",
                          "--out", str(out), "--no-figures"],
                         cwd=ROOT, capture_output=True, text=True, timeout=480)
    tail = (run.stdout + run.stderr)[-3000:]
    assert run.returncode == 0, tail
    m = json.loads((out / "metrics.json").read_text())
    assert m["agents"] == N and m["agent_processes"] == 1
    assert m["collisions"] == [], m["collisions"]
    assert m["convergence_time_s"] is not None, m["formation_error_at_tf_m"]
    assert m["offboard_losses"] == []
    assert m["min_agent_distance_m"] > 0.5  # bodies of 0.25 m radius never touch
    assert (out / "run.rrd").stat().st_size > 0  # the dashboard recorded the flight
    host = [ln for ln in (out / "logs" / "agents-1.log").read_text().splitlines()
            if "host loop:" in ln]
    print(f"\n{N} drones: formed at {m['convergence_time_s']:.2f} s (t_f {m['tf_s']:g} s), "
          f"closest {m['min_agent_distance_m']:.2f} m, late periods (worst agent) "
          f"{m['missed_deadline_share']}, neighbour age {m['neighbour_age_ms']}; "
          f"{host[-1].split('host loop: ')[-1] if host else 'no host-loop line'}")
