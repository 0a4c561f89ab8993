"""gcs.figures: the six PNGs of a run are written, valid and not blank."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image

from agents.config import FleetConfig, load, parse
from gcs.figures import MAX_AGENTS, MAX_SAMPLES, _agent_indices, _sample_indices, write_figures
from gcs.sim import SimResult, simulate

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("trajectories_3d", "trajectories_top", "virtual_agents", "velocities",
         "formation_error", "transition")


def paper_cfg() -> FleetConfig:
    return load(ROOT / "configs" / "paper_predefined.yaml")


def mixed_cfg() -> FleetConfig:
    """The paper fleet among a box, a sphere, a non-convex prism and one column."""
    data = paper_cfg().model_dump(by_alias=True, mode="json")
    data["fleet"]["name"] = "mixed-obstacles"
    data["control"]["law"] = "finite"
    data["obstacles"] = [
        {"type": "box", "name": "b1", "min_enu_m": [1.6, -0.4, 0.0], "max_enu_m": [2.4, 0.4, 3.0]},
        {"type": "sphere", "name": "s1", "center_enu_m": [6.0, 2.0, 2.0], "radius_m": 0.4},
        {"type": "prism", "name": "p1", "z_min_m": 0.0,
         "vertices_xy_m": [[1.5, 2.5], [2.5, 2.6], [2.0, 3.0], [2.4, 3.6], [1.6, 3.4]]},
        {"type": "column", "center_xy_m": [4.0, 6.0], "radius_m": 0.2, "z_max_m": 3.0},
    ]
    return parse(data, "mixed")


def assert_pngs(paths: list[Path], out_dir: Path) -> None:
    assert [p.name for p in paths] == [f"{n}.png" for n in NAMES]
    for p in paths:
        assert p.parent == out_dir and p.is_file(), p
        with Image.open(p) as im:
            im.verify()  # a well-formed PNG
        with Image.open(p) as im:
            assert im.format == "PNG"
            w, h = im.size
            assert 400 <= w <= 4000 and 250 <= h <= 4000, (p.name, im.size)
            grey = np.asarray(im.convert("L"), dtype=np.float64)
        assert grey.std() > 10.0, f"{p.name} looks blank (std {grey.std():.1f})"
    assert plt.get_fignums() == [], "write_figures left figures open"


@pytest.mark.parametrize("make_cfg", [paper_cfg, mixed_cfg], ids=["paper", "mixed"])
def test_six_figures_from_a_short_run(make_cfg, tmp_path: Path) -> None:
    cfg = make_cfg()
    result = simulate(cfg, duration_s=1.0)
    out = tmp_path / "figs"
    paths = write_figures(result, cfg, out, tolerance_m=0.1)
    assert_pngs(paths, out)


def test_large_fleet_is_thinned(tmp_path: Path) -> None:
    """A synthetic 60-agent, 9,001-sample run: drawn from 20 agents and ≤ 4,000 samples."""
    cfg = paper_cfg()
    rng = np.random.default_rng(1)
    n, t = 60, np.linspace(0.0, 9.0, 9001)
    q0, q1 = rng.uniform(0, 8, (n, 3)), rng.uniform(3, 5, (n, 3))
    s = np.clip(t / 4.0, 0.0, 1.0)[:, None, None]
    q = q0 + (q1 - q0) * (3 * s**2 - 2 * s**3)
    u = np.gradient(q, t, axis=0)
    h = (np.sin(t[:, None] + np.arange(n)) > 0.8).astype(np.float64)
    offsets = q1.mean(axis=0) - q1
    result = SimResult(t=t, q=q, v=u, u=u, q_v=q + offsets, h=h, ids=np.arange(n),
                       offsets=offsets, dynamics="ideal")
    assert _agent_indices(n).size == MAX_AGENTS
    assert _sample_indices(t.size).size <= MAX_SAMPLES
    paths = write_figures(result, cfg, tmp_path)
    assert_pngs(paths, tmp_path)
