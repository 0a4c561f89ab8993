"""`gcs new-fleet`: the fleet files it writes are valid, pass `gcs check`, keep the nominal
paths apart, and fly in `gcs sim` without contact; bad requests are refused with the option
to change."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from agents.config import load
from agents.control import graph as g
from gcs.cli import main
from gcs.newfleet import ELLIPSOID, graph_edges, shape


def _write(tmp_path, *args: str) -> tuple[int, object]:
    out = tmp_path / "fleet.yaml"
    code = main(["new-fleet", *args, "--out", str(out), "--force"])
    return code, out


@pytest.mark.parametrize("formation", ["ring", "grid", "sphere"])
def test_a_ten_drone_fleet_is_valid_and_passes_gcs_check(tmp_path, formation) -> None:
    code, out = _write(tmp_path, "--count", "10", "--formation", formation)
    assert code == 0
    cfg = load(out)
    assert cfg.ids == list(range(1, 11))
    from agents.assemble import graph_csr

    assert g.is_connected(graph_csr(cfg))
    np.testing.assert_allclose(cfg.offsets_enu_m().mean(axis=0), 0.0, atol=1e-3)
    slots = cfg.starts_enu_m().mean(axis=0) - cfg.offsets_enu_m()
    assert slots[:, 2].min() >= 2.0 - 1e-3  # no slot below 2 m
    text = out.read_text()
    assert text.startswith(f"# 10 drones, a {formation} formation")  # commented
    assert main(["check", str(out)]) == 0


def test_the_nominal_paths_keep_the_starts_and_slots_separation_over_root_two(tmp_path) -> None:
    """Concurrent assignment: on straight synchronized paths (what the predefined-time law
    flies without obstacles) no two agents come closer, in the ellipsoid's metric, than the
    least separation of the starts and of the slots over √2, which the defaults keep at or
    above √2 × the avoidance's reach."""
    code, out = _write(tmp_path, "--count", "60", "--formation", "sphere")
    assert code == 0
    cfg = load(out)
    q0 = cfg.starts_enu_m()
    q1 = q0.mean(axis=0) - cfg.offsets_enu_m()
    scale = 1.0 / np.array([ELLIPSOID["a_m"], ELLIPSOID["b_m"], ELLIPSOID["c_m"]])

    def least(p: np.ndarray) -> float:
        d = np.linalg.norm((p[:, None] - p[None]) * scale, axis=2)
        return float(d[~np.eye(len(p), dtype=bool)].min())

    bound = min(least(q0), least(q1)) / math.sqrt(2.0)
    on_path = min(least((1.0 - s) * q0 + s * q1) for s in np.linspace(0.0, 1.0, 201))
    assert on_path >= bound - 1e-9, (on_path, bound)
    reach = math.sqrt(1.0 + ELLIPSOID["security"] ** 2)
    assert on_path >= reach - 1e-6  # the nominal paths never call on the avoidance


def test_a_generated_fleet_flies_in_gcs_sim_without_contact_and_forms(tmp_path) -> None:
    code, out = _write(tmp_path, "--count", "10", "--formation", "ring")
    assert code == 0
    run = tmp_path / "sim"
    assert main(["sim", str(out), "--out", str(run), "--no-figures"]) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert m["collisions"] == [], m
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] <= m["tf_s"] + 0.5, m
    assert m["min_agent_distance_m"] > 0.5, m  # two bodies of 0.25 m


def test_a_shape_from_a_file(tmp_path) -> None:
    pts = tmp_path / "shape.txt"
    pts.write_text("# a line of four, then one above\n0 0 0\n2, 0, 0\n4 0 0\n6 0 0\n3 0 2.5\n")
    code, out = _write(tmp_path, "--formation", "file", "--shape", str(pts), "--graph", "ring")
    assert code == 0
    cfg = load(out)
    slots = cfg.starts_enu_m().mean(axis=0) - cfg.offsets_enu_m()
    want = np.loadtxt(pts.read_text().replace(",", " ").splitlines()[1:])
    got = slots - slots.mean(axis=0)
    want = want - want.mean(axis=0)
    # the same points (in some order: the assignment decides who flies where)
    d = np.linalg.norm(got[:, None] - want[None], axis=2)
    assert np.allclose(d.min(axis=1), 0.0, atol=2e-3)
    assert len(cfg.graph.edges) == 5  # a ring over five slots


