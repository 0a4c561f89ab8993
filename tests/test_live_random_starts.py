"""Issue 13 on the live stack: the seed's scenario and random starts flown by `gcs launch` (real
mock, agent processes, Zenoh, UDP), judged from the vehicles' own tlogs."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import CONFIGS, ROOT
from test_launch import _tlog_tracks

from agents.assemble import obstacle_shapes
from agents.config import load
from gcs.metrics import collisions
from gcs.starts import random_start_config, takeoff_refusal

pytestmark = pytest.mark.slow

CONFIG = CONFIGS / "paper_predefined_live.yaml"
STARTS = 10  # random starts flown, the first that the mock can take off for
AT_ONCE = 3  # launches flying side by side (each with its own ports and bus namespace)


def _flyable_starts(count: int) -> list[int]:
    """The first `count` random starts whose vehicles the mock can stand apart (the others
    `gcs launch --random-start` refuses: tests/test_starts.py)."""
    cfg, data = load(CONFIG), yaml.safe_load(CONFIG.read_text())
    seeds, s = [], 0
    while len(seeds) < count:
        if takeoff_refusal(random_start_config(cfg, data, s, str(CONFIG))[0]) is None:
            seeds.append(s)
        s += 1
    return seeds


def _judge(out: Path) -> str:
    """One flight's safety from its tlogs, the whole flight (take-off and landing too), judged
    as `metrics.json` and `gcs sim` judge contacts (`gcs.metrics.collisions`): no two bodies and
    no body and column ever touch; a line of what it measured."""
    cfg = load(out / "config.yaml")
    body = np.array([a.body_radius_m for a in cfg.agents])
    tracks = _tlog_tracks(out, len(cfg.agents))
    k = min(len(tr) for tr in tracks)
    q = np.stack([tr[:k] for tr in tracks], axis=1)  # (T, N, 3) as the vehicles reported
    contacts, centres, surface = collisions(np.arange(k) * 0.1, q, body, obstacle_shapes(cfg),
                                            cfg.ids)
    assert [c for c in contacts if c["kind"] == "agents"] == [], (out.name, contacts)
    assert [c for c in contacts if c["kind"] == "obstacle"] == [], (out.name, contacts)
    # the barrier holds R off each column's surface in the agents' estimate; PX4's lag may
    # carry a vehicle a little past it (0.80 m at R = 1.0 measured live): half of R at least
    assert surface > 0.5 * cfg.control.security_distance_m, (out.name, surface)
    return f"centres {centres:.2f} m apart at the closest, {surface:.2f} m off a column"


@pytest.mark.xdist_group("heavy")  # three fleets at once load the machine on purpose
def test_the_seeds_scenario_and_10_random_starts_fly_live_without_contact(tmp_path) -> None:
    """The README's main config as shipped (the barriers, `clear_slots`) and 10 random starts
    of its start box, `gcs launch CONFIG --random-start S` (the start `gcs sim CONFIG
    --random-start S` flies: 200 of 200 stressed starts form in the simulator, 0 contacts),
    three launches at a time: each forms and lands (exit 0), no vehicle leaves OFFBOARD, and
    its tlogs show no contact from the take-off to the landing."""
    runs = [("seed", ())] + [(f"start-{s}", ("--random-start", str(s)))
                             for s in _flyable_starts(STARTS)]
    flying: list[tuple[str, float, subprocess.Popen]] = []
    lines = []
    try:
        while runs or flying:
            while runs and len(flying) < AT_ONCE:
                name, extra = runs.pop(0)
                with open(tmp_path / f"{name}.out", "w") as said:  # not a pipe: never fills
                    p = subprocess.Popen([sys.executable, "-m", "gcs.cli", "launch", str(CONFIG),
                                          "--headless", "--no-figures", "--no-dashboard",
                                          "--out", str(tmp_path / name), *extra],
                                         stdout=said, stderr=subprocess.STDOUT, cwd=ROOT)
                flying.append((name, time.monotonic(), p))
                time.sleep(1.0)
            for name, t_start, p in list(flying):
                if p.poll() is None:
                    # the launcher's own wait is 2 t_f + 10 s of formation, then the landing
                    assert time.monotonic() - t_start < 240, f"{name} still flying after 240 s"
                    continue
                flying.remove((name, t_start, p))
                lines.append(_check_flight(tmp_path, name, p.returncode, t_start))
            time.sleep(0.5)
    finally:
        for _, _, p in flying:
            p.kill()
            p.wait()
    print("\n" + "\n".join(lines))


def _check_flight(tmp_path: Path, name: str, code: int, t_start: float) -> str:
    """One finished launch: its exit, metrics and tlogs; a line of what it measured."""
    out = tmp_path / name
    said = (tmp_path / f"{name}.out").read_text()
    if code != 0:  # the launcher's verdict first (a tuple's repr would be cut short)
        result = (out / "result.txt").read_text() if (out / "result.txt").exists() else "?"
        pytest.fail(f"{name}: {result.strip()}\n{said[-3000:]}")
    m = json.loads((out / "metrics.json").read_text())
    assert m["collisions"] == [] and m["offboard_losses"] == [], (name, m)
    assert m["convergence_time_s"] is not None, (name, m)
    if name != "seed":
        assert m["random_start_seed"] == int(name.split("-")[1])
    # what flew: the barriers, and the formation's point planned by clear_slots
    assert "avoidance barrier" in (out / "logs" / "agents-1.log").read_text()
    assert "control.clear_slots: " in said, name
    return (f"{name}: formed at {m['convergence_time_s']:.1f} s, {_judge(out)}, "
            f"flight {time.monotonic() - t_start:.0f} s")
