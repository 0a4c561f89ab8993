"""One control period end to end: continuity across avoidance switching, hand-over between
obstacles, non-finite inputs, saturation."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml
from conftest import CONFIGS
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents.config import parse
from agents.control.controller import ControllerState, ControlParams, control_step, latch_start
from agents.control.limits import VelocityLimits
from agents.control.tasks import Chosen
from gcs.sim import simulate


def _crossing_config(dt: float, law: str = "predefined") -> dict:
    """Three agents swapping sides past a column and through each other's ellipsoids."""
    return {
        "version": 1,
        "fleet": {"name": "crossing"},
        "agents": [
            {"id": 1, "start_enu_m": [0, 0, 2], "offset_enu_m": [-2.0, 0, 0]},
            {"id": 2, "start_enu_m": [4, 0.3, 2], "offset_enu_m": [2.0, 0, 0]},
            {"id": 3, "start_enu_m": [2, 3, 2.2], "offset_enu_m": [0, 1.5, 0]},
        ],
        "graph": {"edges": [[1, 2], [2, 3], [3, 1]]},
        "control": {"law": law, "predefined": {"k_f": 5.0, "tf_s": 4.0}, "finite": {"k": 0.8},
                    "rate_hz": 1.0 / dt, "avoidance": "seed"},
        "obstacles": [{"type": "column", "center_xy_m": [2.0, -0.4], "radius_m": 0.2}],
        "simulation": {"dt_s": dt, "duration_s": 6.0},
    }


def _max_step_jump(dt: float, law: str) -> tuple[float, int]:
    cfg = parse(_crossing_config(dt, law))
    r = simulate(cfg)
    jump = float(np.linalg.norm(np.diff(r.u, axis=0), axis=2).max())
    activations = int(np.count_nonzero((r.h[1:] > 0) & (r.h[:-1] == 0)))
    return jump, activations


@pytest.mark.parametrize("law", ["predefined", "finite"])
def test_command_is_continuous_across_activation_and_deactivation(law: str) -> None:
    """The largest change of u in one period shrinks in proportion to the period."""
    coarse, n_act = _max_step_jump(4e-3, law)
    fine, n_act_fine = _max_step_jump(1e-3, law)
    assert n_act >= 2 and n_act_fine >= 2  # the scenario really switches avoidance
    assert fine < coarse / 2.5, (coarse, fine)


def _params(**kw) -> ControlParams:
    base = dict(law="predefined", k=0.5, k_f=5.0, tf_s=4.0, lam=5.0, security_m=0.5,
                agent_security=1.0, semi_axes_m=(0.5, 0.5, 1.0), t_d_s=0.2, handover_s=0.2,
                sensing_range_m=3.0, limits=VelocityLimits(), one_sided=False, lookahead_s=0.0)
    return ControlParams(**{**base, **kw})


def _chosen(key: int, jac, e_o: float) -> Chosen:
    return Chosen(np.array([key]), np.array([e_o]), np.array([jac], dtype=float),
                  np.array([e_o / 0.5]))


def _switch_run(handover_s: float) -> np.ndarray:
    """Obstacle 0 inside the security distance for 0.3 s (h reaches 1), then obstacle 1."""
    p = _params(handover_s=handover_s)
    st_ = latch_start(ControllerState.initial(1), np.array([[3.0, 0.0, 0.0]]), np.zeros((1, 3)))
    qv, nb, w = np.zeros((1, 3)), np.array([[[3.0, 0.0, 0.0]]]), np.ones((1, 1))
    us = []
    for k in range(600):
        ch = _chosen(0, [0.0, 1.0, 0.0], -0.1) if k < 300 else _chosen(1, [-1.0, 0.0, 0.0], -0.1)
        st_, out = control_step(p, st_, k * 1e-3, qv, nb, w, ch)
        us.append(out.u[0])
    return np.array(us)


def test_hand_over_between_obstacles_is_bumpless() -> None:
    """The attended obstacle changes identity while h = 1: J jumps, u does not."""
    us = _switch_run(0.2)
    jumps = np.linalg.norm(np.diff(us, axis=0), axis=1)
    assert jumps.max() < 0.05
    # after the fade the command is the new obstacle's own: J u = −λ e_o along its J
    assert us[-1] @ np.array([-1.0, 0, 0]) == pytest.approx(5.0 * 0.1, abs=1e-6)


def test_without_hand_over_the_switch_jumps() -> None:
    """Control for the test above: handover_s = 0 (the seed as written) jumps at the switch."""
    us = _switch_run(0.0)
    jumps = np.linalg.norm(np.diff(us, axis=0), axis=1)
    assert jumps[299] > 0.3
    assert jumps[299] == jumps.max()


finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)


@given(arrays(np.float64, (3, 3), elements=finite_or_not),
       arrays(np.float64, (3, 2, 3), elements=finite_or_not),
       arrays(np.float64, (3, 3), elements=finite_or_not),
       arrays(np.float64, 3, elements=finite_or_not),
       st.floats(-1, 10))
