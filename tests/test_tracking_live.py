"""The tracking law live (issue 14): the seed's scenario on the mock with t_f = 4 s, agreed over
real Zenoh, flown over real MAVLink, judged from what the vehicles report."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from conftest import CONFIGS
from test_launch import _launch, _tlog_tracks

from agents.config import load
from gcs.metrics import formation_error
from gcs.trajectory import load_trajectory

pytestmark = pytest.mark.slow


# a heavier frame than PX4's default: slower attitude, less drag, a slower climb. Flown with
# PX4's fitted numbers instead of its own, this scenario ends in contact (docs/tracking.md)
HEAVY = {"tau_accel_s": 0.4, "drag_1_s": 0.7, "tau_z_s": 0.3, "dead_time_z_s": 0.08}


def test_the_seeds_scenario_is_in_formation_at_tf_on_the_mock(tmp_path) -> None:
    """configs/paper_tracking_live.yaml (without its guard against a stalled host,
    `runtime.freeze_safe_s`, which costs the formation at t_f), its mock flying a heavier
    airframe than PX4's default: each agent identifies its vehicle at its start (near the
    airframe's lags and drag, and nearer them than PX4's default numbers: within 20 % and 25 %,
    which a loaded machine's fits need; the formation's bar is what the fits are for), the
    agents agree on the start before t0,
    then each flies the inverse of its own identified response along its planned reference.
    The bar: within 0.10 m at t_f + 0.5 s and 0.05 m from t_f + 2 s on (reported positions), no
    contact in the vehicles' own tlogs, no vehicle out of OFFBOARD, the first formation command
    still."""
    data = yaml.safe_load((CONFIGS / "paper_tracking_live.yaml").read_text())
    data["runtime"]["freeze_safe_s"] = 0.0  # the law as designed: nothing stalls here
    data["vehicles"]["response"]["identify"] = True
    data["vehicles"]["mock_airframe"] = HEAVY
    config = tmp_path / "tracking.yaml"
    config.write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp_path / "run"
    p = _launch(config, out, "--no-dashboard", timeout=300)
    assert p.returncode == 0, (out / "result.txt").read_text() if (out / "result.txt").exists() \
        else p.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["collisions"] == [] and m["offboard_losses"] == [], m
    log = (out / "logs" / "agents-1.log").read_text()
    assert log.count("formation start agreed") == 7, log[-3000:]
    idents = m["vehicle_response"]
    cfg = load(config)
    tf = cfg.control.tf_s
    r = load_trajectory(out / "trajectory.npz")
    err = formation_error(r.q_v)
    assert r.t[-1] >= tf + 2.0
    at = np.searchsorted(r.t, tf + 0.5)
    assert err[at] <= 0.10, err[at]
    assert err[r.t >= tf + 2.0].max() <= 0.05, err[r.t >= tf + 2.0].max()
    assert np.abs(r.u[0]).max() < 0.1, r.u[0]  # the formation starts from rest
    for aid, got in idents.items():  # (after the formation's bar: what it rests on)
        assert got["source"] == "identified", (aid, got)
        # (PX4's default: tau_accel_s 0.246, tau_z_s 0.20, drag_1_s 1.054, all outside these;
        # CI under load fitted tau_accel_s 0.44 once, 10 % off)
        for name in ("tau_accel_s", "tau_z_s"):
            assert got[name] == pytest.approx(HEAVY[name], rel=0.20), (aid, name, got)
        assert got["drag_1_s"] == pytest.approx(HEAVY["drag_1_s"], rel=0.25), (aid, got)
        # the dead time measured is the airframe's plus the links' and the loops' own, which
        # move on a busy machine (0.11 and 0.055 s seen in CI beside the other heavy tests)
        assert got["dead_time_z_s"] == pytest.approx(HEAVY["dead_time_z_s"], abs=0.05), got
    body = np.array([a.body_radius_m for a in cfg.agents])
    tracks = _tlog_tracks(out, 7)
    n = min(len(tr) for tr in tracks)
    q = np.stack([tr[:n] for tr in tracks], axis=1)
    gaps = np.linalg.norm(q[:, :, None] - q[:, None], axis=3) + np.eye(7) * 1e9
    assert (gaps > body[:, None] + body[None, :]).all(), gaps.min()
    cols = np.array([o.center_xy_m for o in cfg.obstacles])
    radii = np.array([o.radius_m for o in cfg.obstacles])
    to_col = np.linalg.norm(q[:, :, None, :2] - cols[None, None], axis=3) - radii
    assert to_col.min() > body.max(), to_col.min()
