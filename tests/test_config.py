"""The fleet file: every shipped config loads, and every bad one is rejected naming its YAML path.

Each case starts from configs/paper_predefined.yaml (a valid file), changes one thing, and
asserts on the (yaml_path, message) pairs of `ConfigError.problems`. Cases the code does not
handle yet are kept as strict xfails, so they turn into failures the day they are fixed.
"""

from __future__ import annotations

import copy
import math
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from agents.config import ConfigError, ControlConfig, FleetConfig, SimulationConfig, load, parse

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
PAPER = CONFIGS / "paper_predefined.yaml"
SHIPPED = sorted(CONFIGS.glob("*.yaml"))
GT0 = "Input should be greater than 0"

with PAPER.open() as _f:
    _BASE: dict[str, Any] = yaml.safe_load(_f)


def base() -> dict[str, Any]:
    """A fresh copy of the valid paper config (7 agents, ids 1..7, 9 edges, 5 columns)."""
    return copy.deepcopy(_BASE)


def problems_of(data: Any) -> list[tuple[str, str]]:
    with pytest.raises(ConfigError) as info:
        parse(data, "test")
    return info.value.problems


def set_at(data: dict[str, Any], path: tuple[str | int, ...], value: Any) -> dict[str, Any]:
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return data


def squash(text: str) -> str:
    """Drop all whitespace: rich wraps (and folds long words) at the console width."""
    return re.sub(r"\s+", "", text)


# ---- the shipped configs --------------------------------------------------------------------
def test_configs_are_shipped():
    assert PAPER in SHIPPED


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_shipped_config_loads(path: Path):
    cfg = load(path)
    assert isinstance(cfg, FleetConfig)
    assert cfg.version == 1


def test_minimal_config_takes_defaults_from_the_models():
    d = base()
    for key in ("control", "obstacles", "simulation"):
        del d[key]
    cfg = parse(d)
    assert cfg.control == ControlConfig()
    assert cfg.simulation == SimulationConfig()
    assert cfg.obstacles == []


# ---- the graph ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("edges", "components"),
    [
        ([[1, 2], [2, 3], [3, 1], [4, 5], [5, 6], [6, 7]], "1,2,3 | 4,5,6,7"),
        ([[1, 2], [2, 3], [3, 4], [4, 5], [5, 1], [6, 1], [6, 3]], "1,2,3,4,5,6 | 7"),
        ([], "1 | 2 | 3 | 4 | 5 | 6 | 7"),
    ],
    ids=["two-groups", "isolated-agent", "no-edges"],
)
def test_disconnected_graph_names_the_components(edges, components):
    d = set_at(base(), ("graph", "edges"), edges)
    assert problems_of(d) == [
        ("graph.edges", f"the graph is not connected: components {components}")]


def test_edge_to_unknown_agent():
    d = base()
    d["graph"]["edges"][3] = [4, 9]
    assert problems_of(d) == [("graph.edges[3]", "agent 9 is not in agents")]


def test_duplicate_agent_id():
    d = base()
    d["agents"].append({"id": 3, "start_enu_m": [0, -5, 1], "offset_enu_m": [3, 3, 3]})
    assert problems_of(d) == [("agents[7].id", "agent id 3 is already used by agents[2]")]


def test_self_loop():
    d = base()
    d["graph"]["edges"].append([3, 3])
    assert problems_of(d) == [("graph.edges[9]", "self-loop on agent 3")]


@pytest.mark.parametrize("edge", [[1, 2], [2, 1], [2, 1, 0.5]],
                         ids=["same", "reversed", "weighted"])
def test_repeated_edge(edge):
    d = base()
    d["graph"]["edges"].append(edge)
    a, b = edge[0], edge[1]
    assert problems_of(d) == [("graph.edges[9]", f"edge {a}–{b} repeats graph.edges[0]")]


