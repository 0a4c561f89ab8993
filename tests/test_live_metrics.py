"""`gcs launch`'s metrics from the agents' beacons: the same definitions as `gcs sim`."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from conftest import CONFIGS

from agents.config import load
from agents.wire import Lifecycle, StateBeacon, decode_states, encode_state
from gcs.flight import live_metrics
from gcs.supervise import MissionFailed

T0 = 1_000_000.0


def _beacons(cfg, seconds: float = 4.0, rate_hz: float = 50.0):
    """Every agent at its start, commanded 0.5 m/s east, moving so; agent 1's reported
    position jumps 0.6 m at 1.0 s (an estimate reset), and it avoids from 2.0 to 2.5 s."""
    out = []
    starts = cfg.starts_enu_m()
    for k in range(int(seconds * rate_hz)):
        t = k / rate_hz
        for i, a in enumerate(cfg.ids):
            pos = starts[i] + np.array([0.5 * t, 0.0, 0.0])
            if i == 0 and t >= 1.0:
                pos = pos + np.array([0.0, 0.6, 0.0])
            h = 1.0 if (i == 0 and 2.0 <= t < 2.5) else 0.0
            out.append(StateBeacon(a, k, T0 + t + 0.001 * i, Lifecycle.FORMATION, pos,
                                   np.array([0.5, 0.0, 0.0]), pos + cfg.offsets_enu_m()[i],
                                   cmd_enu_m_s=np.array([0.5, 0.0, 0.0]), h=h))
    return out


def _ground(track):
    """A stand-in for `Ground`: its beacon records, as the wire carries them."""
    rec, bad = decode_states([encode_state(b) for b in track], [b.agent_id for b in track])
    assert bad == 0
    return SimpleNamespace(track_records=lambda: rec)


def test_a_beacon_stamped_far_ahead_neither_stretches_nor_crashes_the_metrics() -> None:
    """One beacon stamped a day ahead (a forged or broken clock) once made the 20 ms grid too
    big to allocate, and the launcher's last duties failed with it: the metrics ignore
    stamps ahead of this machine's clock."""
    cfg = load(CONFIGS / "paper_predefined_live.yaml")
    track = _beacons(cfg)
    bad = track[-1]
    track.append(StateBeacon(bad.agent_id, bad.seq + 1, T0 + 86400.0 * 365 * 100,
                             Lifecycle.FORMATION, bad.pos_enu_m, bad.vel_enu_m_s, bad.qv_enu_m))
    m = live_metrics(cfg, _ground(track), T0)
    assert m["duration_s"] == pytest.approx(4.0 - 1 / 50, abs=0.03)


def test_speed_and_accel_are_of_the_commands_not_of_position_jumps() -> None:
    cfg = load(CONFIGS / "paper_predefined_live.yaml")
    m = live_metrics(cfg, _ground(_beacons(cfg)), T0)
    assert m["max_speed_m_s"] == pytest.approx(0.5)  # a 0.6 m jump in 20 ms would read 30 m/s
    assert m["max_accel_m_s2"] == pytest.approx(0.0, abs=1e-9)
    assert m["avoidance_activations"] == 1
    assert not m["deadlocked"]  # the fleet is moving (reported velocities)
    assert m["duration_s"] == pytest.approx(4.0 - 1 / 50, abs=0.03)


def test_grid_waits_for_every_agent_and_refuses_too_little() -> None:
    cfg = load(CONFIGS / "paper_predefined_live.yaml")
    track = _beacons(cfg, seconds=2.0)
    late = cfg.ids[-1]  # this agent's first beacon comes only at 1.0 s
    track = [b for b in track if b.agent_id != late or b.stamp_s - T0 >= 1.0]
    m = live_metrics(cfg, _ground(track), T0)
    assert m["duration_s"] < 1.0 + 0.05  # judged only where every agent is known
    with pytest.raises(MissionFailed):
        live_metrics(cfg, _ground([]), T0)
    with pytest.raises(MissionFailed):
        live_metrics(cfg, _ground([b for b in track if b.agent_id != late]), T0)


def test_the_loop_figures_count_the_formation_only() -> None:
    """Neighbour ages and missed deadlines over the formation's beacons: two agents at 50 Hz
    for 10 s of FORMATION, one missing 20 deadlines in it (and 500 before it, on the way to
    its start, which do not count), ages 10 ms but for 1 % of periods at 80 ms."""
    from agents.wire import STATE_DTYPE
    from gcs.metrics import loop_figures

    t0, rate = 1000.0, 50.0
    recs = []
    for aid, missed in ((1, 0), (2, 20)):
        for k in range(-100, 501):  # 2 s before t0 (GOTO_START), then 10 s of formation
            r = np.zeros((), STATE_DTYPE)
            r["agent_id"], r["stamp_s"] = aid, t0 + k / rate
            r["lifecycle"] = int(Lifecycle.FORMATION if k >= 0 else Lifecycle.GOTO_START)
            r["missed_deadlines"] = 500 + missed * k // 500 if k >= 0 else 0
            r["neighbour_age_s"] = 0.08 if k % 100 == 7 else 0.01
            recs.append(r)
    got = loop_figures(np.array(recs), t0, t0 + 10.0, rate, int(Lifecycle.FORMATION))
    assert got["missed_deadline_share"]["max"] == pytest.approx(20 / 500, rel=1e-3)
    assert got["missed_deadline_share"]["mean"] == pytest.approx(10 / 500, rel=1e-3)
    assert got["neighbour_age_ms"]["p50"] == pytest.approx(10.0, abs=0.1)
    assert got["neighbour_age_ms"]["max"] == pytest.approx(80.0, abs=0.1)
    empty = loop_figures(np.zeros(0, STATE_DTYPE), t0, t0 + 1, rate, int(Lifecycle.FORMATION))
    assert empty["neighbour_age_ms"]["p99"] is None
    assert empty["missed_deadline_share"]["max"] is None
