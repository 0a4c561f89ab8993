"""The tracking law (`law: tracking`, agents/control/tracking.py and plan.py): the model inverse
flies PX4's response exactly, the command starts at zero and is continuous, the limits' t_f,
the planned detours and the consensus point moved off the columns, and the seed's scenario on
PX4's response (`gcs sim`) formed at t_f = 4 s."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import yaml
from conftest import CONFIGS, ROOT

from agents.assemble import obstacle_shapes, tracking_reference
from agents.checks import tracking_min_tf
from agents.config import ConfigError, load, parse
from agents.control.limits import VelocityLimits
from agents.control.obstacles import column
from agents.control.plan import clear_point, plan_detours, planned_clearance
from agents.control.tracking import Response, TrackingLaw, agreed_point
from agents.control.tracking_limits import shortest_tf
from gcs.metrics import formation_error
from gcs.sim import simulate
from sitl_mock.dynamics import make_dynamics

CONFIG = CONFIGS / "paper_tracking_live.yaml"


def _fly(law: TrackingLaw, model: str, q0, c, dt: float, every: int, t_end: float,
         b=None):
    """Fly `law` on the mock's own model of `model`, the command held for `every` steps of
    dt: (times, true positions, references, commands)."""
    q0, c = np.atleast_2d(q0).astype(float), np.atleast_2d(c).astype(float)
    b = np.zeros_like(q0) if b is None else np.atleast_2d(b)
    m = make_dynamics(model, **({"dead_time_s": 0.0, "max_accel_m_s2": None}
                                if model == "first-order" else {}))
    veh = m.init(q0)
    ts, qs, rs, us = [], [], [], []
    u = np.zeros_like(q0)
    for k in range(round(t_end / dt)):
        t = k * dt
        if k % every == 0:
            u = law.velocity(veh.pos_enu_m, q0, c, b, np.zeros(len(q0)), t)
        ts.append(t)
        qs.append(veh.pos_enu_m)
        rs.append(law.reference(q0, c, b, 0.0, np.array([t]))[0])
        us.append(u)
        veh = m.step(veh, u, dt)
    return np.array(ts), np.array(qs), np.array(rs), np.array(us)


@pytest.mark.parametrize("model", ["px4", "first-order", "ideal"])
def test_the_feedforward_alone_flies_the_assumed_model_along_its_reference(model) -> None:
    """The inverse of the vehicle model along r (no feedback): the mock's own model of the
    vehicle (`sitl_mock.dynamics`, what the agents never import; its first-order model
    without its dead time, which the law's first-order response does not have) follows r
    within a few mm all the way and is at the slot at t_f to 0.1 mm, with the command
    exactly 0 at t = 0."""
    law = TrackingLaw(Response(model=model), 4.0, 0.0, 0.0)
    t, q, r, u = _fly(law, model, [[0.0, 0.0, 2.0]], [[5.0, -3.0, 4.0]], 0.002, 1, 9.0)
    assert np.all(u[0] == 0.0)
    err = np.linalg.norm(q - r, axis=2)[:, 0]
    assert err.max() < 0.005, err.max()
    at_tf = np.searchsorted(t, 4.0)
    assert np.linalg.norm(q[at_tf, 0] - [5.0, -3.0, 4.0]) < 1e-4
    assert np.abs(q[-1, 0] - [5.0, -3.0, 4.0]).max() < 1e-4  # and it stays (PX4's integrator
    # unwound by the command's tail)


def test_a_control_period_of_25_hz_with_feedback_tracks_to_a_millimetre() -> None:
    """At the live rate (25 Hz, the command held over the period) the feedforward is read half
    a period ahead; with k_p = 1 two agents on PX4's response stay within 1 mm of their
    references, and the command's largest change per period shrinks with the period: a
    continuous command."""
    q0, c = [[0.0, 0.0, 2.0], [1.0, 1.0, 1.0]], [[5.0, -3.0, 4.0], [1.5, 1.5, 1.5]]
    jumps = []
    for rate in (25.0, 50.0):
        law = TrackingLaw(Response(), 4.0, 1.0, 0.5 / rate)
        _, q, r, u = _fly(law, "px4", q0, c, 0.005, round(1 / (rate * 0.005)), 8.0)
        assert np.linalg.norm(q - r, axis=2).max() < 0.001
        jumps.append(np.abs(np.diff(u, axis=0)).max())
    assert jumps[1] < 0.6 * jumps[0], jumps


def test_the_shortest_tf_is_what_the_limits_allow() -> None:
    """For the ideal integrator the septic step's peak speed is 35/16 |D| / t_f, so with 80 %
    of a 3 m/s limit for the feedforward t_f ≥ 2.1875·|D|/2.4; PX4's response asks for more
    (its velocity loop lags and drags); a longer t_f fits, a shorter one does not."""
    lim = VelocityLimits(max_horizontal_m_s=3.0)
    d = np.array([[4.0, -3.0, 0.0]])
    tf, who = shortest_tf(Response(model="ideal"), d, lim)
    assert tf == pytest.approx(2.1875 * 5.0 / 2.4, rel=0.012) and who == 0
    tf_px4, _ = shortest_tf(Response(), d, lim)
    assert tf_px4 > 1.2 * tf


def test_gcs_check_names_the_shortest_tf_and_refuses_a_shorter_one(tmp_path) -> None:
    data = yaml.safe_load(CONFIG.read_text())
    tf, who = tracking_min_tf(parse(data))
    assert 3.0 < tf < 4.0 and who == 3  # agent 3 has the furthest to go
    data["control"]["tracking"]["tf_s"] = round(tf - 0.3, 2)
    short = tmp_path / "short.yaml"
    short.write_text(yaml.safe_dump(data))
    for path, code in ((CONFIG, 0), (short, 2)):
        p = subprocess.run([sys.executable, "-m", "gcs.cli", "check", str(path)],
                           capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert p.returncode == code, p.stdout + p.stderr
        said = " ".join((p.stdout + p.stderr).split())  # rich wraps lines
        assert f"shortest t_f from these starts: {tf:.2f} s (agent 3" in said, said
        if code == 0:  # and how far a stalled host's vehicles would fly unsteered
            assert "runtime.freeze_safe_s: the references reach 3.0 m/s" in said, said
    assert "refused" in said and f"use tf_s ≥ {tf:.2f}" in said, said


def test_the_agreed_point_is_the_same_in_any_order() -> None:
    rng = np.random.default_rng(3)
    qv = rng.normal(size=(40, 3)) * 1e3
    c = agreed_point(qv)
    assert np.array_equal(c, agreed_point(qv[rng.permutation(40)]))
    assert np.allclose(c, qv.mean(axis=0), atol=1e-9)


def test_detours_part_two_agents_that_would_meet_head_on_and_leave_clear_paths_straight() -> None:
    axes, level = (0.5, 0.5, 1.0), np.sqrt(2.0) + 0.25
    q0 = np.array([[0.0, 0.0, 2.0], [6.0, 0.0, 2.0]])
    slots = q0[::-1].copy()  # a swap: straight, they meet in the middle
    b = plan_detours(q0, slots, axes, level, [], 0.7, 0.5)
    pair, _ = planned_clearance(q0, slots, b, axes, [])
    assert pair >= level - 0.01, pair
    straight, _ = planned_clearance(q0, slots, np.zeros_like(b), axes, [])
    assert straight < 0.01
    apart = np.array([[0.0, 0.0, 2.0], [0.0, 6.0, 2.0]])
    b_apart = plan_detours(apart, apart + np.array([4.0, 0.0, 0.0]), axes, level, [], 0.7, 0.5)
    assert np.array_equal(b_apart, np.zeros((2, 1, 3)))  # one window


def test_detours_go_round_a_column_in_the_way() -> None:
    col = [column((3.0, 0.0), 0.2)]
    q0 = np.array([[0.0, 0.0, 2.0]])
    slots = np.array([[6.0, 0.0, 2.0]])
    b = plan_detours(q0, slots, (0.5, 0.5, 1.0), 1.66, col, 0.7, 0.5)
    _, clear = planned_clearance(q0, slots, b, (0.5, 0.5, 1.0), col)
    assert clear >= 0.69, clear
    assert planned_clearance(q0, slots, 0 * b, (0.5, 0.5, 1.0), col)[1] < 0.0


def test_the_consensus_point_moves_off_a_column_only_when_a_slot_is_inside_it() -> None:
    col = [column((3.0, 0.0), 0.2)]
    offsets = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    c = np.array([10.0, 10.0, 2.0])
    assert np.array_equal(clear_point(c, offsets, col, 0.7), c)
    c_in = np.array([3.5, 0.1, 2.0])  # agent 1's slot (c − v) at 2.5, 0.1: 0.3 m off the surface
    moved = clear_point(c_in, offsets, col, 0.7)
    slots = moved[None] - offsets
    assert min(s.nearest(slots).signed.min() for s in col) >= 0.69
    assert np.linalg.norm(moved - c_in) < 0.5


def test_a_static_agent_is_refused_with_the_tracking_law() -> None:
    data = yaml.safe_load(CONFIG.read_text())
    data["agents"][0]["static"] = True
    with pytest.raises(ConfigError, match="law tracking has no static agents"):
        parse(data)


def test_the_seeds_scenario_forms_at_tf_on_px4s_response() -> None:
    """The bar of issue 14 offline: the seed's 7 agents and 5 columns, PX4's response, t_f = 4 s
    (configs/paper_tracking_live.yaml, without its guard against a stalled host): the formation
    within 0.10 m at t_f + 0.5 s and 0.05 m from t_f + 2 s on, no contact, no avoidance needed
    on the planned references; the command starts at 0. Against it, the seed's own law (32) at
    the same t_f and its best stable gain on this response (k_f = 1) is still far off at t_f +
    0.5 s."""
    data = yaml.safe_load(CONFIG.read_text())
    data["runtime"]["freeze_safe_s"] = 0.0  # the law as designed (the config guards stalls)
    cfg = parse(data)
    r = simulate(cfg)
    err = formation_error(r.q_v)
    tf = cfg.control.tf_s
    assert err[np.searchsorted(r.t, tf + 0.5)] <= 0.10
    assert err[r.t >= tf + 2.0].max() <= 0.05
    assert np.all(r.u[0] == 0.0)
    assert not r.acting.any()
    radii = 0.25
    n = r.q.shape[1]
    gaps = np.linalg.norm(r.q[:, :, None] - r.q[:, None], axis=3) + np.eye(n) * 1e9
    assert gaps.min() > 2 * radii
    to_col = min(s.nearest(r.q.reshape(-1, 3)).signed.min() for s in obstacle_shapes(cfg))
    assert to_col > radii
    data = cfg.model_dump(by_alias=True)
    data["control"]["law"] = "predefined"
    data["control"]["predefined"] = {"k_f": 1.0, "tf_s": tf}
    seed = simulate(parse(data))
    assert formation_error(seed.q_v)[np.searchsorted(seed.t, tf + 0.5)] > 0.5


def test_commands_safe_to_freeze_with_keep_a_straight_flight_clear() -> None:
    """`runtime.freeze_safe_s` (agents/control/freeze.py): a command that flown straight for T
    would reach a column, or another agent (each taking half), loses the excess of its closing
    speed; what is left flown for T stays clear; a command along or away is left as it is, and
    the cut is continuous (a nearby state gives a nearby command)."""
    from agents.control.freeze import freeze_safe
    from agents.control.obstacles import ObstacleSet

    obs = ObstacleSet([column((3.0, 0.0), 0.2)])
    pos = np.array([[0.0, 0.3, 2.0], [0.0, 5.0, 2.0]])
    u = np.array([[4.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # row 0 almost straight at the column
    got = freeze_safe(u, pos, 1.0, np.full(2, 0.25), obs)
    assert np.array_equal(got[1], u[1])
    assert np.linalg.norm(got[0]) <= np.linalg.norm(u[0])
    t = np.linspace(0.0, 1.0, 401)[:, None]
    path = pos[0] + t * got[0]
    assert obs.query(path)[0].min() >= 0.3 - 1e-9
    nudged = freeze_safe(u, pos + np.array([[1e-4, 0.0, 0.0], [0.0, 0.0, 0.0]]), 1.0,
                         np.full(2, 0.25), obs)
    assert np.abs(nudged - got).max() < 1e-2
    # two agents closing head-on: each keeps to half of the gap over T
    pos2 = np.array([[0.0, 0.0, 2.0], [2.0, 0.0, 2.0]])
    u2 = np.array([[2.0, 0.0, 0.0], [-2.0, 0.0, 0.0]])
    got2 = freeze_safe(u2, pos2, 1.0, np.full(2, 0.25), None, pos2[::-1][:, None, :], 0.25)
    gap = np.linalg.norm((pos2[0] + t * got2[0]) - (pos2[1] + t * got2[1]), axis=1)
    assert gap.min() >= 0.55 - 1e-9 and np.all(np.abs(got2) <= np.abs(u2))


def test_another_process_computes_the_same_plan_to_the_bit() -> None:
    """What the agreement rests on: another interpreter (as another agent host would) computes
    the same consensus point and detours from the same table, to the bit."""
    cfg = load(CONFIG)
    qv = cfg.starts_enu_m() + cfg.offsets_enu_m()
    c1, b1 = tracking_reference(cfg, qv)
    assert np.abs(b1).max() > 0.1  # the seed's straight references do conflict
    code = ("import sys, numpy as np; from agents.config import load; "
            "from agents.assemble import tracking_reference; "
            f"cfg = load({str(CONFIG)!r}); qv = cfg.starts_enu_m() + cfg.offsets_enu_m(); "
            "c, b = tracking_reference(cfg, qv); "
            "sys.stdout.write(np.concatenate([c, b.ravel()]).tobytes().hex())")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert bytes.fromhex(p.stdout) == np.concatenate([c1, b1.ravel()]).tobytes()


def test_the_response_defaults_are_px4s_fitted_model() -> None:
    """Three places hold PX4's fitted numbers (the schema, the law's Response, the mock's
    model): they agree."""
    from agents.config import ResponseConfig
    from sitl_mock.px4model import Px4VelocityModel

    cfg, law, mock = ResponseConfig(), Response(), Px4VelocityModel()
    for k in ("kp_xy_1_s", "ki_xy_1_s2", "kd_xy", "tau_accel_s", "drag_1_s", "tau_z_s",
              "dead_time_z_s"):
        assert getattr(cfg, k) == getattr(law, k) == getattr(mock, k), k
