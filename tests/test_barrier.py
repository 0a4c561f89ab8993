"""`control.avoidance: barrier` (agents/control/barrier.py, docs/barrier.md): the exact
filter against a reference solver, the seed's law untouched where nothing is near, and the
encounters the seed's scheme stalls or collides in."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest
import yaml
from conftest import CONFIGS

from agents.assemble import control_params
from agents.config import parse
from agents.control.barrier import Barriers, barrier_bound, safe_velocity
from agents.control.controller import ControllerState, control_step, latch_start
from agents.control.obstacles import ObstacleSet, column
from gcs.metrics import formation_error
from gcs.sim import simulate


def _reference_qp(u: np.ndarray, g: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The projection by brute force: every active set of up to three of all the
    constraints, the feasible projection with non-negative multipliers (KKT), one by one."""
    if (g @ u - b).min() >= 0:
        return u
    found = []
    for size in (1, 2, 3):
        for s in combinations(range(len(b)), size):
            a = g[list(s)]
            lam, *_ = np.linalg.lstsq(a @ a.T, b[list(s)] - a @ u, rcond=None)
            x = u + a.T @ lam
            if lam.min() >= -1e-9 and (g @ x - b).min() >= -1e-9:
                found.append(x)
    assert found
    return min(found, key=lambda x: float(((x - u) ** 2).sum()))


@pytest.mark.parametrize("seed", range(40))
def test_the_filter_is_the_exact_projection(seed: int) -> None:
    """Random rows of 1–12 constraints, feasible by construction (u = 0 satisfies them with
    room), against SLSQP: the same velocity to 1e-6 m/s, and every constraint held."""
    rng = np.random.default_rng(seed)
    n, c = 5, int(rng.integers(1, 13))
    g = rng.normal(size=(n, c, 3)) * rng.uniform(0.5, 2.0, size=(n, c, 1))
    b = -rng.uniform(0.0, 3.0, size=(n, c))  # u = 0 is feasible
    u_n = rng.normal(scale=6.0, size=(n, 3))
    out = safe_velocity(u_n, g, b)
    for r in range(n):
        assert (g[r] @ out[r] - b[r]).min() >= -1e-7
        np.testing.assert_allclose(out[r], _reference_qp(u_n[r], g[r], b[r]), atol=1e-6)


@pytest.mark.parametrize("seed", range(12))
def test_the_filter_is_exact_beyond_all_max_constraints(seed: int) -> None:
    """Rows of 17–30 constraints (beyond `ALL_MAX`: solved by constraint generation), some
    absent (−inf), against the brute-force reference."""
    rng = np.random.default_rng(100 + seed)
    n, c = 3, int(rng.integers(17, 31))
    g = rng.normal(size=(n, c, 3))
    b = -rng.uniform(0.0, 2.0, size=(n, c))
    b[rng.random((n, c)) < 0.15] = -np.inf
    u_n = rng.normal(scale=8.0, size=(n, 3))
    out = safe_velocity(u_n, g, b)
    for r in range(n):
        live = np.isfinite(b[r])
        assert (g[r][live] @ out[r] - b[r][live]).min() >= -1e-7
        np.testing.assert_allclose(out[r], _reference_qp(u_n[r], g[r][live], b[r][live]),
                                   atol=1e-6)


def test_rows_that_need_nothing_are_returned_as_they_are() -> None:
    g = np.array([[[1.0, 0.0, 0.0]]])
    u_n = np.array([[2.0, 1.0, 0.0]])
    assert safe_velocity(u_n, g, np.array([[-1.0]])) is u_n
    assert safe_velocity(u_n, g, np.array([[-np.inf]])) is u_n


def _params(**kw):
    cfg = parse({"version": 1, "fleet": {"name": "b"},
                 "agents": [{"id": 1, "start_enu_m": [0, 0, 2], "offset_enu_m": [1, 0, 0]},
                            {"id": 2, "start_enu_m": [6, 0, 2], "offset_enu_m": [-1, 0, 0]}],
                 "graph": {"edges": [[1, 2]]},
                 "control": {"avoidance": "barrier", "lambda": 2.0,
                             "security_distance_m": 0.5, **kw}})
    return control_params(cfg)


