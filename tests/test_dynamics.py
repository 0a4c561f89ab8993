"""Unit tests of sitl_mock.dynamics: the contract every model keeps, and each model's behaviour.

The px4 model is held to real PX4 SITL recordings (tests/data/reference, or $FLEET_REFERENCE_DIR).
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest
from _reference import reference_dir
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from numpy.typing import NDArray

from sitl_mock import dynamics
from sitl_mock.dynamics import (
    MODELS,
    FirstOrderVelocity,
    IdealIntegrator,
    Px4VelocityModel,
    VehicleState,
    make_dynamics,
    simulate,
)

ALL = sorted(MODELS)
REF_FILES = ("px4-sih-velocity-steps.csv", "px4-sih-velocity-steps-run-b.csv")


def _run(model, state: VehicleState, cmds: NDArray, dt_s: float) -> VehicleState:
    for c in cmds:
        state = model.step(state, c, dt_s)
    return state


def _all_arrays(state: VehicleState) -> list[NDArray]:
    return [state.pos_enu_m, state.vel_enu_m_s, *state.internal.values()]


# --- the contract, for every model ---------------------------------------------------------

def test_dynamics_imports_no_io_module() -> None:
    pure = {"sitl_mock.dynamics", "sitl_mock.motion", "sitl_mock.px4model"}
    for name in pure:
        tree = ast.parse((Path(dynamics.__file__).parent / f"{name.split('.')[1]}.py")
                         .read_text())
        roots = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                 for a in n.names}
        mods = {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        roots |= {m.split(".")[0] for m in mods if not m.startswith("sitl_mock")}
        assert {m for m in mods if m.startswith("sitl_mock")} <= pure, (name, mods)
        assert roots <= {"__future__", "dataclasses", "itertools", "math", "typing", "numpy",
                         "scipy"}, (name, roots)


def test_registry() -> None:
    assert MODELS == {"ideal": IdealIntegrator, "first-order": FirstOrderVelocity,
                      "px4": Px4VelocityModel}
    for name in ALL:
        assert make_dynamics(name).name == name
    assert make_dynamics("px4", xy_vel_max_m_s=5.0).xy_vel_max_m_s == 5.0
    with pytest.raises(ValueError, match="first-order, ideal, px4"):
        make_dynamics("quadrotor")


@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize("n", [0, 1, 7])
def test_shapes(name: str, n: int) -> None:
    model = make_dynamics(name)
    state = model.init(np.ones((n, 3)))
    assert np.array_equal(state.vel_enu_m_s, np.zeros((n, 3)))
    for dt in (0.02, 1e-4, 0.05):
        state = model.step(state, np.ones((n, 3)), dt)
        assert state.pos_enu_m.shape == state.vel_enu_m_s.shape == (n, 3)
        assert all(a.shape[0] == n for a in state.internal.values())
    with pytest.raises(ValueError):
        model.step(state, np.ones((n + 1, 3)), 0.02)
    with pytest.raises(ValueError):
        model.step(state, np.ones((n, 3)), 0.0)
    with pytest.raises(ValueError):
        model.init(np.ones((n, 2)))


@pytest.mark.parametrize("name", ALL)
def test_immutability(name: str) -> None:
    model = make_dynamics(name)
    pos, vel = np.array([[1.0, 2.0, 3.0]]), np.array([[0.5, 0.0, -0.5]])
    state = model.init(pos, vel)
    pos[0, 0] = vel[0, 0] = 99.0  # the caller's arrays are copied, not kept
    assert state.pos_enu_m[0, 0] == 1.0 and state.vel_enu_m_s[0, 0] == 0.5
    state = model.step(state, np.array([[1.0, -1.0, 1.0]]), 0.02)
    before = {k: a.copy() for k, a in zip(["p", "v", *state.internal], _all_arrays(state),
                                          strict=True)}
    new = model.step(state, np.array([[3.0, 1.0, -1.0]]), 0.02)
    assert new is not state
    after = dict(zip(["p", "v", *state.internal], _all_arrays(state), strict=True))
    assert all(np.array_equal(before[k], after[k]) for k in before)
    with pytest.raises(dataclasses.FrozenInstanceError):
        new.pos_enu_m = np.zeros((1, 3))  # type: ignore[misc]
    for a in _all_arrays(new):
        with pytest.raises(ValueError):
            a[...] = 0.0


@pytest.mark.parametrize("name", ALL)
def test_vectorisation_is_exact(name: str) -> None:
    """Vehicle i of a fleet of 50 moves exactly (bit for bit) as when it flies alone."""
    rng = np.random.default_rng(7)
    model = make_dynamics(name)
    pos0, vel0 = rng.uniform(-5, 5, (50, 3)), rng.uniform(-2, 2, (50, 3))
    cmds = rng.uniform(-8, 8, (40, 50, 3))  # large enough to hit every limit
    dts = rng.uniform(1e-4, 0.05, 40)
    fleet = model.init(pos0, vel0)
    for c, dt in zip(cmds, dts, strict=True):
        fleet = model.step(fleet, c, float(dt))
    for i in (0, 17, 49):
        one = model.init(pos0[i:i + 1], vel0[i:i + 1])
        for c, dt in zip(cmds, dts, strict=True):
            one = model.step(one, c[i:i + 1], float(dt))
        np.testing.assert_array_equal(one.pos_enu_m[0], fleet.pos_enu_m[i])
        np.testing.assert_array_equal(one.vel_enu_m_s[0], fleet.vel_enu_m_s[i])


_cmd_component = st.one_of(st.floats(-30.0, 30.0), st.sampled_from([np.nan, np.inf, -np.inf]))


@pytest.mark.parametrize("name", ALL)
@settings(max_examples=40, deadline=None)
@given(cmds=arrays(np.float64, (6, 3, 3), elements=_cmd_component),
       dt_s=st.floats(1e-4, 0.05))
def test_non_finite_commands_never_give_non_finite_state(name: str, cmds: NDArray,
                                                         dt_s: float) -> None:
    """A NaN/inf component counts as 0 for that vehicle and axis; the state stays finite."""
    model = make_dynamics(name)
    state = zeroed = model.init(np.zeros((3, 3)))
    for c in cmds:
        state = model.step(state, c, dt_s)
        zeroed = model.step(zeroed, np.where(np.isfinite(c), c, 0.0), dt_s)
        assert all(np.isfinite(a).all() for a in _all_arrays(state))
    np.testing.assert_array_equal(state.pos_enu_m, zeroed.pos_enu_m)
    np.testing.assert_array_equal(state.vel_enu_m_s, zeroed.vel_enu_m_s)


@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize(("amplitude_m_s", "tol"), [(0.5, 1e-9), (8.0, 1e-3)])
def test_dt_independence(name: str, amplitude_m_s: float, tol: float) -> None:
    """One step of 0.02 s equals twenty of 0.001 s with the same held command.

    Tolerances: the delay lines are exact for any dt (sub-steps split where the delayed command
    changes), the first-order updates are exact exponentials and the px4 horizontal loop is RK4
    at <= 2 ms (local error ~ (h/0.2 s)^5 ~ 1e-11), so in the linear regime (commands within
    0.5 m/s per axis: no limit reached) the two agree to rounding: 1e-9. With 8 m/s commands
    the acceleration limits switch on and off, and a switch is resolved only to the sub-step
    it falls in (<= 2 ms of integrating a few m/s of error), so the agreement after 2 s is
    ~1e-4: tolerance 1e-3 m/s and m.
    """
    rng = np.random.default_rng(3)
    model = make_dynamics(name)
    cmds = rng.uniform(-amplitude_m_s, amplitude_m_s, (100, 4, 3))
    coarse = fine = model.init(np.zeros((4, 3)))
    for c in cmds:
        coarse = model.step(coarse, c, 0.02)
        fine = _run(model, fine, [c] * 20, 0.001)
        np.testing.assert_allclose(coarse.vel_enu_m_s, fine.vel_enu_m_s, rtol=0, atol=tol)
        np.testing.assert_allclose(coarse.pos_enu_m, fine.pos_enu_m, rtol=0, atol=tol)


# --- ideal -----------------------------------------------------------------------------------

def test_ideal_integrates_exactly() -> None:
    model = IdealIntegrator()
    state = model.init(np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]))
    state = model.step(state, np.array([[1.0, -2.0, 0.5], [100.0, 0.0, -100.0]]), 0.25)
    np.testing.assert_array_equal(state.pos_enu_m, [[1.25, 1.5, 3.125], [25.0, 0.0, -25.0]])
    np.testing.assert_array_equal(state.vel_enu_m_s, [[1.0, -2.0, 0.5], [100.0, 0.0, -100.0]])


# --- first order -----------------------------------------------------------------------------

@pytest.mark.parametrize("dt_s", [0.01, 0.0035, 0.35 / 17])
def test_first_order_step_response(dt_s: float) -> None:
    """Nothing before the dead time, 63.2 % at dead_time + tau, for any dt (exact solution)."""
    model = FirstOrderVelocity()  # 1 m/s / 0.3 s = 3.3 m/s^2 < 5: the limit stays out of it
    state = model.init(np.zeros((1, 3)))
    t, cmd = 0.0, np.array([[0.0, 1.0, 0.0]])
    while t < model.dead_time_s - 1e-9:
        state = model.step(state, cmd, min(dt_s, model.dead_time_s - t))
        t += min(dt_s, model.dead_time_s - t)
    assert np.array_equal(state.vel_enu_m_s, np.zeros((1, 3)))
    n = round(model.tau_s / dt_s)
    state = _run(model, state, [cmd] * n, model.tau_s / n)
    assert state.vel_enu_m_s[0, 1] == pytest.approx(1.0 - np.exp(-1.0), abs=1e-9)


def test_first_order_accel_and_speed_limits() -> None:
    model = FirstOrderVelocity(max_speed_m_s=6.0)
    state = model.init(np.zeros((2, 3)))
    cmd = np.array([[10.0, 10.0, 0.0], [0.0, 0.0, -10.0]])
    dt, peak = 0.01, np.zeros(2)
    for _ in range(400):
        new = model.step(state, cmd, dt)
        acc = (new.vel_enu_m_s - state.vel_enu_m_s) / dt
        a_xy, a_z = np.hypot(acc[:, 0], acc[:, 1]), np.abs(acc[:, 2])
        assert (a_xy <= 5.0 + 1e-9).all() and (a_z <= 5.0 + 1e-9).all()
        peak = np.maximum(peak, [a_xy[0], a_z[1]])
        state = new
    np.testing.assert_allclose(peak, 5.0, atol=1e-9)  # the limit is reached, not just obeyed
    # 6 m/s at 5 m/s^2 takes 1.2 s, then 2.8 s = 9 tau of exponential approach: within 1e-4.
    np.testing.assert_allclose(np.linalg.norm(state.vel_enu_m_s, axis=1), 6.0, atol=1e-4)


# --- px4, against real PX4 SITL --------------------------------------------------------------

def _reference_dir() -> Path | None:
    return reference_dir(REF_FILES)


def _offboard_segment(path: Path) -> tuple[NDArray, NDArray, NDArray]:
    """t_s (T,), cmd and measured vel (T, 3) m/s ENU, from hold0 up to (not incl.) land."""
    d = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8")
    i0 = int(np.flatnonzero(d["phase"] == "hold0")[0])
    i1 = int(np.flatnonzero(d["phase"] == "land")[0])
    d = d[i0:i1]
    cmd = np.column_stack([d["cmd_ve"], d["cmd_vn"], -d["cmd_vd"]]).astype(np.float64)
    vel = np.column_stack([d["ve"], d["vn"], -d["vd"]]).astype(np.float64)
    return d["t_s"].astype(np.float64), cmd, vel


@pytest.mark.parametrize("file", REF_FILES)
def test_px4_model_matches_real_px4(file: str) -> None:
    """Replay PX4 SITL's commands from its measured start; RMS per axis <= 0.10 m/s.

    At the time of writing: north 0.060 / 0.058, east 0.095 / 0.092 (the estimator's own drift:
    run B's east axis, never commanded, measures 0.094 RMS about zero), up 0.068 / 0.035.
    """
    ref = _reference_dir()
    if ref is None:
        pytest.skip(f"PX4 reference CSVs {REF_FILES} not found in tests/data/reference "
                    "or $FLEET_REFERENCE_DIR")
    t, cmd, vel = _offboard_segment(ref / file)
    model = Px4VelocityModel()
    _, sim = simulate(model, model.init(np.zeros((1, 3)), vel[:1]), cmd[:-1, None, :],
                      np.diff(t))
    rms = np.sqrt(np.mean((sim[:, 0] - vel) ** 2, axis=0))
    assert (rms <= 0.10).all(), dict(zip(("east", "north", "up"), rms.round(4), strict=True))


def test_px4_command_limits_are_asymmetric() -> None:
    model = Px4VelocityModel()
    state = model.init(np.zeros((3, 3)))
    asked = np.array([[0.0, 20.0, 10.0], [20.0, 20.0, -10.0], [1.0, 0.0, np.inf]])
    given_ = np.array([[0.0, 12.0, 3.0], [12 / np.sqrt(2), 12 / np.sqrt(2), -1.5], [1.0, 0, 0]])
    a, b = model.step(state, asked, 0.02), model.step(state, given_, 0.02)
    np.testing.assert_allclose(a.pos_enu_m, b.pos_enu_m, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.vel_enu_m_s, b.vel_enu_m_s, rtol=0, atol=1e-15)
    a = _run(model, state, [asked] * 150, 0.02)  # 3 s = 15 vertical time constants
    np.testing.assert_allclose(a.vel_enu_m_s[:2, 2], [3.0, -1.5], atol=1e-4)


def test_px4_north_step_fast_rise_then_slow_creep() -> None:
    """docs/px4-response.md: ~10 % at 0.26 s, ~80 % within ~1.5 s, then a creep towards 100 %
    over ~8 s.

    Real PX4 measured, 1 m/s north (run B; run A's 1 and 5 m/s and its 2 m/s east step give
    0.72-0.74 at 1.5 s and 0.81-0.84 at 4 s): 0.06 at 0.26 s, 0.79 at 1.5 s, 0.89 at 4 s, 1.00
    at 8 s. The model: 0.15, 0.72, 0.81, 0.90 (it creeps slower than run B, as fast as run A).
    """
    model = Px4VelocityModel()
    dt = 0.01
    state = model.init(np.zeros((1, 3)))
    _, vel = simulate(model, state, np.tile([[0.0, 1.0, 0.0]], (1200, 1, 1)), np.full(1200, dt))
    vn = vel[:, 0, 1]
    t = np.arange(vn.size) * dt
    assert 0.1 <= t[np.argmax(vn >= 0.1)] <= 0.35
    assert 0.65 <= vn[150] <= 0.85  # 1.5 s
    assert 0.85 <= vn[800] < 1.0  # 8 s
    assert (np.diff(vn[150:]) > 0).all() and vn.max() < 1.0  # a creep, no overshoot
    np.testing.assert_array_equal(vel[:, 0, [0, 2]], 0.0)


def test_px4_exact_horizontal_equals_fine_rk4_and_hands_saturation_to_rk4() -> None:
    """The mock's `horizontal="exact"` (one matrix product per 10 ms tick) against the
    simulator's 2 ms RK4: equal to 1e-9 while the tilt limit is far; where it may act, the step
    is RK4's own (the same numbers as a one-step RK4 model)."""
    rng = np.random.default_rng(3)
    fine, exact = Px4VelocityModel(), Px4VelocityModel(max_substep_s=0.01, horizontal="exact")
    coarse = Px4VelocityModel(max_substep_s=0.01)
    p0 = rng.uniform(-5, 5, (5, 3))
    a, b = fine.init(p0), exact.init(p0)
    for cmd in np.repeat(rng.uniform(-2, 2, (30, 5, 3)), 20, axis=0):  # 0.2 s holds
        a, b = fine.step(a, cmd, 0.01), exact.step(b, cmd, 0.01)
    np.testing.assert_allclose(b.pos_enu_m, a.pos_enu_m, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.vel_enu_m_s, a.vel_enu_m_s, rtol=0, atol=1e-9)
    for k in ("accel_xy_m_s2", "vel_err_int_xy_m", "cmd_z_hist", "cmd_z_age_s"):
        np.testing.assert_allclose(b.internal[k], a.internal[k], rtol=0, atol=1e-9)
    c = VehicleState(b.pos_enu_m, b.vel_enu_m_s, dict(b.internal))
    hard = np.tile([[12.0, -12.0, 0.0]], (5, 1))  # 1.8 * 17 m/s^2 >> g tan 45
    b2, c2 = exact.step(b, hard, 0.01), coarse.step(c, hard, 0.01)
    np.testing.assert_array_equal(b2.pos_enu_m, c2.pos_enu_m)
    np.testing.assert_array_equal(b2.vel_enu_m_s, c2.vel_enu_m_s)


def test_mock_matrix_exponential_equals_scipy() -> None:
    """The mock's own exp(m) (so that it never imports scipy.linalg) against scipy's, on the
    PX4 model's step matrices and on random ones of any norm."""
    from scipy.linalg import expm

    from sitl_mock.motion import _expm

    a, b, _ = Px4VelocityModel()._linear()
    m = np.zeros((5, 5))
    m[:4, :4], m[:4, 4] = a, b
    for h in (1e-3, 0.01, 0.02, 0.1, 1.0, 10.0):
        np.testing.assert_allclose(_expm(m * h), expm(m * h), rtol=1e-12, atol=1e-13)
    rng = np.random.default_rng(5)
    for scale in (0.0, 0.1, 1.0, 5.0, 20.0):
        x = rng.normal(size=(5, 5)) * scale
        want = expm(x)
        np.testing.assert_allclose(_expm(x), want, rtol=0, atol=1e-12 * np.abs(want).max())