# ---- non-positive gains, times and sizes ----------------------------------------------------
POSITIVE = [
    (("control", "finite", "k"), "control.finite.k"),
    (("control", "predefined", "k_f"), "control.predefined.k_f"),
    (("control", "predefined", "tf_s"), "control.predefined.tf_s"),
    (("control", "lambda"), "control.lambda"),
    (("control", "transition_s"), "control.transition_s"),
    (("control", "rate_hz"), "control.rate_hz"),
    (("control", "security_distance_m"), "control.security_distance_m"),
    (("control", "sensing_range_m"), "control.sensing_range_m"),
    (("control", "agent_ellipsoid", "c_m"), "control.agent_ellipsoid.c_m"),
    (("control", "agent_ellipsoid", "security"), "control.agent_ellipsoid.security"),
    (("simulation", "dt_s"), "simulation.dt_s"),
    (("simulation", "duration_s"), "simulation.duration_s"),
    (("agents", 0, "body_radius_m"), "agents[0].body_radius_m"),
    (("obstacles", 2, "radius_m"), "obstacles[2].radius_m"),
    (("graph", "edges", 2), "graph.edges[2][2]"),  # the weight of [a, b, weight]
]


@pytest.mark.parametrize("value", [0, -1.5])
@pytest.mark.parametrize(("where", "yaml_path"), POSITIVE, ids=[p for _, p in POSITIVE])
def test_non_positive_value_is_rejected(where, yaml_path, value):
    d = base()
    if where[:2] == ("graph", "edges"):
        a, b = d["graph"]["edges"][where[2]][:2]
        set_at(d, where, [a, b, value])
    else:
        set_at(d, where, value)
    assert (yaml_path, GT0) in problems_of(d)


def test_non_positive_velocity_limit_is_rejected():
    d = set_at(base(), ("control", "velocity_limits"), {"max_speed_m_s": 0})
    assert problems_of(d) == [("control.velocity_limits.max_speed_m_s", GT0)]


def test_bad_edge_weight_is_the_only_problem():
    d = base()
    d["graph"]["edges"][2] = [3, 4, 0]
    assert problems_of(d) == [("graph.edges[2][2]", GT0)]


# ---- the formation --------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("offset", "apart"),
    [([0.2, 0.0, -1.0], "0.20"),  # side by side with agent 6: bodies overlap
     ([0.0, 0.0, 0.3], "1.30")],  # 1.30 m above agent 6: inside the ellipsoid's 1.41 m
    ids=["side-by-side", "above"],
)
def test_formation_slots_inside_the_safety_distance(offset, apart):
    d = base()
    d["agents"][6]["offset_enu_m"] = offset
    assert problems_of(d) == [(
        "agents[6].offset_enu_m",
        f"formation slots of agents 6 and 7 are {apart} m apart, inside the agents' safety "
        "distance")]


def test_formation_slots_just_outside_the_safety_distance_are_valid():
    d = base()
    d["agents"][6]["offset_enu_m"] = [0.0, 0.0, 0.5]  # 1.5 m above agent 6 > c·√(1+R_a²)
    parse(d)


# ---- start positions ------------------------------------------------------------------------
AT_AGENT_1 = [5, -1, 1.2]  # agent 1's start in the paper config


@pytest.mark.parametrize(
    ("obstacle", "k", "depth"),
    [
        (None, 0, "-0.20"),  # agent 1 moved to the centre of column o1 at (4, 6)
        ({"type": "box", "min_enu_m": [4.5, -1.5, 0], "max_enu_m": [5.5, -0.5, 2]}, 5, "-0.50"),
        ({"type": "prism", "vertices_xy_m": [[4, -2], [6, -2], [5, 0]], "z_max_m": 3}, 5, "-0.45"),
        ({"type": "sphere", "center_enu_m": [5, -1, 1.5], "radius_m": 0.5}, 5, "-0.20"),
    ],
    ids=["column", "box", "prism", "sphere"],
)
def test_start_inside_an_obstacle(obstacle, k, depth):
    d = base()
    if obstacle is None:
        d["agents"][0]["start_enu_m"] = [4, 6, 1.2]
    else:
        d["obstacles"].append(obstacle)
    assert problems_of(d) == [(
        "agents[0].start_enu_m",
        f"agent 1 starts inside obstacles[{k}] ({depth} m from its surface, body radius 0.25 m)")]