def test_nothing_near_gives_the_seeds_formation_velocity_bit_for_bit() -> None:
    """Two agents 6 m apart, a column 2.5 m off: the barrier scheme's command is the seed's
    formation velocity exactly, and zero at t = 0 (32)."""
    p = _params()
    sense = Barriers(ObstacleSet([column((3.0, 2.7), 0.2)]), p.security_m, p.semi_axes_m,
                     p.agent_security, p.sensing_range_m)
    pos = np.array([[0.0, 0.0, 2.0], [6.0, 0.0, 2.0]])
    qv = pos + np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    nb, w = qv[[1, 0]][:, None, :], np.ones((2, 1))
    st = latch_start(ControllerState.initial(2), qv[[1, 0]] - qv, qv)
    for t in (0.0, 0.7, 2.5):
        st, out = control_step(p, st, t, qv, nb, w, sense.attend_all(pos))
        np.testing.assert_array_equal(out.u, p.limits.saturate(out.u_c))
        assert (out.h == 0).all()
        if t == 0.0:
            assert not out.u.any()


def test_a_barrier_entering_sensing_moves_no_bound() -> None:
    """At the edge of sensing a barrier allows any velocity (its bound is −inf there and
    tends to −inf as the edge comes near), so its appearance cannot jump the command."""
    p = _params()
    sense = Barriers(ObstacleSet([column((0.0, 0.0), 0.2)]), p.security_m, p.semi_axes_m,
                     p.agent_security, p.sensing_range_m)
    edge = 0.2 + p.sensing_range_m
    xs = edge - np.array([1e-1, 1e-2, 1e-3, 1e-4])
    bounds = [barrier_bound(sense.attend_all(np.array([[x, 0.0, 2.0]])), p.lam)[0, 0]
              for x in xs]
    assert all(np.diff(bounds) < 0) and bounds[-1] < -1e3
    beyond = sense.attend_all(np.array([[edge + 1e-3, 0.0, 2.0]]))
    assert barrier_bound(beyond, p.lam)[0, 0] == -np.inf


def _duel(scheme: str, column_in_way: bool, rate_hz: float = 100.0) -> dict:
    """Two agents swapping places head-on (their slots 4 m apart on the x axis), with a
    column on the line between them or not: the seed's worst case, a dead-centre encounter."""
    obstacles = [{"type": "column", "center_xy_m": [0.0, 0.0], "radius_m": 0.2}] \
        if column_in_way else []
    cfg = parse({
        "version": 1, "fleet": {"name": "duel"},
        "agents": [{"id": 1, "start_enu_m": [-3, 0, 2], "offset_enu_m": [-2, 0, 0]},
                   {"id": 2, "start_enu_m": [3, 0, 2], "offset_enu_m": [2, 0, 0]}],
        "graph": {"edges": [[1, 2]]},
        "control": {"law": "predefined", "predefined": {"k_f": 2.0, "tf_s": 6.0},
                    "avoidance": scheme, "lambda": 2.0, "security_distance_m": 0.5,
                    "rate_hz": rate_hz, "velocity_limits": {"max_speed_m_s": 3.0}},
        "obstacles": obstacles,
        "simulation": {"dt_s": 1.0 / rate_hz, "duration_s": 14.0, "dynamics": "ideal"},
    })
    r = simulate(cfg)
    d = np.linalg.norm(r.q[:, 0] - r.q[:, 1], axis=1)
    return {"error": float(formation_error(r.q[-1:] + r.offsets)[0]), "closest": float(d.min()),
            "jump": float(np.linalg.norm(np.diff(r.u, axis=0), axis=2).max()),
            "column": float(np.linalg.norm(r.q[:, :, :2], axis=2).min()) - 0.2}


@pytest.mark.parametrize("column_in_way", [False, True], ids=["head-on", "through-a-column"])
def test_a_dead_centre_swap_that_the_seed_stalls_in_completes(column_in_way: bool) -> None:
    """Exactly on the line, the seed's avoidance holds both agents at the security distance
    for ever (the pull is parallel to J: N u_c = 0). The barrier's shared escape turns both
    to their right: the swap completes, bodies apart, and the command is continuous: its
    largest change in one period shrinks with the period (100 → 400 Hz)."""
    seed = _duel("seed", column_in_way)
    assert seed["error"] > 1.0  # the seed's deadlock, still there
    new = _duel("barrier", column_in_way)
    assert new["error"] < 0.05, new
    assert new["closest"] > 0.5, new  # two 0.25 m bodies
    if column_in_way:
        assert new["column"] > 0.25, new  # the column's surface and a 0.25 m body
    fine = _duel("barrier", column_in_way, rate_hz=400.0)
    assert fine["error"] < 0.05 and fine["closest"] > 0.5, fine
    assert fine["jump"] < new["jump"] / 2.5, (new, fine)


