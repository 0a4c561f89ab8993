"""`gcs report DIR`: the figures of a run from its directory, and clear refusals."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from conftest import CONFIGS

from gcs.trajectory import load_trajectory

ROOT = CONFIGS.parent


def _gcs(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs.cli", *args], capture_output=True,
                          text=True, timeout=240, cwd=ROOT)


def test_report_draws_a_simulated_runs_figures_and_refuses_what_is_not_a_run(tmp_path) -> None:
    out = tmp_path / "sim"
    r = _gcs("sim", str(CONFIGS / "triangle_live.yaml"), "--out", str(out), "--no-figures",
             "--duration", "10")
    assert r.returncode == 0, r.stderr
    assert "figures: gcs report" in r.stdout
    t = load_trajectory(out / "trajectory.npz")
    assert t.dynamics == "px4" and not t.live and t.ids.tolist() == [1, 2, 3]
    np.testing.assert_allclose(t.q_v, t.q + t.offsets[None])
    rep = _gcs("report", str(out))
    assert rep.returncode == 0, rep.stderr
    assert (out / "formation_error.png").stat().st_size > 10_000
    assert "px4, 10.0 s from t0" in " ".join(rep.stdout.split())
    # not a run: no trajectory; a fleet file of other agents
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = _gcs("report", str(empty))
    assert bad.returncode == 2 and "no trajectory" in bad.stderr
    other = _gcs("report", str(out), "--config", str(CONFIGS / "paper_predefined_live.yaml"))
    assert other.returncode == 2 and "of agents [1, 2, 3]" in " ".join(other.stderr.split())