def test_no_input_produces_a_non_finite_command(qv, nb, jac, e_o, t) -> None:
    p = _params(limits=VelocityLimits(max_speed_m_s=5.0))
    st_ = ControllerState.initial(3)
    ch = Chosen(np.array([0, 1, -1]), e_o, jac, e_o)
    with np.errstate(all="ignore"):
        st_, out = control_step(p, st_, t, qv, nb, np.ones((3, 2)), ch)
    assert np.all(np.isfinite(out.u))
    assert np.all(np.linalg.norm(out.u, axis=1) <= 5.0 + 1e-9)
    bad_rows = ~np.all(np.isfinite(qv), axis=1) | ~np.all(np.isfinite(nb), axis=(1, 2))
    assert np.all(out.u[bad_rows] == 0.0)
    assert np.all(out.invalid[bad_rows])


def test_saturation_keeps_direction_and_vertical_asymmetry() -> None:
    lim = VelocityLimits(max_speed_m_s=10.0, max_horizontal_m_s=2.0, max_up_m_s=3.0,
                         max_down_m_s=1.5, max_axis_m_s=(1.5, 5.0, 5.0))
    u = np.array([[4.0, 0.0, 0.0], [0.0, 0.0, 6.0], [0.0, 0.0, -6.0], [1.0, 1.0, 0.0],
                  [0.1, 0.0, 0.0]])
    s = lim.saturate(u)
    np.testing.assert_allclose(s, [[1.5, 0, 0], [0, 0, 3.0], [0, 0, -1.5],
                                   [1.0, 1.0, 0.0],
                                   [0.1, 0, 0]])
    cross = np.cross(s, u)
    np.testing.assert_allclose(cross, 0.0, atol=1e-12)


def test_paper_config_copy_is_untouched_by_parse() -> None:
    data = yaml.safe_load((CONFIGS / "paper_predefined.yaml").read_text())
    before = copy.deepcopy(data)
    parse(data)
    assert data == before


def test_a_switch_while_not_avoiding_leaves_the_formation_velocity_alone() -> None:
    """The attended obstacle changes identity with h = 0 (both outside the security distance):
    J does not enter the command, so nothing is faded and u is u_c exactly."""
    p = _params(handover_s=0.2)
    st_ = latch_start(ControllerState.initial(1), np.array([[3.0, 0.0, 0.0]]), np.zeros((1, 3)))
    qv, nb, w = np.zeros((1, 3)), np.array([[[3.0, 0.0, 0.0]]]), np.ones((1, 1))
    for k in range(200):
        ch = _chosen(k % 2, [0.0, 1.0, 0.0] if k % 2 else [1.0, 0.0, 0.0], 0.3)
        st_, out = control_step(p, st_, k * 1e-3, qv, nb, w, ch)
        np.testing.assert_array_equal(out.u, out.u_c)
        assert out.h[0] == 0.0


def test_an_obstacle_lost_from_sensing_mid_avoidance_is_faded_out() -> None:
    """Avoiding (h = 1), the obstacle drops out of sensing (key −1): h falls to 0 with it, and
    the command's jump back to u_c is faded out, not taken in one period."""
    p = _params(handover_s=0.2)
    st_ = latch_start(ControllerState.initial(1), np.array([[3.0, 0.0, 0.0]]), np.zeros((1, 3)))
    qv, nb, w = np.zeros((1, 3)), np.array([[[3.0, 0.0, 0.0]]]), np.ones((1, 1))
    us = []
    for k in range(600):
        ch = _chosen(0, [-1.0, 0.0, 0.0], -0.1) if k < 300 else Chosen.none(1)
        st_, out = control_step(p, st_, k * 1e-3, qv, nb, w, ch)
        us.append(out.u[0])
    jumps = np.linalg.norm(np.diff(np.array(us), axis=0), axis=1)
    assert jumps[299] < 0.05
    np.testing.assert_allclose(us[-1], out.u_c[0])


def test_h_handed_out_cannot_change_the_controllers_state() -> None:
    """out.h may be the transition's own target array once settled: it is read-only, so a
    caller cannot change the controller's state through it."""
    p = _params()
    st_ = latch_start(ControllerState.initial(1), np.array([[3.0, 0.0, 0.0]]), np.zeros((1, 3)))
    qv, nb, w = np.zeros((1, 3)), np.array([[[3.0, 0.0, 0.0]]]), np.ones((1, 1))
    for k in range(400):  # inside the security distance: h ramps to 1 and settles there
        st_, out = control_step(p, st_, k * 1e-3, qv, nb, w, _chosen(0, [1.0, 0.0, 0.0], -0.1))
    assert out.h[0] == 1.0
    with pytest.raises(ValueError):
        out.h[0] = 0.5


@pytest.mark.parametrize("t_d_s", [0.0, 0.2])
def test_the_period_avoidance_ends_still_uses_the_hierarchy(t_d_s: float) -> None:
    """The period in which the obstacle leaves the security distance reports the h of that
    instant (1 when t_d = 0, the ramp's start otherwise) and its command, as before the ramp."""
    p = _params(t_d_s=t_d_s)
    st_ = latch_start(ControllerState.initial(1), np.array([[3.0, 0.0, 0.0]]), np.zeros((1, 3)))
    qv, nb, w = np.zeros((1, 3)), np.array([[[3.0, 0.0, 0.0]]]), np.ones((1, 1))
    for k in range(400):
        st_, out = control_step(p, st_, k * 1e-3, qv, nb, w, _chosen(0, [1.0, 0.0, 0.0], -0.1))
    st_, out = control_step(p, st_, 0.4, qv, nb, w, _chosen(0, [1.0, 0.0, 0.0], 0.1))
    assert out.h[0] == 1.0
    assert not np.allclose(out.u, out.u_c)  # the avoidance still shapes this period's command