def test_start_whose_body_overlaps_an_obstacle():
    d = base()
    d["agents"][0]["start_enu_m"] = [4, 5.6, 1.2]  # 0.2 m from column o1, body radius 0.25 m
    assert problems_of(d) == [(
        "agents[0].start_enu_m",
        "agent 1 starts touching obstacles[0] (0.20 m from its surface, body radius 0.25 m)")]


def test_two_agents_start_in_contact():
    d = base()
    d["agents"][1]["start_enu_m"] = [5.3, -1, 1.2]  # 0.3 m from agent 1; bodies 0.25 m each
    assert problems_of(d) == [("agents[1].start_enu_m", "agents 1 and 2 start in contact")]


# ---- keys, version, the document ------------------------------------------------------------
@pytest.mark.parametrize(
    ("where", "yaml_path"),
    [
        (("colour",), "colour"),
        (("control", "predefined", "kf"), "control.predefined.kf"),
        (("control", "gain"), "control.gain"),
        (("agents", 2, "colour"), "agents[2].colour"),
        (("fleet", "datum", "altitude"), "fleet.datum.altitude"),
        (("obstacles", 0, "height"), "obstacles[0].height"),
        (("simulation", "start_box", "center"), "simulation.start_box.center"),
        pytest.param(("control", "lambda_"), "control.lambda_"),
    ],
    ids=["top", "nested", "control", "agent", "datum", "obstacle", "start_box", "lambda_"],
)
def test_unknown_key(where, yaml_path):
    d = base()
    if where == ("control", "lambda_"):
        del d["control"]["lambda"]
    set_at(d, where, 1)
    assert problems_of(d) == [(yaml_path, "unknown key")]


@pytest.mark.parametrize(
    ("version", "message"),
    [
        (2, "2 is not supported; use 1"),
        (0, "0 is not supported; use 1"),
        ("1", "'1' is not supported; use 1"),
        (None, "None is not supported; use 1"),
        pytest.param(True, "True is not supported; use 1"),
    ],
    ids=["2", "0", "str", "null", "bool"],
)
def test_wrong_version(version, message):
    d = set_at(base(), ("version",), version)
    assert problems_of(d) == [("version", message)]


def test_missing_version():
    d = base()
    del d["version"]
    assert problems_of(d) == [("version", "missing; this reader understands version: 1")]


@pytest.mark.parametrize("doc", [[1, 2], "fleet", 3, None], ids=["list", "str", "int", "empty"])
def test_non_mapping_document(doc):
    assert problems_of(doc) == [("", "the file must hold a mapping (version:, fleet:, agents:, "
                                     "...)")]


def test_empty_file(tmp_path: Path):
    path = tmp_path / "empty.yaml"
    path.write_text("")
    with pytest.raises(ConfigError) as info:
        load(path)
    assert info.value.problems == [("", "the file must hold a mapping (version:, fleet:, "
                                        "agents:, ...)")]


def test_invalid_yaml_gives_the_line(tmp_path: Path):
    path = tmp_path / "broken.yaml"
    path.write_text("version: 1\nfleet:\n  name: x\n agents: [\n")
    with pytest.raises(ConfigError) as info:
        load(path)
    [(where, message)] = info.value.problems
    assert where == ""
    assert message.startswith("not valid YAML: line 4, column 2: ")
    assert str(info.value).startswith(f"{path}: 1 problem(s)")


def test_unreadable_file(tmp_path: Path):
    with pytest.raises(ConfigError) as info:
        load(tmp_path / "absent.yaml")
    assert info.value.problems == [("", "cannot read: No such file or directory")]


# ---- obstacles ------------------------------------------------------------------------------
FAR = 20.0  # far from every agent, so only the polygon itself is wrong


def test_self_intersecting_prism():
    d = base()
    bowtie = [[FAR, FAR], [FAR + 4, FAR + 4], [FAR + 4, FAR], [FAR, FAR + 3]]
    d["obstacles"].append({"type": "prism", "vertices_xy_m": bowtie})
    assert problems_of(d) == [("obstacles[5].vertices_xy_m",
                               "edges 0 and 2 cross: the polygon is not simple")]


