"""Identifying a vehicle's response at take-off (`vehicles.response.identify`,
agents/identify.py): the fit recovers the response of a vehicle it has never seen (the
mock's own model, which the agents never import), with noise too; it keeps the config's
response, saying why, where the data do not hold up; the manoeuvre fits between the starts;
agents with different responses batched in one controller call fly as each would alone; the
velocity readings are unbiased; the mock flies another airframe on request."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from agents.config import ConfigError, parse
from agents.control.tracking import Response, TrackingLaw
from agents.identify import Excitation, Recorder, excursion_allowed, fit_response
from agents.links.pymavlink_link import _cm_s
from sitl_mock.dynamics import make_dynamics

HEAVY = {"tau_accel_s": 0.4, "drag_1_s": 0.7, "tau_z_s": 0.3, "dead_time_z_s": 0.08}


def _manoeuvre(airframe: dict, noise_m_s: float = 0.0, seed: int = 0, model: str = "px4",
               ex: Excitation | None = None, truncate: bool = False) -> Recorder:
    """The identification manoeuvre flown on the mock's model of `airframe` (100 Hz physics),
    commanded at 25 Hz with a position hold under it, velocity read at 25 Hz (as the agent
    reads it), optionally noisy or packed in cm/s as PX4 packs it."""
    kw = {"max_substep_s": 0.01, "horizontal": "exact"} if model == "px4" else {}
    m = make_dynamics(model, **kw, **airframe)
    st = m.init(np.zeros((1, 3)))
    ex = ex or Excitation()
    rec, rng = Recorder(), np.random.default_rng(seed)
    u = np.zeros(3)
    for k in range(round((ex.duration_s + 0.3) / 0.01)):
        t = k * 0.01
        if k % 4 == 0:
            u = ex.command(t) - 1.0 * st.pos_enu_m[0]
            rec.command(t, u)
        st = m.step(st, u[None], 0.01)
        if k % 4 == 3:
            v = st.vel_enu_m_s[0] + noise_m_s * rng.standard_normal(3)
            if truncate:
                v = np.array([_cm_s(int(x * 100)) for x in v])  # int(): toward zero, as PX4
            rec.velocity(t + 0.01, v, boot_ms=round((t + 0.01) * 1000) + 5000)
    return rec


@pytest.mark.parametrize("airframe", [{}, HEAVY,
                                      {"tau_accel_s": 0.15, "drag_1_s": 1.5, "tau_z_s": 0.12,
                                       "dead_time_z_s": 0.02}])
def test_the_fit_recovers_a_response_it_was_not_given(airframe) -> None:
    """From the config's PX4 numbers as the starting guess, the fit lands on the airframe's
    own: to 0.5 % from exact readings (the fit's model is the vehicle's, stepped the same way),
    and within 4 % (the lags) and 6 % (the drag), the dead time within 5 ms, through the cm/s
    packing of the velocity readings (steps of 1 cm/s on a manoeuvre of about 0.1 m/s)."""
    want = {**{"tau_accel_s": 0.246, "drag_1_s": 1.054, "tau_z_s": 0.2,
               "dead_time_z_s": 0.055}, **airframe}
    exact = fit_response(_manoeuvre(airframe), Response())
    assert exact.fitted, exact.reason
    for name, x in want.items():
        assert getattr(exact.response, name) == pytest.approx(x, rel=0.005, abs=1e-3), name
    got = fit_response(_manoeuvre(airframe, truncate=True), Response())
    assert got.fitted, got.reason
    r = got.response
    assert r.tau_accel_s == pytest.approx(want["tau_accel_s"], rel=0.04)
    assert r.drag_1_s == pytest.approx(want["drag_1_s"], rel=0.06)
    assert r.tau_z_s == pytest.approx(want["tau_z_s"], rel=0.03)
    assert r.dead_time_z_s == pytest.approx(want["dead_time_z_s"], abs=0.005)
    assert (r.kp_xy_1_s, r.ki_xy_1_s2, r.kd_xy) == (1.8, 0.4, 0.2)  # PX4's gains: not fitted
    rep = got.report()
    assert rep["source"] == "identified" and rep["samples"] > 100
    assert rep["tau_accel_s"] == round(r.tau_accel_s, 4)


def test_with_noise_the_fit_is_close_and_says_how_sure_it_is() -> None:
    """White velocity noise of 3 cm/s: every parameter within 15 %, with standard errors
    that cover the truth within three of them."""
    for seed in range(3):
        got = fit_response(_manoeuvre(HEAVY, noise_m_s=0.03, seed=seed), Response())
        assert got.fitted, got.reason
        for name, want in HEAVY.items():
            x, se = getattr(got.response, name), got.std_errors[name]
            assert x == pytest.approx(want, rel=0.15, abs=0.01), (seed, name)
            assert abs(x - want) <= 3.0 * se + 0.005, (seed, name, x, se)


def test_the_first_order_family_is_fitted_by_its_lag() -> None:
    got = fit_response(_manoeuvre({"tau_s": 0.5, "dead_time_s": 0.0,
                                   "max_accel_m_s2": None}, model="first-order"),
                       Response(model="first-order"))
    assert got.fitted, got.reason
    assert got.response.tau_s == pytest.approx(0.5, rel=0.02)
    assert fit_response(Recorder(), Response(model="ideal")).fitted is False


def test_data_that_do_not_hold_up_keep_the_configs_response_and_say_why() -> None:
    base = Response()
    few = _manoeuvre({})
    few.t_vel, few.v, few.boot_ms = few.t_vel[:10], few.v[:10], few.boot_ms[:10]
    assert "velocity samples" in fit_response(few, base).reason
    still = _manoeuvre({})
    still.v = [np.zeros(3) for _ in still.v]  # a vehicle that did not move
    got = fit_response(still, base)
    assert not got.fitted and "too little motion" in got.reason and got.response == base
    garbage = _manoeuvre({})
    rng = np.random.default_rng(1)
    garbage.v = [rng.normal(0.0, 0.2, 3) for _ in garbage.v]  # readings unrelated to the commands
    got = fit_response(garbage, base)
    assert not got.fitted and got.response == base
    assert "pin it down" in got.reason or "at its bound" in got.reason
    broken = _manoeuvre({})
    broken.v[5] = np.array([np.nan, 0.0, 0.0])
    assert "non-finite" in fit_response(broken, base).reason
    assert fit_response(broken, base).report()["source"] == "config"


def test_the_vehicle_stamps_place_the_samples_on_the_agents_clock() -> None:
    """Readings taken late (a poll 0-40 ms after the vehicle's stamp): the stamps, offset by
    the smallest delay, give the measurement times back; without stamps, receipt times."""
    rec = Recorder()
    rng = np.random.default_rng(0)
    for k in range(50):
        t = 0.04 * k
        rec.velocity(100.0 + t + rng.uniform(0.0, 0.04), np.zeros(3), boot_ms=round(t * 1e3))
    times = rec.sample_times()
    expect = 100.0 + 0.04 * np.arange(50)
    assert np.abs(times - expect).max() < 0.005
    rec.boot_ms = [-1] * 50
    np.testing.assert_array_equal(rec.sample_times(), np.asarray(rec.t_vel))


def test_the_manoeuvre_leaves_room_between_the_starts_and_obstacles() -> None:
    ex = Excitation()
    a, h = ex.amplitude_m_s, ex.half_s
    assert ex.excursion_m == pytest.approx(0.25) == pytest.approx(a * h)
    assert ex.command(0.1)[:2] == pytest.approx([a / np.sqrt(2)] * 2)
    assert ex.command(h + 0.2)[:2] == pytest.approx([-a / np.sqrt(2)] * 2)
    assert not np.any(ex.command(2 * h + 0.1))  # settling
    assert ex.command(ex.leg_s + 0.1)[2] == pytest.approx(a)
    assert not np.any(ex.command(ex.duration_s + 0.01))
    start, r = np.zeros(3), 0.25
    far = excursion_allowed(start, r, np.array([[3.0, 0.0, 0.0]]), np.array([0.25]), 5.0, ex)
    assert far == ex
    near = excursion_allowed(start, r, np.array([[1.0, 0.0, 0.0]]), np.array([0.25]), 5.0, ex)
    assert near.excursion_m == pytest.approx((1.0 - 0.5) / 2 - 0.05)
    assert near.excursion_m < ex.excursion_m
    by_column = excursion_allowed(start, r, np.zeros((0, 3)), np.zeros(0), 0.6, ex)
    assert by_column.excursion_m == pytest.approx((0.6 - 0.25) / 2 - 0.05)
    assert excursion_allowed(start, r, np.array([[0.55, 0.0, 0.0]]), np.array([0.25]), 5.0,
                             ex) is None


def test_readings_packed_in_cm_s_are_read_unbiased() -> None:
    true = np.random.default_rng(0).uniform(-0.3, 0.3, 20000)
    packed = np.array([_cm_s(int(x * 100)) for x in true])  # C's cast: toward zero
    assert abs(float(np.mean(packed - true))) < 2e-4
    assert abs(float(np.mean(np.abs(packed) - np.abs(true)))) < 3e-4
    naive = np.array([int(x * 100) * 0.01 for x in true])
    assert float(np.mean(np.abs(true) - np.abs(naive))) > 4e-3  # what it mends
    assert _cm_s(0) == 0.0


def test_agents_with_their_own_responses_batched_fly_as_each_alone() -> None:
    """One host's batched controller call with each row's own identified response gives each
    agent the command its own response gives it alone."""
    rs = (Response(), Response(tau_accel_s=0.4, drag_1_s=0.7), Response(tau_z_s=0.3))
    rng = np.random.default_rng(3)
    q0 = rng.uniform(-3, 3, (3, 3))
    c = np.array([0.5, 0.2, 2.0])
    b = rng.uniform(-0.3, 0.3, (3, 3))
    cs = np.repeat(c[None], 3, axis=0)
    qv = q0 + rng.normal(0, 0.05, (3, 3))
    batched = TrackingLaw(rs[0], 4.0, 1.0, 0.02, row_responses=rs)
    for t in (0.0, 0.7, 2.1, 3.9, 5.0):
        u = batched.velocity(qv, q0, cs, b, np.zeros(3), t)
        for k, r in enumerate(rs):
            alone = TrackingLaw(r, 4.0, 1.0, 0.02).velocity(qv[k:k + 1], q0[k:k + 1],
                                                             cs[k:k + 1], b[k:k + 1],
                                                             np.zeros(1), t)
            np.testing.assert_allclose(u[k], alone[0], rtol=0, atol=1e-12)
    assert not np.allclose(TrackingLaw(rs[1], 4.0, 1.0, 0.02).velocity(
        qv, q0, cs, b, np.zeros(3), 2.1), TrackingLaw(rs[0], 4.0, 1.0, 0.02).velocity(
        qv, q0, cs, b, np.zeros(3), 2.1))  # the responses do differ in what they command


def _cfg(**vehicles) -> dict:
    return {"version": 1, "fleet": {"name": "t"},
            "agents": [{"id": 1, "start_enu_m": [0, 0, 2], "offset_enu_m": [0, 0, 0]},
                       {"id": 2, "start_enu_m": [3, 0, 2], "offset_enu_m": [1, 0, 0]}],
            "graph": {"edges": [[1, 2]]},
            "control": {"law": "tracking", "tracking": {"tf_s": 8.0}},
            "vehicles": {"backend": "mock", **vehicles}}


def test_the_config_says_what_to_identify_and_what_the_mock_flies() -> None:
    from agents.assemble import response

    cfg = parse(_cfg(response={"model": "px4", "identify": True}))
    assert cfg.vehicles.response.identify and response(cfg) == Response()
    assert parse(_cfg()).vehicles.response.identify is False
    cfg = parse(_cfg(mock_airframe={"tau_accel_s": 0.4}))
    assert cfg.vehicles.mock_airframe == {"tau_accel_s": 0.4}
    for bad, says in (({"tau_acel_s": 0.4}, "unknown parameter 'tau_acel_s'"),
                      ({"tau_z_s": 0.0}, "out of range"),
                      ({"tilt_max_deg": 95.0}, "out of range")):
        with pytest.raises(ConfigError, match=says):
            parse(_cfg(mock_airframe=bad))
    with pytest.raises(ConfigError, match="identify_amplitude_m_s"):
        parse(_cfg(response={"identify": True, "identify_amplitude_m_s": 2.0}))


def test_the_mock_refuses_an_airframe_it_does_not_have() -> None:
    for arg, says in (("bogus=1", "unexpected keyword argument 'bogus'"),
                      ("tau_accel_s=-1", "must be > 0"), ("tau_accel_s=x", "want NAME=NUMBER")):
        p = subprocess.run([sys.executable, "-m", "sitl_mock", "--count", "1", "--airframe",
                            arg, "--duration", "1"], cwd=ROOT, capture_output=True, text=True,
                           timeout=60)
        assert p.returncode == 2 and says in p.stderr, (arg, p.stderr)


def test_a_response_too_slow_for_tf_is_refused_before_the_formation() -> None:
    """The check an agent makes once its response is identified: the feedforward of its own
    planned reference within the limits at the configured t_f (as `gcs check` checks the
    config's response), else the shortest t_f it allows, in the reason it faults with."""
    from types import SimpleNamespace

    from conftest import CONFIGS

    from agents.config import load
    from agents.identifying import tf_refusal

    cfg = load(CONFIGS / "paper_tracking_live.yaml")
    agent = SimpleNamespace(cfg=cfg, index=cfg.index_of(3))  # agent 3 sets t_f here
    assert tf_refusal(agent, Response(), "config's") is None
    why = tf_refusal(agent, Response(tau_accel_s=1.5, tau_z_s=1.0), "identified")
    assert why is not None and "identified response needs t_f ≥" in why
    need = float(why.split("≥ ")[1].split(" s")[0])
    assert need > cfg.control.tracking.tf_s


def test_a_hosts_batched_call_carries_each_agents_response_and_is_not_stale() -> None:
    from dataclasses import replace
    from types import SimpleNamespace

    from conftest import CONFIGS

    from agents.assemble import control_params
    from agents.config import load
    from agents.formation import _group_params

    p = control_params(load(CONFIGS / "paper_tracking_live.yaml"))
    a, b = SimpleNamespace(params=p), SimpleNamespace(params=p)
    assert _group_params([a, b]) is p  # all alike: the lead's own
    b.params = replace(p, tracking=replace(p.tracking, response=Response(tau_accel_s=0.4)))
    got = _group_params([a, b])
    assert got.tracking.row_responses == (Response(), Response(tau_accel_s=0.4))
    assert _group_params([a, b]) is got  # cached
    a.params = replace(p, tracking=replace(p.tracking, response=Response(tau_z_s=0.3)))
    again = _group_params([a, b])  # the lead changed: not the cached one
    assert again.tracking.row_responses == (Response(tau_z_s=0.3), Response(tau_accel_s=0.4))
    assert again.tracking.response == Response(tau_z_s=0.3)