@pytest.mark.parametrize("args, says", [
    (["--count", "5", "--graph", "knn:x"], "knn:K with K a whole number"),
    (["--count", "5", "--graph", "star"], "ring, knn:K, delaunay or random:K"),
    (["--count", "5", "--graph", "random:2"], "K must be at least 3"),  # one cycle: a ring
    (["--count", "5", "--name", "a: b"], "1 to 64 letters, digits, _ or -"),
    (["--count", "5", "--altitude", "nan"], "--altitude must be a number"),
    (["--count", "5", "--tf", "-3"], "--tf must be a positive number"),
    (["--count", "5", "--spacing", "0.4"], "would touch"),
    (["--count", "0"], "--count must be at least 1"),
    (["--count", "5", "--spacing", "-1"], "--spacing must be a positive"),
    (["--formation", "file"], "--formation file needs --shape"),
])
def test_bad_requests_are_refused_naming_the_option(tmp_path, capsys, args, says) -> None:
    code, out = _write(tmp_path, *args)
    assert code == 2
    assert says in capsys.readouterr().err.replace("\n", " ")
    assert not out.exists()


def test_an_existing_file_is_kept_without_force(tmp_path, capsys) -> None:
    out = tmp_path / "fleet.yaml"
    out.write_text("mine\n")
    assert main(["new-fleet", "--count", "3", "--out", str(out)]) == 2
    assert out.read_text() == "mine\n"
    assert "--force" in capsys.readouterr().err


def test_graphs_are_connected_and_random_ones_do_not_slow_with_n() -> None:
    """Every kind joins its parts; random:K's λ₂/λ_max stays near a constant as N grows
    (a neighbourhood graph's falls as 1/N²: its slowest mode, and so t_f on PX4's lag)."""
    for kind in ("ring", "knn:1", "knn:4", "delaunay", "random:4", "knn:2+random:3"):
        for form in ("ring", "grid", "sphere"):
            slots = shape(form, 40, 1.5)
            e = graph_edges(kind, slots)
            assert g.is_connected(g.csr(40, e)), (kind, form)
    ratios = {}
    for n in (50, 400):
        slots = shape("ring", n, 1.5)
        for kind in ("knn:4", "random:6"):
            lam = g.laplacian_spectrum(g.csr(n, graph_edges(kind, slots)))
            ratios[kind, n] = lam[1] / lam[-1]
    assert ratios["random:6", 400] > 0.5 * ratios["random:6", 50]
    assert ratios["knn:4", 400] < 0.1 * ratios["knn:4", 50]


def test_the_file_round_trips_through_yaml_with_its_comments(tmp_path) -> None:
    code, out = _write(tmp_path, "--count", "4", "--formation", "grid", "--name", "pad4")
    assert code == 0
    data = yaml.safe_load(out.read_text())
    assert data["fleet"]["name"] == "pad4"
    assert "gcs new-fleet --count 4 --formation grid --name pad4" in out.read_text()


def test_the_lag_residual_is_what_gcs_check_computes(tmp_path) -> None:
    """`new-fleet` picks t_f by PX4's lag with one decomposition of the Laplacian (so that a
    thousand agents take seconds); it is `gcs.reach.reach`'s number, which `gcs check` judges."""
    from gcs.newfleet import LagResidual
    from gcs.reach import reach

    code, out = _write(tmp_path, "--count", "12", "--formation", "sphere")
    assert code == 0
    cfg = load(out)
    at_tf = LagResidual(cfg)
    for tf in (4.0, 9.5, 17.0):
        want = reach(cfg, "px4", 0.1, tf_s=tf, settle=False).error_at_tf_m
        assert at_tf(tf) == pytest.approx(want, rel=1e-9)
    assert at_tf(cfg.control.predefined.tf_s) <= cfg.simulation.tolerance_m


@pytest.mark.parametrize("n", [1, 2])
def test_the_fewest_drones(tmp_path, n) -> None:
    code, out = _write(tmp_path, "--count", str(n), "--formation", "ring")
    assert code == 0
    assert len(load(out).agents) == n


def test_a_block_style_yaml_shape_and_its_own_spacing_in_the_header(tmp_path) -> None:
    pts = tmp_path / "shape.yaml"
    pts.write_text("- [0, 0, 0]\n- [2, 0, 0]\n- [0, 2.8, 0]\n")
    code, out = _write(tmp_path, "--formation", "file", "--shape", str(pts))
    assert code == 0
    text = out.read_text()
    assert "Slots as the file places them (least gap 2.00 m)" in text, text[:600]