def test_symmetric_self_intersecting_prism():
    # its signed area is 0, so it is reported as such; the path is what matters here
    d = base()
    bowtie = [[FAR, FAR], [FAR + 2, FAR + 2], [FAR + 2, FAR], [FAR, FAR + 2]]
    d["obstacles"].append({"type": "prism", "vertices_xy_m": bowtie})
    assert [p for p, _ in problems_of(d)] == ["obstacles[5].vertices_xy_m"]


def test_prism_with_fewer_than_three_vertices():
    d = base()
    d["obstacles"].append({"type": "prism", "vertices_xy_m": [[FAR, FAR], [FAR + 2, FAR]]})
    assert problems_of(d) == [("obstacles[5].vertices_xy_m",
                               "List should have at least 3 items after validation, not 2")]


def test_unknown_obstacle_type():
    d = base()
    d["obstacles"].append({"type": "cone", "center_xy_m": [FAR, FAR], "radius_m": 1})
    assert problems_of(d) == [(
        "obstacles[5]",
        "Input tag 'cone' found using 'type' does not match any of the expected tags: "
        "'column', 'sphere', 'box', 'prism'")]


def test_key_of_another_obstacle_type():
    d = base()
    d["obstacles"].append({"type": "box", "min_enu_m": [FAR, FAR, 0],
                           "max_enu_m": [FAR + 1, FAR + 1, 1], "radius_m": 1})
    assert problems_of(d) == [("obstacles[5].radius_m", "unknown key")]


@pytest.mark.parametrize(
    ("obstacle", "yaml_path", "message"),
    [
        ({"type": "column", "center_xy_m": [FAR, FAR], "radius_m": 0.2,
          "z_min_m": 2, "z_max_m": 1}, "obstacles[5].z_max_m", "must be above z_min_m"),
        ({"type": "column", "center_xy_m": [FAR, FAR], "radius_m": 0.2,
          "z_min_m": 2, "z_max_m": 2}, "obstacles[5].z_max_m", "must be above z_min_m"),
        ({"type": "prism", "vertices_xy_m": [[FAR, FAR], [FAR + 2, FAR], [FAR, FAR + 2]],
          "z_min_m": 3, "z_max_m": 1}, "obstacles[5].z_max_m", "must be above z_min_m"),
        ({"type": "box", "min_enu_m": [FAR, FAR, 2], "max_enu_m": [FAR + 1, FAR + 1, 1]},
         "obstacles[5].max_enu_m", "must exceed min_enu_m on every axis"),
    ],
    ids=["column", "column-equal", "prism", "box"],
)
def test_top_below_bottom(obstacle, yaml_path, message):
    d = base()
    d["obstacles"].append(obstacle)
    assert problems_of(d) == [(yaml_path, message)]


def test_start_box_upside_down():
    d = set_at(base(), ("simulation", "start_box", "max_enu_m"), [0, 8, 4])
    assert problems_of(d) == [("simulation.start_box.max_enu_m", "must not be below min_enu_m")]


# ---- several problems at once ---------------------------------------------------------------
def test_several_type_problems_are_all_reported():
    d = base()
    d["colour"] = "red"
    d["control"]["predefined"]["tf_s"] = 0
    d["agents"][0]["body_radius_m"] = -1
    d["simulation"]["dynamics"] = "warp"
    with pytest.raises(ConfigError) as info:
        parse(d, "fleet.yaml")
    exc = info.value
    assert set(exc.problems) == {
        ("colour", "unknown key"),
        ("control.predefined.tf_s", GT0),
        ("agents[0].body_radius_m", GT0),
        ("simulation.dynamics", "Input should be 'ideal', 'first-order' or 'px4'"),
    }
    text = str(exc)
    assert text.startswith("fleet.yaml: 4 problem(s)\n")
    assert "\n  control.predefined.tf_s: Input should be greater than 0" in text


def test_several_semantic_problems_are_all_reported():
    d = base()
    d["agents"][6]["offset_enu_m"] = [0.2, 0.0, -1.0]
    d["agents"][0]["start_enu_m"] = [4, 6, 1.2]
    d["obstacles"][1].update(z_min_m=2, z_max_m=1)
    assert set(problems_of(d)) == {
        ("agents[6].offset_enu_m", "formation slots of agents 6 and 7 are 0.20 m apart, inside "
                                   "the agents' safety distance"),
        ("agents[0].start_enu_m", "agent 1 starts inside obstacles[0] (-0.20 m from its "
                                  "surface, body radius 0.25 m)"),
        ("obstacles[1].z_max_m", "must be above z_min_m"),
    }


