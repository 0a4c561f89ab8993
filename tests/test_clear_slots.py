"""`control.clear_slots` (agents/assemble.py `consensus_shift`, agents/control/controller.py):
the formation's consensus point moved off obstacles that block a slot, along the predefined
law's own time base, and kept there against the displacement avoidance gives the agents; the
seed's law to the bit where nothing is blocked and nothing departs from it."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml
from conftest import CONFIGS

from agents.assemble import consensus_shift, control_params, obstacle_shapes
from agents.config import ConfigError, parse
from agents.control.controller import (
    KEEP_MAX_M,
    KEEP_MAX_M_S,
    ControllerState,
    _repayment,
    control_step,
    latch_start,
)
from agents.control.obstacles import ObstacleSet
from agents.control.tasks import Chosen
from gcs.metrics import formation_error
from gcs.sim import simulate
from gcs.starts import random_starts


def _cfg(name: str = "paper_predefined.yaml", **control):
    data = yaml.safe_load((CONFIGS / name).read_text())
    data["control"] = {**data["control"], **control}
    return parse(data)


def _slot_clearance(cfg, point: np.ndarray) -> float:
    signed, _ = ObstacleSet(obstacle_shapes(cfg)).query(point - cfg.offsets_enu_m())
    return float(signed.min())


def test_the_shift_clears_the_seeds_own_start_and_is_none_where_nothing_is_blocked() -> None:
    """The seed's Section 4.2 start puts agent 2's slot 0.40 m from o2 (R = 0.5 m): the shift
    moves the point to where every slot is R + 0.2 m clear. With the columns 50 m away there
    is nothing to clear: no shift, and the key is off unless asked for."""
    cfg = _cfg(clear_slots=True)
    c = (cfg.starts_enu_m() + cfg.offsets_enu_m()).mean(axis=0)
    assert _slot_clearance(cfg, c) < 0.45
    d = np.array(consensus_shift(cfg))
    assert 0.1 < np.linalg.norm(d) < 1.0
    assert _slot_clearance(cfg, c + d) == pytest.approx(0.7, abs=0.02)
    assert consensus_shift(_cfg()) is None  # off by default
    data = yaml.safe_load((CONFIGS / "paper_predefined.yaml").read_text())
    for ob in data["obstacles"]:
        ob["center_xy_m"] = [ob["center_xy_m"][0] + 50.0, ob["center_xy_m"][1]]
    data["control"]["clear_slots"] = True
    assert consensus_shift(parse(data)) is None


@pytest.mark.parametrize("avoidance", ["seed", "barrier"])
def test_where_nothing_departs_from_the_law_the_run_is_the_seeds_to_the_bit(avoidance) -> None:
    """Columns far from every path: the repayment is armed (the world has obstacles) but
    nothing ever displaces an agent, so it stays exactly 0 and the run is bit for bit the
    run without the key."""
    data = yaml.safe_load((CONFIGS / "paper_predefined.yaml").read_text())
    for ob in data["obstacles"]:
        ob["center_xy_m"] = [ob["center_xy_m"][0] + 50.0, ob["center_xy_m"][1]]
    data["control"]["avoidance"] = avoidance
    data["agents"] = [data["agents"][i] for i in (0, 2, 4)]  # three whose paths do not meet
    data["graph"]["edges"] = [[1, 3], [3, 5]]
    off = parse(data)
    data["control"]["clear_slots"] = True
    on = parse(data)
    assert control_params(on).keep_rate_1_s > 0 and control_params(on).shift_m is None
    a, b = simulate(off, duration_s=2.0), simulate(on, duration_s=2.0)
    assert not a.acting.any()
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.q, b.q)


def test_a_start_the_barriers_deadlock_in_forms_by_t_f_with_its_slots_clear() -> None:
    """Random start 823 of the seed's world: the barriers (which hold R strictly) deadlock
    1.85 m short, a slot 0.12 m inside R around where the formation came to rest. With the
    key the formation is in place by t_f + 0.5 s with every slot clear of R, and the velocity
    at t = 0 is still 0."""
    data = yaml.safe_load((CONFIGS / "paper_predefined.yaml").read_text())
    data["control"]["avoidance"] = "barrier"
    runs = {}
    for on in (False, True):
        data["control"]["clear_slots"] = on
        cfg = parse(data)
        r = simulate(cfg, starts_enu_m=random_starts(cfg, 823), duration_s=4.6)
        k = int(np.searchsorted(r.t, cfg.control.tf_s + 0.5))
        runs[on] = (float(formation_error(r.q_v[k:k + 1])[0]),
                    _slot_clearance(cfg, r.q_v[-1].mean(axis=0)), r)
    r_s = cfg.control.security_distance_m
    assert runs[False][0] > 1.0 and runs[False][1] < r_s, runs[False][:2]
    assert runs[True][0] < 0.05 and runs[True][1] > r_s, runs[True][:2]
    assert not runs[True][2].u[0].any()


def test_a_row_with_bad_inputs_is_owed_nothing_and_the_agent_recovers() -> None:
    """A non-finite input is commanded 0 for that period only: the repayment stays finite, and
    the next finite period commands as if the bad one had not been."""
    p = control_params(_cfg(clear_slots=True))
    none = Chosen.none(1)
    st = latch_start(ControllerState.initial(1), np.array([[1.0, 0.0, 0.0]]))
    nb, w = np.array([[[1.0, 0.0, 2.0]]]), np.ones((1, 1))
    st, out = control_step(p, st, 0.5, np.array([[np.nan, 0.0, 2.0]]), nb, w, none)
    assert out.invalid.all() and not out.u.any()
    st, out = control_step(p, st, 0.6, np.array([[0.0, 0.0, 2.0]]), nb, w, none)
    assert not out.invalid.any() and np.isfinite(out.u).all() and out.u.any()
    assert np.isfinite(st.keep_p).all() and not st.keep_p.any()


def test_the_shift_a_pause_keeps_an_agent_from_flying_is_owed() -> None:
    """Paused (gate 0) over the whole of [0, t_f], an agent flies none of the shift δ; it owes
    all of it (P = −δ), and repays toward it once it moves again."""
    cfg = _cfg(clear_slots=True)
    p = control_params(cfg)
    delta = np.array(p.shift_m)
    none = Chosen.none(1)
    qv = np.zeros((1, 3))
    st = latch_start(ControllerState.initial(1), np.zeros((1, 3)))
    t = 0.0
    while t <= cfg.control.tf_s + 1e-9:
        st, out = control_step(p, st, t, qv, qv[:, None, :], np.ones((1, 1)), none,
                               formation_gate=np.zeros(1))
        assert not out.u.any()
        t += 0.01
    owed, r = _repayment(p, st, t)
    np.testing.assert_allclose(owed[0], -delta, atol=0.01)
    np.testing.assert_allclose(r[0], p.keep_rate_1_s * delta, atol=0.01)  # toward δ


def test_the_repayment_integrates_what_was_flown_off_the_law_and_is_capped() -> None:
    """P grows by the last period's departure times the time it was held (a late period
    counts in full), the repayment is −κP at most KEEP_MAX_M_S, and P at most KEEP_MAX_M."""
    p = control_params(_cfg(clear_slots=True))
    st = ControllerState.initial(2)
    st = st._replace(keep_a=np.array([[0.2, 0.0, 0.0], [0.0, 0.0, 0.0]]), keep_t=np.zeros(2))
    owed, r = _repayment(p, st, 0.5)
    np.testing.assert_allclose(owed, [[0.1, 0, 0], [0, 0, 0]])
    np.testing.assert_allclose(r, -p.keep_rate_1_s * owed)
    assert not r[1].any()
    st = st._replace(keep_a=np.array([[50.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    owed, r = _repayment(p, st, 2.0)
    assert np.linalg.norm(owed[0]) == pytest.approx(KEEP_MAX_M)
    assert np.linalg.norm(r[0]) == pytest.approx(min(KEEP_MAX_M_S, p.keep_rate_1_s * KEEP_MAX_M))


def test_a_limited_agent_owes_what_the_limit_took_and_repays_it_at_the_limit() -> None:
    """An agent whose command is clipped by its velocity limit owes what the limit took (at
    most KEEP_MAX_M); once nothing pulls it repays that at the speed the limit leaves, the part
    of the repayment the limit takes is not owed again (no wind-up)."""
    data = yaml.safe_load((CONFIGS / "paper_predefined.yaml").read_text())
    data["control"].update(clear_slots=True, velocity_limits={"max_speed_m_s": 0.5})
    data["runtime"] = {**data.get("runtime", {}), "goto_speed_m_s": 0.5}
    cfg = parse(data)
    p = control_params(cfg)
    none = Chosen.none(1)
    qv = np.zeros((1, 3))

    def step(st, t, target):
        nb = (qv + target)[:, None, :]
        return control_step(p, st, t, qv, nb, np.ones((1, 1)), none)

    st = latch_start(ControllerState.initial(1), np.array([[0.0, 0.0, 0.0]]))
    st = st._replace(e_v0=np.zeros((1, 3)))
    for k in range(5):  # pulled at k_f·2 m = 40 m/s, flown at 0.5: the debt grows
        st, out = step(st, 5.0 + 0.1 * k, np.array([[2.0, 0.0, 0.0]]))
    grown = float(np.linalg.norm(_repayment(p, st, 5.5)[0]))
    assert grown == pytest.approx(KEEP_MAX_M)  # 39.5 m/s × 0.5 s owed, capped
    for k in range(30):  # nothing pulls any more: the repayment, flown at the 0.5 m/s limit,
        st, out = step(st, 5.5 + 0.1 * k, np.zeros((1, 3)))  # shrinks it by 0.5 m a second
        np.testing.assert_allclose(out.u, [[0.5, 0.0, 0.0]])
    left = float(np.linalg.norm(_repayment(p, st, 8.5)[0]))
    assert left == pytest.approx(grown - 0.5 * 3.0, abs=1e-6)


def test_clear_slots_is_refused_off_the_predefined_law_and_beside_static_agents() -> None:
    data = yaml.safe_load((CONFIGS / "paper_predefined.yaml").read_text())
    data["control"]["clear_slots"] = True
    data["control"]["law"] = "finite"
    with pytest.raises(ConfigError, match=r"control\.clear_slots: .*needs law predefined"):
        parse(data)
    data["control"]["law"] = "predefined"
    data["agents"][0]["static"] = True
    with pytest.raises(ConfigError, match=r"control\.clear_slots: static agents"):
        parse(data)


def test_gcs_check_says_how_far_the_point_moves(tmp_path) -> None:
    data = yaml.safe_load((CONFIGS / "paper_predefined.yaml").read_text())
    data["control"].update(clear_slots=True, avoidance="barrier")
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(data))
    out = subprocess.run([sys.executable, "-m", "gcs", "check", str(path)], capture_output=True,
                         text=True, timeout=120)
    said = out.stdout + out.stderr
    assert out.returncode == 0, said
    assert "consensus point moves by (0.10, -0.28, 0.00) m" in said, said
    assert "slots lie inside R" not in said  # the shift clears them


def test_gcs_sim_records_the_scheme_its_flags_chose_for_gcs_report(tmp_path) -> None:
    """`--avoidance` and `--clear-slots` override the file; DIR/config.yaml (what `gcs report`
    reads) says what flew, and so does metrics.json."""
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "gcs", "sim", str(CONFIGS / "paper_predefined.yaml"),
                        "--avoidance", "barrier", "--clear-slots", "on", "--duration", "0.3",
                        "--no-figures", "--out", str(out)], capture_output=True, text=True,
                       timeout=180)
    assert p.returncode == 0, p.stdout + p.stderr
    flown = yaml.safe_load((out / "config.yaml").read_text())["control"]
    assert flown["avoidance"] == "barrier" and flown["clear_slots"] is True
    m = json.loads((out / "metrics.json").read_text())
    assert m["avoidance"] == "barrier"
    np.testing.assert_allclose(m["consensus_shift_m"], consensus_shift(_cfg(clear_slots=True)),
                               atol=1e-4)