def test_gcs_sim_compares_both_schemes_on_the_same_starts(tmp_path) -> None:
    """`gcs sim CONFIG --monte-carlo N --avoidance both`: one study per scheme on the same
    seeds, one table, the closest-approach figure; a failure's replay names its scheme."""
    import json
    import subprocess
    import sys

    import yaml

    cfg = {"version": 1, "fleet": {"name": "pair"},
           "agents": [{"id": 1, "start_enu_m": [-3, 0, 2], "offset_enu_m": [-1.5, 0, 0]},
                      {"id": 2, "start_enu_m": [3, 0, 2], "offset_enu_m": [1.5, 0, 0]}],
           "graph": {"edges": [[1, 2]]},
           "control": {"law": "predefined", "predefined": {"k_f": 2.0, "tf_s": 3.0},
                       "rate_hz": 50, "velocity_limits": {"max_speed_m_s": 3.0}},
           "obstacles": [{"type": "column", "center_xy_m": [0, 0], "radius_m": 0.2}],
           "simulation": {"dt_s": 0.02, "duration_s": 8.0, "dynamics": "ideal",
                          "start_box": {"min_enu_m": [-4, -1, 1.5], "max_enu_m": [4, 1, 2.5]}}}
    path = tmp_path / "pair.yaml"
    path.write_text(yaml.safe_dump(cfg))
    p = subprocess.run([sys.executable, "-m", "gcs.cli", "sim", str(path), "--out",
                        str(tmp_path / "cmp"), "--monte-carlo", "3", "--seed", "7",
                        "--avoidance", "both", "--jobs", "1"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "avoidance seed" in p.stdout and "avoidance barrier" in p.stdout
    studies = {s: json.loads((tmp_path / "cmp" / f"montecarlo-{s}.json").read_text())
               for s in ("seed", "barrier")}
    assert [r["seed"] for r in studies["seed"]["per_run"]] == [7, 8, 9]
    assert [r["seed"] for r in studies["barrier"]["per_run"]] == [7, 8, 9]
    assert studies["barrier"]["avoidance"] == "barrier"
    assert all("max_accel_m_s2" in r for r in studies["barrier"]["per_run"])
    assert (tmp_path / "cmp" / "closest_approach.png").stat().st_size > 10_000
    q = subprocess.run([sys.executable, "-m", "gcs.cli", "sim", str(path), "--out",
                        str(tmp_path / "x"), "--avoidance", "both"],
                       capture_output=True, text=True, timeout=120)
    assert q.returncode == 2 and "--monte-carlo" in q.stdout + q.stderr


def test_inside_a_barrier_the_command_pushes_out_at_its_bound() -> None:
    """Two agents stacked inside each other's barrier with no formation pull (u_c = 0, as a
    settled or paused agent): each commands the outward speed its half of the barrier asks,
    not 0 (the speed cap pulls toward the slowest safe velocity, not toward rest)."""
    from agents.control.barrier import barrier_velocity

    p = _params()
    sense = Barriers(ObstacleSet([]), p.security_m, p.semi_axes_m, p.agent_security,
                     p.sensing_range_m)
    pos = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]])  # 1 m apart, barrier at 1.41 m
    cons = sense.attend_all(pos)
    u, near = barrier_velocity(np.zeros((2, 3)), cons, p.lam)
    bound = barrier_bound(cons, p.lam)
    assert (near == 1.0).all()
    assert u[0, 2] < -0.1 and u[1, 2] > 0.1, u  # apart, vertically
    for i in range(2):
        assert (cons.grad[i] @ u[i] - bound[i])[np.isfinite(bound[i])].min() >= -1e-9


def test_coincident_agents_on_different_hosts_push_apart() -> None:
    """Each live agent calls `attend` with its own row: two at the same point get opposite
    gradients from the order of their keys, so they separate instead of pushing alike."""
    p = _params()
    sense = Barriers(ObstacleSet([]), p.security_m, p.semi_axes_m, p.agent_security,
                     p.sensing_range_m)
    here = np.array([[1.0, 2.0, 3.0]])
    a = sense.attend(here, here[None], np.ones((1, 1), bool), np.array([[11]]), np.array([10]))
    b = sense.attend(here, here[None], np.ones((1, 1), bool), np.array([[10]]), np.array([11]))
    assert a.grad[0, 0, 0] * b.grad[0, 0, 0] < 0
    assert np.isfinite(a.grad).all() and np.isfinite(b.grad).all()


