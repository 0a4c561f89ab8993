"""`gcs.reach`: the residual of (32) at t_f, mode by mode, held to the simulator itself."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import yaml
from conftest import CONFIGS

from agents.config import load, parse
from gcs.metrics import convergence_time, formation_error
from gcs.reach import reach, reach_notes
from gcs.sim import simulate


def _ring(n: int = 15, k_f: float = 0.5, tf_s: float = 10.0, dynamics: str = "ideal") -> dict:
    """n agents on a 8 m ring (3.3 m apart: no avoidance), each to move up to 2 m; a ring
    graph, λ₂ = 2(1 − cos 2π/n) = 0.17 for n = 15: slow to agree."""
    d = yaml.safe_load((CONFIGS / "triangle_live.yaml").read_text())
    rng = np.random.default_rng(4)
    ang = 2 * np.pi * np.arange(n) / n
    starts = np.stack([8 * np.cos(ang), 8 * np.sin(ang), np.full(n, 3.0)], axis=1)
    delta = rng.uniform(-1.2, 1.2, (n, 3)) * [1, 1, 0.5]
    d["agents"] = [{"id": i + 1, "start_enu_m": starts[i].round(3).tolist(),
                    "offset_enu_m": (delta[i] - starts[i]).round(3).tolist()} for i in range(n)]
    d["graph"] = {"edges": [[i + 1, (i + 1) % n + 1] for i in range(n)]}
    d["control"]["predefined"] = {"k_f": k_f, "tf_s": tf_s}
    d["simulation"].update(dynamics=dynamics, duration_s=3 * tf_s)
    d["runtime"]["geofence"] = {"min_enu_m": [-15, -15, -0.5], "max_enu_m": [15, 15, 10]}
    return d


@pytest.mark.parametrize("dynamics", ["ideal", "px4"])
def test_the_predicted_error_at_tf_is_the_simulators(dynamics) -> None:
    """Mode by mode on the vehicle's linear response, at the control rate: the error at t_f
    and the settling time that `gcs sim` (the whole controller, RK4 physics) measures."""
    cfg = parse(_ring(dynamics=dynamics))
    tol = cfg.simulation.tolerance_m
    r = reach(cfg, dynamics, tol)
    sim = simulate(cfg)
    err = formation_error(sim.q_v)
    at_tf = float(np.interp(cfg.control.predefined.tf_s, sim.t, err))
    assert at_tf > 3 * tol  # the ring is far from its shape at t_f: a case worth predicting
    assert r.error_at_tf_m == pytest.approx(at_tf, rel=0.01)
    settled = convergence_time(sim.t, err, tol)
    assert settled is not None and r.settled_s == pytest.approx(settled, abs=0.05)
    assert not r.diverges


def test_gcs_check_refuses_a_formation_that_comes_late_and_names_what_brings_it_in(
        tmp_path) -> None:
    """The ring (λ₂ = 0.17) with k_f = 0.5 comes in 6 s after t_f = 10 s even on ideal
    vehicles: refused (exit 2), with the k_f that brings it in by t_f."""
    d = _ring()
    path = tmp_path / "ring.yaml"
    path.write_text(yaml.safe_dump(d))
    r = subprocess.run([sys.executable, "-m", "gcs.cli", "check", str(path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    text = " ".join((r.stdout + r.stderr).split())
    assert "refused" in text and "problem control.predefined" in text
    assert "on ideal vehicles (`gcs sim` (ideal dynamics))" in text
    assert "λ₂(L)" in text and "0.17" in text
    # the k_f it names does bring the formation in by t_f, on ideal vehicles
    k = float(text.split("k_f = ")[-1].split(" brings it in")[0])
    assert k > 0.5
    assert reach(parse(d), "ideal", parse(d).simulation.tolerance_m, k_f=k).error_at_tf_m \
        <= parse(d).simulation.tolerance_m


def test_a_diverging_gain_is_named_and_a_good_plan_gets_no_note() -> None:
    seed = load(CONFIGS / "paper_predefined.yaml")  # k_f = 20: the seed's ideal integrators
    notes = reach_notes(seed)
    assert any("PX4's velocity response" in n and "diverges" in n for n in notes), notes
    assert not any("ideal vehicles" in n for n in notes)  # fine where the seed flew it
    d = _ring()
    n = len(d["agents"])
    d["graph"] = {"edges": [[i, j] for i in range(1, n + 1) for j in range(i + 1, n + 1)]}
    d["control"]["predefined"] = {"k_f": 1.0, "tf_s": 10.0}  # complete graph: λ = n
    assert reach_notes(parse(d), live=False) == []


def test_gcs_launch_refuses_a_plan_that_never_forms_on_the_live_vehicles(tmp_path) -> None:
    """The seed's k_f = 20 diverges on PX4's response: the launcher says so and starts
    nothing (no run directory, no process)."""
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "gcs.cli", "launch",
                        str(CONFIGS / "paper_predefined.yaml"), "--headless", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    text = " ".join(r.stderr.split())
    assert "diverges" in text and "nothing was started" in text
    assert not out.exists()
