"""`control.clear_slots` (agents/assemble.py `consensus_shift`, agents/control/controller.py):
the formation's consensus point moved off obstacles that block a slot, along the predefined
law's own time base, and held there (each agent pinned to where the shifted law would have
it) against what avoidance, the limits and late periods do to the mean; the seed's law to the
bit where nothing is blocked."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml
from conftest import CONFIGS

from agents.assemble import (
    PLAN_OBSTACLE_MARGIN_M,
    PLAN_Z_FLOOR_M,
    consensus_shift,
    control_params,
    graph_adjacency,
    neighbour_table,
    obstacle_shapes,
    planned_obstacle_clearance,
)
from agents.config import ConfigError, parse
from agents.control.barrier import sensing_for
from agents.control.consensus import consensus_error, tbg_scalar
from agents.control.controller import PIN_WEIGHT, ControllerState, control_step, latch_start
from agents.control.obstacles import ObstacleSet
from agents.control.plan import SHORTFALL_M, clear_point
from agents.control.tasks import Chosen
from agents.control.tracking import agreed_point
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


def test_the_shift_clears_the_seeds_own_start_and_is_none_with_no_obstacle_near() -> None:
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
    """Columns far from every path: no slot is blocked, so the key neither shifts nor pins,
    and the run is bit for bit the run without it."""
    data = yaml.safe_load((CONFIGS / "paper_predefined.yaml").read_text())
    for ob in data["obstacles"]:
        ob["center_xy_m"] = [ob["center_xy_m"][0] + 50.0, ob["center_xy_m"][1]]
    data["control"]["avoidance"] = avoidance
    data["agents"] = [data["agents"][i] for i in (0, 2, 4)]  # three whose paths do not meet
    data["graph"]["edges"] = [[1, 3], [3, 5]]
    off = parse(data)
    data["control"]["clear_slots"] = True
    on = parse(data)
    assert control_params(on).pin_m is None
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


def _pinned():
    """The seed's world with the key, its params (shifted and pinned), and one agent at the
    origin latched there with its neighbour on it (e_v = 0)."""
    cfg = _cfg(clear_slots=True)
    p = control_params(cfg)
    assert p.pin_m is not None
    qv = np.zeros((1, 3))
    st = latch_start(ControllerState.initial(1), np.zeros((1, 3)), qv)
    return cfg, p, st, qv


def test_ideal_vehicles_fly_the_shifted_straight_paths_and_a_displaced_one_is_pulled_back() -> None:
    """The seed's seven agents on their own graph (not complete: (32)'s feed-forward alone
    would not take them straight), ideal vehicles, nothing avoided: every virtual agent flies
    r_i(t) = h_p q_vi(0) + (1 − h_p) c* to within the Euler step's error, ends at c*, starts
    with velocity 0; and one displaced off its path is pulled back by the pin and its
    neighbours."""
    cfg = _cfg(clear_slots=True)
    p = control_params(cfg)
    c = np.array(p.pin_m)
    qv0 = cfg.starts_enu_m() + cfg.offsets_enu_m()
    nbr, w = neighbour_table(graph_adjacency(cfg))
    st = latch_start(ControllerState.initial(7), consensus_error(qv0, qv0[nbr], w), qv0)
    qv, dt, worst, none = qv0.copy(), 1e-3, 0.0, Chosen.none(7)
    for k in range(round((p.tf_s + 0.5) / dt)):
        t = k * dt
        h = tbg_scalar(t, p.tf_s)[0]
        worst = max(worst, float(np.abs(qv - (h * qv0 + (1.0 - h) * c)).max()))
        st, out = control_step(p, st, t, qv, qv[nbr], w, none)
        if k == 0:
            assert not out.u.any()
        qv = qv + dt * out.u
    assert worst < 1e-3, worst
    np.testing.assert_allclose(qv, np.broadcast_to(c, qv.shape), atol=1e-3)
    off = qv + np.array([[0.0, 0.05, 0.0]] + [[0.0, 0.0, 0.0]] * 6)
    _, a = control_step(p, st, p.tf_s + 1.0, qv, qv[nbr], w, none)
    _, b = control_step(p, st, p.tf_s + 1.0, off, off[nbr], w, none)
    pull = -0.05 * p.k_f * (PIN_WEIGHT + w[0].sum())  # the pin's and the consensus' k_f Σ a_1j
    np.testing.assert_allclose((b.u - a.u)[0], [0.0, pull, 0.0], atol=1e-9)


def test_an_agent_not_latched_yet_is_not_pinned_and_its_avoidance_stays() -> None:
    """Before its formation starts (paused: ref_q0 not latched) the pin adds nothing, so an
    agent inside a column's security distance is still pushed out (a NaN reference would have
    commanded it 0, avoidance and all)."""
    cfg = _cfg(clear_slots=True, avoidance="barrier")
    p = control_params(cfg)
    st = ControllerState.initial(1)
    o2 = np.array(cfg.obstacles[1].center_xy_m)
    pos = np.array([[o2[0] - 0.55, o2[1], 2.0]])  # 0.35 m from o2's surface, inside R = 0.5
    qv = pos + cfg.offsets_enu_m()[:1]
    sense = sensing_for(ObstacleSet(obstacle_shapes(cfg)), p)
    chosen = sense.attend(pos, np.zeros((1, 0, 3)), np.zeros((1, 0), bool),
                          np.zeros((1, 0), np.int64), np.array([sense.obstacles.k]))
    _, out = control_step(p, st, 1.0, qv, qv[:, None, :], np.ones((1, 1)), chosen,
                          formation_gate=np.zeros(1))
    assert not out.invalid.any()
    assert out.u[0, 0] < -0.01, out.u  # away from o2


def test_a_live_start_among_the_columns_forms_by_t_f_on_its_planned_detours() -> None:
    """Random start 1 of the live config (PX4-like response, R = 1 m, 5 columns): the barriers
    alone leave two slots inside R around where the formation rests, 0.14 m off at 26 s. With
    the key the point moves 2.5 m clear, the paths to it are planned round the columns and
    each other, and the formation is within its 0.05 m tolerance from t_f + 0.5 s on (0.055 m
    at t_f: the PX4-like lag behind the detours' last window), with every slot clear, no
    contact and the velocity 0 at t = 0."""
    runs = {}
    for on in (False, True):
        cfg = _cfg("paper_predefined_live.yaml", avoidance="barrier", clear_slots=on)
        r = simulate(cfg, starts_enu_m=random_starts(cfg, 1), duration_s=21.0 if on else 26.0)
        err = formation_error(r.q_v)
        runs[on] = (float(err[-1]), _slot_clearance(cfg, r.q_v[-1].mean(axis=0)), r, err)
    r_s = cfg.control.security_distance_m
    assert runs[False][0] > cfg.simulation.tolerance_m and runs[False][1] < r_s, runs[False][:2]
    err, r = runs[True][3], runs[True][2]
    k = int(np.searchsorted(r.t, cfg.control.tf_s + 0.5))
    assert err[k:].max() <= cfg.simulation.tolerance_m, err[k:].max()
    assert runs[True][1] > r_s
    assert not r.u[0].any()
    gaps = np.linalg.norm(r.q[:, :, None] - r.q[:, None], axis=3) + 1e3 * np.eye(7)
    assert gaps.min() > 2 * cfg.agents[0].body_radius_m
    assert ObstacleSet(obstacle_shapes(cfg)).query(r.q.reshape(-1, 3))[0].min() > 0.5


def test_a_row_with_bad_inputs_is_commanded_zero_for_that_period_only() -> None:
    """A non-finite input is commanded 0 for that period only; the next finite period commands
    as if the bad one had not been."""
    _, p, st, qv = _pinned()
    none = Chosen.none(1)
    nb, w = np.array([[[1.0, 0.0, 2.0]]]), np.ones((1, 1))
    st, out = control_step(p, st, 0.5, np.array([[np.nan, 0.0, 2.0]]), nb, w, none)
    assert out.invalid.all() and not out.u.any()
    _, fresh = control_step(p, latch_start(ControllerState.initial(1), np.zeros((1, 3)), qv),
                            0.6, np.array([[0.0, 0.0, 2.0]]), nb, w, none)
    st, out = control_step(p, st, 0.6, np.array([[0.0, 0.0, 2.0]]), nb, w, none)
    assert not out.invalid.any() and out.u.any()
    np.testing.assert_array_equal(out.u, fresh.u)


def test_an_agent_paused_through_t_f_is_pulled_to_its_shifted_slot_once_it_moves() -> None:
    """Paused (gate 0) over the whole of [0, t_f], an agent (latched at the origin) flies none
    of the way to c*; once it moves again the pin pulls it the whole way, PIN_WEIGHT × k_f c* (its
    neighbour on it: e_v = 0)."""
    cfg, p, st, qv = _pinned()
    none, w = Chosen.none(1), np.ones((1, 1))
    t = 0.0
    while t <= cfg.control.tf_s + 1e-9:
        st, out = control_step(p, st, t, qv, qv[:, None, :], w, none,
                               formation_gate=np.zeros(1))
        assert not out.u.any()
        t += 0.01
    _, out = control_step(p, st, t, qv, qv[:, None, :], w, none)
    np.testing.assert_allclose(out.u[0], PIN_WEIGHT * p.k_f * np.array(p.pin_m), atol=1e-9)


def test_the_clear_point_is_found_where_the_descent_from_the_mean_stops_between_columns() -> None:
    """Random start 5 of the live config (R = 1 m, 7 slots among 5 columns): the descent from
    the starts' mean stops 0.2 m short between two columns; the search finds the nearest shift
    at which every slot is R + 0.2 m clear (within SHORTFALL_M), 2.3 m away."""
    cfg = _cfg("paper_predefined_live.yaml", clear_slots=True)
    off = cfg.offsets_enu_m()
    c = agreed_point(random_starts(cfg, 5) + off)
    shapes = obstacle_shapes(cfg)
    level = cfg.control.security_distance_m + PLAN_OBSTACLE_MARGIN_M
    x = clear_point(c, off, shapes, level, PLAN_Z_FLOOR_M)
    clearance = ObstacleSet(shapes).query(x[None] - off)[0].min()
    assert clearance >= level - SHORTFALL_M
    assert 2.0 < np.linalg.norm(x - c) < 2.6
    np.testing.assert_array_equal(clear_point(c, off, shapes, level, PLAN_Z_FLOOR_M), x)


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
    near = planned_obstacle_clearance(parse(data))
    assert 0.0 < near < 10.0 and f"its planned paths keep {near:.2f} m from" in said, said
    starts = ObstacleSet(obstacle_shapes(parse(data))).query(parse(data).starts_enu_m())[0]
    assert f", its starts {starts.min():.2f} m" in said, said  # what a path's level is held to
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


def test_a_point_nothing_blocks_is_pinned_where_avoidance_would_move_it() -> None:
    """Dense world, random start 73: no slot around the starts' consensus point is blocked, but
    the paths run through the forest. Unpinned, avoidance moved the mean 2.3 m, until two
    slots lay 0.34 and 0.38 m from columns, and the formation rested 1.83 m short (measured:
    `gcs sim configs/dense_world.yaml --random-start 73 --avoidance barrier --clear-slots
    off`); pinned where it is, the formation comes in by t_f with no contact."""
    from gcs.sim import random_graph

    cfg = _cfg("dense_world.yaml", avoidance="barrier", clear_slots=True)
    q0 = random_starts(cfg, 73)
    cfg = random_graph(cfg, 73)
    assert consensus_shift(cfg, q0) == (0.0, 0.0, 0.0)
    r = simulate(cfg, starts_enu_m=q0)
    err = formation_error(r.q_v)
    tf = cfg.control.tf_s
    assert err[r.t >= tf].max() < 0.05, err[r.t >= tf].max()
    assert _slot_clearance(cfg, r.q_v[-1].mean(axis=0)) > cfg.control.security_distance_m
    gaps = np.linalg.norm(r.q[:, :, None] - r.q[:, None], axis=3) + 1e3 * np.eye(r.q.shape[1])
    assert gaps.min() > 0.5


def test_a_box_turns_a_detour_round_a_column_to_the_side_it_allows() -> None:
    """Unbounded, the path past a column goes to the agent's right (−y here); with the box's
    face just beside the straight path, round the other side, as clear."""
    from agents.control.obstacles import column
    from agents.control.plan import plan_detours, planned_clearance, planned_paths
    from agents.control.tracking import PIN_WINDOWS

    col = [column((3.0, 0.0), 0.2)]
    q0, slots = np.array([[0.0, 0.0, 2.0]]), np.array([[6.0, 0.0, 2.0]])
    box = (np.array([-1.0, -0.1, 0.5]), np.array([7.0, 3.0, 6.0]))
    s = np.linspace(0.0, 1.0, 401)
    for bx, side in ((None, -1.0), (box, 1.0)):
        b = plan_detours(q0, slots, (0.5, 0.5, 1.0), 1.66, col, 0.7, 0.5, box=bx,
                         windows=PIN_WINDOWS, hard_gap=(0.25, 0.2))
        y = planned_paths(q0, slots, b, s, windows=PIN_WINDOWS)[..., 1]
        assert (y.max() if side > 0 else -y.min()) > 0.8, (y.min(), y.max())
        assert planned_clearance(q0, slots, b, (0.5, 0.5, 1.0), col,
                                 windows=PIN_WINDOWS)[1] > 0.69
    assert y.min() > -0.1 - 0.02


def test_planned_detours_keep_inside_the_geofence_less_its_margin() -> None:
    """The live config's own start: the plan keeps 1 m inside every face of the geofence
    that the start and the slot are inside (unbounded, one bump's detour of agent 6 climbed
    to 7.14 m, 0.86 m under the 8 m fence, which would clip the command)."""
    from agents.assemble import (
        PLAN_FENCE_MARGIN_M,
        pinned_progress,
        plan_box,
        shift_and_target,
        shifted_detours,
    )
    from agents.control.plan import planned_paths
    from agents.control.tracking import PIN_WINDOWS

    cfg = _cfg("paper_predefined_live.yaml")
    target = shift_and_target(cfg)[1]
    b = shifted_detours(cfg, target)
    q0, slots = cfg.starts_enu_m(), np.asarray(target)[None] - cfg.offsets_enu_m()
    p = planned_paths(q0, slots, b, np.linspace(0.0, 1.0, 401), pinned_progress, PIN_WINDOWS)
    lo, hi = plan_box(cfg)
    fence = cfg.runtime.geofence
    assert np.allclose(hi, np.asarray(fence.max_enu_m) - PLAN_FENCE_MARGIN_M)
    assert np.all(p <= hi + 0.02) and np.all(p >= lo - 0.02), (p.min((0, 1)), p.max((0, 1)))