def test_gcs_check_warns_when_sensing_ends_inside_a_barrier() -> None:
    """With avoidance barrier, a sensing range inside the obstacles' or the agents' barrier is
    named (a barrier would come into sensing with a jump); the shipped ranges are not."""
    from agents.checks import feasibility_report

    def notes(**control):
        cfg = parse({"version": 1, "fleet": {"name": "b"},
                     "agents": [{"id": 1, "start_enu_m": [0, 0, 2], "offset_enu_m": [1, 0, 0]},
                                {"id": 2, "start_enu_m": [6, 0, 2], "offset_enu_m": [-1, 0, 0]}],
                     "graph": {"edges": [[1, 2]]},
                     "control": {"predefined": {"k_f": 1.0, "tf_s": 10.0}, **control}})
        return [n for n in feasibility_report(cfg) if n.startswith("control.sensing_range_m")]

    assert notes(avoidance="barrier", sensing_range_m=3.0) == []
    short = notes(avoidance="barrier", sensing_range_m=1.2)
    assert len(short) == 1 and "agents' barrier (1.41 m" in short[0]
    both = notes(avoidance="barrier", sensing_range_m=0.4, security_distance_m=0.5)
    assert len(both) == 2
    assert notes(avoidance="seed", sensing_range_m=0.4, security_distance_m=0.5) == []


def _lagged_duel(lag_s: float) -> dict:
    """Two agents swapping through a column on PX4's measured velocity response (~0.5 s of
    lag), at 25 Hz and 3 m/s: the barrier as the ideal integrator's argument gives it is
    reached too late."""
    cfg = parse({
        "version": 1, "fleet": {"name": "lagged"},
        "agents": [{"id": 1, "start_enu_m": [-4, 0.05, 2], "offset_enu_m": [-2.5, 0, 0]},
                   {"id": 2, "start_enu_m": [4, -0.05, 2], "offset_enu_m": [2.5, 0, 0]}],
        "graph": {"edges": [[1, 2]]},
        "control": {"law": "predefined", "predefined": {"k_f": 4.0, "tf_s": 4.0},
                    "avoidance": "barrier", "lambda": 2.0, "security_distance_m": 0.5,
                    "lookahead_s": lag_s, "rate_hz": 25.0,
                    "velocity_limits": {"max_speed_m_s": 3.0}},
        "obstacles": [{"type": "column", "center_xy_m": [0.0, 0.0], "radius_m": 0.2}],
        "simulation": {"dt_s": 0.005, "duration_s": 8.0, "dynamics": "px4"},
    })
    r = simulate(cfg)
    return {"closest": float(np.linalg.norm(r.q[:, 0] - r.q[:, 1], axis=1).min()),
            "column": float(np.linalg.norm(r.q[:, :, :2], axis=2).min()) - 0.2}


def test_the_lag_margin_keeps_a_lagging_vehicle_out_of_a_column() -> None:
    """Without the lag margin a PX4-like vehicle runs on past the barrier into the column
    (its body, 0.25 m, overlaps the surface); judging each barrier nearer by 0.3 s of its
    closing speed (`control.lookahead_s`, the live configs' value) keeps it and the other
    agent clear."""
    late = _lagged_duel(0.0)
    assert late["column"] < 0.25, late  # the failure the margin is for
    kept = _lagged_duel(0.3)
    assert kept["column"] > 0.3 and kept["closest"] > 0.75, kept


