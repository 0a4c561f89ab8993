"""`gcs.starts`: a random start as a fleet file (what `gcs launch --random-start` flies), and
the refusal of starts whose mock vehicles would stand in contact."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import yaml
from conftest import CONFIGS, ROOT

from agents.config import load, parse
from gcs.starts import random_graph, random_start_config, random_starts, takeoff_refusal


def test_a_random_start_as_a_file_is_the_simulators_start_and_graph() -> None:
    for name, seed in (("paper_predefined_live.yaml", 3), ("dense_world.yaml", 7)):
        path = CONFIGS / name
        cfg, data = load(path), yaml.safe_load(path.read_text())
        got, got_data = random_start_config(cfg, data, seed, str(path))
        assert np.array_equal(got.starts_enu_m(), random_starts(cfg, seed))  # bit for bit
        assert got.graph.edges == random_graph(cfg, seed).graph.edges
        assert got.offsets_enu_m().tolist() == cfg.offsets_enu_m().tolist()
        assert data == yaml.safe_load(path.read_text())  # the caller's data is left alone
        # what the launch writes as DIR/config.yaml reads back as the same start
        again = parse(yaml.safe_load(yaml.safe_dump(got_data, sort_keys=False)), "again")
        assert np.array_equal(again.starts_enu_m(), got.starts_enu_m())
        assert again.graph.edges == got.graph.edges
    assert (cfg.simulation.random_graph_edges is not None
            and len(got.graph.edges) == cfg.simulation.random_graph_edges)


def test_starts_whose_mock_vehicles_would_touch_are_refused_by_check(tmp_path) -> None:
    data = yaml.safe_load((CONFIGS / "triangle_live.yaml").read_text())
    x, y, z = data["agents"][0]["start_enu_m"]
    data["agents"][1]["start_enu_m"] = [x + 0.3, y, z + 2.0]  # 2 m above, 0.3 m across
    path = tmp_path / "touch.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    cfg = load(path)  # a valid file: in the air the starts are far apart
    why = takeoff_refusal(cfg)
    assert why is not None and why.startswith("agents 1 and 2 (0.30 m): starts closer across")
    assert "apart across" in why
    data["vehicles"]["backend"] = "mavlink"  # real vehicles stand where they stand
    assert takeoff_refusal(load_data(tmp_path, data)) is None
    data["vehicles"]["backend"] = "px4_sitl"  # `gcs px4-sitl start --config`: homes below
    assert takeoff_refusal(load_data(tmp_path, data)) == why
    p = subprocess.run([sys.executable, "-m", "gcs.cli", "check", str(path)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    said = " ".join((p.stdout + p.stderr).split())
    assert p.returncode == 2 and "refused" in said and "agents 1 and 2 (0.30 m)" in said, said
    for name in ("paper_predefined_live.yaml", "triangle_live.yaml", "dense_world.yaml"):
        assert takeoff_refusal(load(CONFIGS / name)) is None


def load_data(tmp_path, data) -> object:
    path = tmp_path / "other.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return load(path)


def _gcs(*args: str, timeout: float = 60) -> tuple[int, str]:
    p = subprocess.run([sys.executable, "-m", "gcs.cli", *args], cwd=ROOT,
                       capture_output=True, text=True, timeout=timeout)
    return p.returncode, " ".join((p.stdout + p.stderr).split())


def test_a_random_start_whose_vehicles_touch_is_refused_by_launch_and_check(tmp_path) -> None:
    """Random start 5 of the main config puts agents 1 and 6 0.30 m apart across: the mock
    would stand their vehicles in contact. `gcs launch` refuses it and starts nothing; `gcs
    check --random-start 5` says the same; start 4 checks valid."""
    config = str(CONFIGS / "paper_predefined_live.yaml")
    out = tmp_path / "run"
    code, said = _gcs("launch", config, "--random-start", "5", "--headless", "--no-figures",
                      "--out", str(out))
    assert code == 2, said
    assert "random start 5: the start `gcs sim" in said
    assert "refused: agents 1 and 6 (0.30 m): starts closer across than their bodies" in said
    assert "draw another --random-start than 5" in said and "nothing was started" in said
    assert not (out / "tlogs").exists()
    code, said = _gcs("check", config, "--random-start", "5")
    assert code == 2 and "gcs launch: agents 1 and 6 (0.30 m)" in said, said
    code, said = _gcs("check", config, "--random-start", "4")
    assert code == 0 and "valid" in said, said


def test_a_random_start_needs_the_mock_and_a_start_box(tmp_path) -> None:
    code, said = _gcs("launch", str(CONFIGS / "px4_sitl.yaml"), "--random-start", "1",
                      "--headless", "--out", str(tmp_path / "a"))
    assert code == 2 and "--random-start flies the mock only" in said, said
    assert "'px4_sitl'" in said and not (tmp_path / "a").exists()
    code, said = _gcs("launch", str(CONFIGS / "triangle_live.yaml"), "--random-start", "1",
                      "--headless", "--out", str(tmp_path / "b"))
    assert code == 2 and "cannot fly random start 1" in said and "start_box" in said, said
    assert not (tmp_path / "b").exists()