def test_several_graph_problems_are_all_reported():
    d = base()
    d["graph"]["edges"] += [[3, 3], [4, 9], [2, 1]]
    assert problems_of(d) == [
        ("graph.edges[9]", "self-loop on agent 3"),
        ("graph.edges[10]", "agent 9 is not in agents"),
        ("graph.edges[11]", "edge 2–1 repeats graph.edges[0]"),
    ]


def test_graph_problems_do_not_hide_the_others():
    d = base()
    d["graph"]["edges"].append([3, 3])
    d["agents"][0]["start_enu_m"] = [4, 6, 1.2]
    assert set(problems_of(d)) == {
        ("graph.edges[9]", "self-loop on agent 3"),
        ("agents[0].start_enu_m", "agent 1 starts inside obstacles[0] (-0.20 m from its "
                                  "surface, body radius 0.25 m)"),
    }


# ---- values pydantic lets through -----------------------------------------------------------
@pytest.mark.parametrize(
    ("where", "value", "yaml_path"),
    [
        (("agents", 0, "start_enu_m"), [math.nan, 0, 1], "agents[0].start_enu_m[0]"),
        (("agents", 0, "offset_enu_m"), [0, math.inf, 0], "agents[0].offset_enu_m[1]"),
        (("control", "predefined", "tf_s"), math.inf, "control.predefined.tf_s"),
        (("control", "predefined", "k_f"), math.inf, "control.predefined.k_f"),
    ],
    ids=["nan-start", "inf-offset", "inf-tf", "inf-kf"],
)
def test_non_finite_number_is_rejected(where, value, yaml_path):
    d = set_at(base(), where, value)
    assert problems_of(d) == [(yaml_path, "Input should be a finite number")]


def test_boolean_gain_is_rejected():
    d = set_at(base(), ("control", "predefined", "k_f"), True)
    assert [p for p, _ in problems_of(d)] == ["control.predefined.k_f"]


# ---- gcs check ------------------------------------------------------------------------------
def gcs_check(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gcs.cli", "check", str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60, check=False)


def test_gcs_check_valid_file():
    r = gcs_check(PAPER)
    assert r.returncode == 0, r.stderr
    assert "valid" in r.stderr
    assert "control.predefined.tf_s" not in r.stderr


def test_gcs_check_invalid_file(tmp_path: Path):
    d = base()
    d["graph"]["edges"].append([1, 9])
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(d))
    r = gcs_check(path)
    assert r.returncode == 2
    assert squash(str(path)) in squash(r.stderr)
    assert squash("graph.edges[9]: agent 9 is not in agents") in squash(r.stderr)


def test_gcs_check_warns_about_an_infeasible_tf(tmp_path: Path):
    d = base()
    d["control"]["velocity_limits"] = {"max_speed_m_s": 0.5}
    d.setdefault("runtime", {})["goto_speed_m_s"] = 0.5
    path = tmp_path / "slow.yaml"
    path.write_text(yaml.safe_dump(d))
    # the t_f the limit allows, from first principles: the cubic TBG's peak speed is
    # 1.5·|d|/t_f, d = the way from q_vi(0) to the average of the virtual agents
    qv = [[s + o for s, o in zip(a["start_enu_m"], a["offset_enu_m"], strict=True)]
          for a in d["agents"]]
    centre = [sum(col) / len(qv) for col in zip(*qv, strict=True)]
    min_tf = 1.5 * max(math.dist(p, centre) for p in qv) / 0.5
    r = gcs_check(path)
    assert r.returncode == 0, r.stderr
    out = squash(r.stderr)
    assert "warningcontrol.predefined.tf_s:4s" in out
    assert squash(f"t_f ≥ {min_tf:.2f} s") in out


# ---- plans that cannot be flown (issue 12): each refused with its path and a number that works
def test_a_start_below_the_ground_is_refused_with_the_lowest_start():
    d = base()
    d["agents"][2]["start_enu_m"] = [3, 7, -3.0]
    assert problems_of(d) == [(
        "agents[2].start_enu_m",
        "agent 3 starts at z = -3.00 m, below the ground (z = 0 at the datum): start it at "
        "z ≥ 0.25 m (its body radius)")]