def test_the_lag_margin_only_tightens_and_counts_closing_speed_alone() -> None:
    """h − τ max(0, −ḣ): an agent closing on a column at 2 m/s sees it 0.6 m nearer with
    τ = 0.3 s, one moving away or along it sees it where it is; two agents closing at 1 m/s
    each see each other nearer by τ times their relative closing rate; at rest nothing moves."""
    obstacles = ObstacleSet([column((0.0, 0.0), 0.2)])
    p = _params()
    plain = Barriers(obstacles, p.security_m, p.semi_axes_m, p.agent_security,
                     p.sensing_range_m)
    lagged = Barriers(obstacles, p.security_m, p.semi_axes_m, p.agent_security,
                      p.sensing_range_m, lag_s=0.3)
    pos = np.array([[1.2, 0.0, 2.0], [2.6, 0.0, 2.0]])  # agent 0 1.0 m off the surface
    base = plain.attend_all(pos)
    for vel, col_gain in (([[-2.0, 0.0, 0.0], [0.0, 0.0, 0.0]], 0.6),   # at the column
                          ([[2.0, 0.0, 0.0], [2.0, 0.0, 0.0]], 0.0),    # away, together
                          ([[0.0, 2.0, 0.0], [0.0, 2.0, 0.0]], 0.0),    # along it
                          ([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], 0.0)):   # at rest
        got = lagged.attend_all(pos, np.array(vel))
        assert (got.h <= base.h + 1e-12).all()
        assert got.h[0, 0] == pytest.approx(base.h[0, 0] - col_gain)
        np.testing.assert_array_equal(got.grad, base.grad)
    closing = lagged.attend_all(pos, np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]))
    k = obstacles.k
    rate = float(base.grad[0, k + 1] @ np.array([2.0, 0.0, 0.0]))  # ḣ = ∇h·(v_0 − v_1) < 0
    assert rate < 0 and closing.h[0, k + 1] == pytest.approx(base.h[0, k + 1] + 0.3 * rate)
    assert closing.h[1, k] == pytest.approx(base.h[1, k] + 0.3 * rate)  # the same pair


def test_the_lag_margin_in_every_shape_the_callers_use() -> None:
    """`attend` with per-row others (N,M,3) gives what `attend_all` gives for the same fleet;
    others without velocities count as at rest; no fixed obstacles (K = 0) works; a velocity
    that is not finite adds no margin and no NaN."""
    p = _params()
    pos = np.array([[0.0, 0.0, 2.0], [1.8, 0.3, 2.0], [0.5, 2.0, 2.4]])
    vel = np.array([[1.0, 0.2, 0.0], [-1.0, 0.0, 0.1], [0.0, -0.8, 0.0]])
    for shapes in ([column((0.9, -1.2), 0.2)], []):
        sense = Barriers(ObstacleSet(shapes), p.security_m, p.semi_axes_m, p.agent_security,
                         p.sensing_range_m, lag_s=0.3)
        k = sense.obstacles.k
        full = sense.attend_all(pos, vel)
        idx = np.array([[j for j in range(3) if j != i] for i in range(3)])
        rows = sense.attend(pos, pos[idx], np.ones((3, 2), bool), k + idx, k + np.arange(3),
                            vel, vel[idx])
        for i in range(3):
            np.testing.assert_allclose(rows.h[i, :k], full.h[i, :k])
            np.testing.assert_allclose(rows.h[i, k:], full.h[i, k + idx[i]])
        at_rest = sense.attend(pos, pos[idx], np.ones((3, 2), bool), k + idx, k + np.arange(3),
                               vel, np.zeros((3, 2, 3)))
        no_vel = sense.attend(pos, pos[idx], np.ones((3, 2), bool), k + idx, k + np.arange(3),
                              vel)
        np.testing.assert_array_equal(no_vel.h, at_rest.h)
        bad = vel.copy()
        bad[0] = [np.nan, np.inf, 0.0]
        got = sense.attend_all(pos, bad)
        plain = sense.attend_all(pos)
        assert not np.isnan(got.h).any()
        np.testing.assert_array_equal(np.isinf(got.h), np.isinf(plain.h))
        np.testing.assert_array_equal(got.h[0, :k], plain.h[0, :k])


def test_gcs_check_names_the_slots_the_config_s_own_start_puts_inside_r() -> None:
    """The law keeps the consensus point of the starts; a slot there within an obstacle's
    security distance is one the barrier holds its agent off (the seed's own Section 4.2
    start has agent 2's slot 0.40 m from o2's surface). With the barriers `gcs check` says
    which; a smaller R that clears them, or the seed's scheme, says nothing."""
    from agents.checks import feasibility_report

    data = yaml.safe_load((CONFIGS / "paper_predefined_live.yaml").read_text())

    def notes(**control) -> list[str]:
        d = {**data, "control": {**data["control"], **control}}
        return [n for n in feasibility_report(parse(d)) if "slots lie inside R" in n]

    (said,) = notes(avoidance="barrier", clear_slots=False)
    for agent, gap in ((2, "0.40"), (6, "0.98"), (7, "0.98")):
        assert f"agent {agent} {gap} m from o2" in said, said
    assert "agent 1 " not in said and "agent 5 " not in said
    assert notes(avoidance="barrier", security_distance_m=0.3, clear_slots=False) == []
    assert notes(avoidance="seed") == []
    assert notes() == []  # as shipped: the barriers, and clear_slots moves the point off o2