def test_starts_outside_the_geofence_are_refused_with_the_nearest_start_inside():
    d = base()
    d.setdefault("runtime", {})["geofence"] = {"min_enu_m": [0, -2, 0], "max_enu_m": [6, 8, 3]}
    got = problems_of(d)
    # agents 4 (z 1.5, x 5), 1 (x 5) are inside; agent 3 (z 4) and 6 (x 7) are not
    assert [p for p, _ in got] == ["agents[2].start_enu_m", "agents[5].start_enu_m"]
    assert got[0][1] == ("agent 3 starts at (3.00, 7.00, 4.00), 1.00 m outside "
                         "runtime.geofence ((0.00, -2.00, 0.00) to (6.00, 8.00, 3.00)): the "
                         "nearest start inside is (3.00, 7.00, 3.00)")


@pytest.mark.parametrize(("key", "value", "most"), [
    ("max_horizontal_m_s", 500.0, "12"), ("max_up_m_s", 5.0, "3"), ("max_down_m_s", 4.0, "1.5"),
    ("max_speed_m_s", 40.0, "12")])
def test_speed_limits_beyond_a_px4_multirotor_are_refused(key, value, most):
    d = base()
    d["control"]["velocity_limits"] = {key: value}
    got = problems_of(d)
    assert len(got) == 1 and got[0][0] == f"control.velocity_limits.{key}"
    assert got[0][1].endswith(f"at most {most}"), got


def test_a_goto_speed_beyond_the_limits_is_refused():
    d = base()
    d["control"]["velocity_limits"] = {"max_horizontal_m_s": 2.0}
    d.setdefault("runtime", {})["goto_speed_m_s"] = 3.0
    assert problems_of(d) == [(
        "runtime.goto_speed_m_s", "3 m/s to the start positions is beyond "
        "control.velocity_limits.max_horizontal_m_s = 2 m/s: at most 2")]


def test_more_than_ten_px4_sitl_instances_on_one_machine_are_refused():
    """PX4 SITL sends the onboard link of instances 9 and up to one port (14549): the fleet's
    agents could not each have their vehicle. The mock gives each its own port."""
    d = base()
    d["vehicles"] = {"backend": "px4_sitl", "first_instance": 5}  # 7 agents: instances 5..11
    got = problems_of(d)
    assert [p for p, _ in got] == ["vehicles.first_instance"]
    assert "at most 10 vehicles (instances 0..9)" in got[0][1] and "5..11" in got[0][1]
    from agents.checks import semantic_problems
    from agents.config import FleetConfig

    d["vehicles"] = {"backend": "mock", "first_instance": 5}
    assert semantic_problems(FleetConfig.model_validate(d)) == []
    # real vehicles: one serial port per companion computer, the same URL for every agent
    d["vehicles"] = {"backend": "mavlink", "url": "serial:///dev/ttyACM0:921600"}
    assert semantic_problems(FleetConfig.model_validate(d)) == []


def test_check_refuses_an_impossible_plan_with_exit_2(tmp_path: Path):
    d = base()
    d["agents"][0]["start_enu_m"] = [5, -1, -3.0]
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(d))
    p = subprocess.run([sys.executable, "-m", "gcs.cli", "check", str(bad)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2, p.stdout + p.stderr
    assert "agents[0].start_enu_m" in squash(p.stderr) and "0.25" in p.stderr


def test_px4_limits_in_the_checks_are_the_mock_models():
    from agents.checks import PX4_VEL_LIMITS_M_S
    from sitl_mock.dynamics import Px4VelocityModel

    m = Px4VelocityModel()
    assert PX4_VEL_LIMITS_M_S["max_horizontal_m_s"][0] == m.xy_vel_max_m_s
    assert PX4_VEL_LIMITS_M_S["max_up_m_s"][0] == m.z_vel_max_up_m_s
    assert PX4_VEL_LIMITS_M_S["max_down_m_s"][0] == m.z_vel_max_dn_m_s
