"""The offline simulator against the seed's Section 4, and the `gcs sim` command."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml
from conftest import CONFIGS

from agents.config import load, parse
from agents.config_live import NOISE_FLOOR_M
from gcs.sim import random_starts, simulate
from gcs.simrun import metrics_of, monte_carlo


@pytest.fixture(scope="module")
def predefined():
    cfg = load(CONFIGS / "paper_predefined.yaml")
    r = simulate(cfg)
    return cfg, r, metrics_of(cfg, r)


def test_paper_predefined_reaches_the_formation_by_tf(predefined) -> None:
    cfg, _r, m = predefined
    assert m["convergence_time_s"] is not None
    assert m["convergence_time_s"] <= cfg.control.predefined.tf_s
    assert m["collisions"] == []
    assert m["deadlocked"] is False
    assert m["avoidance_activations"] >= 2  # it really avoids (columns and each other)


def test_paper_predefined_velocities_start_at_zero_and_return_to_zero_at_tf(predefined) -> None:
    """The seed's Fig. 8: null velocities at t = 0, smooth, back to ~0 at t_f."""
    cfg, r, _ = predefined
    speed = np.linalg.norm(r.u, axis=2)
    assert speed[0].max() == pytest.approx(0.0, abs=1e-12)
    k_tf = int(np.argmin(np.abs(r.t - cfg.control.predefined.tf_s)))
    assert speed[k_tf].max() < 0.05 * speed.max()
    assert speed[r.t > cfg.control.predefined.tf_s + 0.5].max() < 0.05
    assert speed[-1].max() < 1e-3


def test_paper_predefined_z_consensus_is_the_initial_average(predefined) -> None:
    """The seed's Fig. 6d: q_vz* = 2.20, the average of the initial virtual positions (36).

    (32) preserves the average exactly; only avoidance moves it (agent–agent avoidance has
    vertical components through the ellipsoid), here by a few centimetres.
    """
    _cfg, r, m = predefined
    z0 = float(r.q_v[0, :, 2].mean())
    assert z0 == pytest.approx(2.20, abs=1e-9)
    assert m["consensus_point_m"][2] == pytest.approx(2.20, abs=0.05)


def test_without_obstacles_the_consensus_point_is_exactly_the_average() -> None:
    data = yaml.safe_load((CONFIGS / "paper_predefined.yaml").read_text())
    data["obstacles"] = []
    data["control"]["sensing_range_m"] = 0.01  # nobody sees anybody: no avoidance at all
    cfg = parse(data)
    r = simulate(cfg)
    m = metrics_of(cfg, r)
    np.testing.assert_allclose(m["consensus_point_m"], r.q_v[0].mean(axis=0), atol=1e-9)
    assert m["formation_error_at_tf_m"] < 1e-3 * m["formation_error_initial_m"]
    assert m["avoidance_activations"] == 0


def test_paper_finite_converges_in_finite_time_about_the_seeds() -> None:
    cfg = load(CONFIGS / "paper_finite.yaml")
    m = metrics_of(cfg, simulate(cfg))
    # the seed: "around 5 seconds" (read off its Fig. 3); to within 5 cm it takes ~6 s here
    assert 4.0 <= m["convergence_time_s"] <= 7.5
    assert m["collisions"] == []
    assert m["formation_error_final_m"] < 1e-3


@pytest.mark.parametrize("name", ["paper_irregular", "lab_triangle"])
def test_other_seed_scenarios_converge_without_collisions(name: str) -> None:
    cfg = load(CONFIGS / f"{name}.yaml")
    r = simulate(cfg)
    m = metrics_of(cfg, r)
    assert m["convergence_time_s"] is not None, m["formation_error_final_m"]
    assert m["collisions"] == []
    assert m["avoidance_activations"] >= 1
    if name == "paper_irregular":  # planar: avoidance of tall prisms never leaves the plane
        np.testing.assert_allclose(r.q[:, :, 2], 2.0, atol=1e-9)
        assert m["convergence_time_s"] <= cfg.control.predefined.tf_s
    if name == "lab_triangle":  # the hovering agent does not move; the speed limit holds
        i = cfg.ids.index(1)
        np.testing.assert_allclose(r.q[:, i], np.broadcast_to(r.q[0, i], r.q[:, i].shape),
                                   atol=1e-9)
        assert np.linalg.norm(r.u, axis=2).max() <= 0.5 + 1e-9


def test_seed_gains_do_not_converge_on_px4_dynamics_at_50_hz() -> None:
    """docs/px4-response.md: on PX4's measured velocity response the seed's k_f = 20 at 50 Hz
    is a limit cycle; k_f = 1 with t_f = 20 s (the seed's own flight experiments) gets within
    decimetres."""
    data = yaml.safe_load((CONFIGS / "paper_predefined.yaml").read_text())
    data["obstacles"] = []
    data["control"]["rate_hz"] = 50
    data["simulation"]["dt_s"] = 0.005
    seed_gains = parse(data)
    m = metrics_of(seed_gains, simulate(seed_gains, dynamics="px4", duration_s=10.0))
    assert m["convergence_time_s"] is None
    assert m["formation_error_final_m"] > 0.5
    data["control"]["predefined"] = {"k_f": 1.0, "tf_s": 20.0}
    slow = parse(data)
    m2 = metrics_of(slow, simulate(slow, dynamics="px4", duration_s=24.0))
    assert m2["formation_error_at_tf_m"] < 0.3
    assert m2["formation_error_final_m"] < m["formation_error_final_m"] / 5


def test_every_dynamics_model_runs_the_paper_config() -> None:
    cfg = load(CONFIGS / "paper_predefined.yaml")
    for dyn in ("ideal", "first-order", "px4"):
        r = simulate(cfg, dynamics=dyn, duration_s=1.0)
        assert r.dynamics == dyn
        assert np.all(np.isfinite(r.q)) and np.all(np.isfinite(r.u))


def test_random_starts_are_reproducible_and_collision_free() -> None:
    cfg = load(CONFIGS / "paper_predefined.yaml")
    a, b = random_starts(cfg, 7), random_starts(cfg, 7)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, random_starts(cfg, 8))
    box = cfg.simulation.start_box
    assert np.all(a >= box.min_enu_m) and np.all(a <= box.max_enu_m)
    d = np.linalg.norm(a[:, None] - a[None], axis=2) + np.eye(len(a)) * 9
    assert d.min() > 0.5


def test_monte_carlo_counts_and_replays(tmp_path) -> None:
    cfg = load(CONFIGS / "paper_predefined.yaml")
    mc = monte_carlo(cfg, runs=4, seed=100, jobs=2)
    assert mc["runs"] == 4
    assert mc["converged"] + len([r for r in mc["per_run"]
                                  if r["convergence_time_s"] is None]) == 4
    assert 0.0 <= mc["convergence_rate"] <= 1.0
    assert [r["seed"] for r in mc["per_run"]] == [100, 101, 102, 103]
    # a run replays exactly from its seed
    one = mc["per_run"][2]
    again = metrics_of(cfg, simulate(cfg, starts_enu_m=random_starts(cfg, one["seed"])))
    assert again["convergence_time_s"] == one["convergence_time_s"]
    assert again["formation_error_final_m"] == pytest.approx(one["formation_error_final_m"])


def _gcs(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs.cli", *args], capture_output=True,
                          text=True, timeout=300)


def test_gcs_sim_writes_metrics_trajectory_and_figures(tmp_path) -> None:
    out = tmp_path / "run"
    p = _gcs("sim", str(CONFIGS / "paper_predefined.yaml"), "--out", str(out))
    assert p.returncode == 0, p.stderr
    m = json.loads((out / "metrics.json").read_text())
    for key in ("law", "agents", "tf_s", "duration_s", "tolerance_m", "formation_error_initial_m",
                "formation_error_at_tf_m", "formation_error_final_m", "convergence_time_s",
                "consensus_point_m", "min_agent_distance_m", "min_obstacle_clearance_m",
                "collisions", "max_speed_m_s", "max_accel_m_s2", "avoidance_activations",
                "deadlocked"):
        assert key in m, key
    assert m["agents"] == 7 and m["law"] == "predefined"
    traj = np.load(out / "trajectory.npz")
    assert traj["q"].shape[1:] == (7, 3) and traj["h"].shape[1] == 7
    for png in ("trajectories_3d", "trajectories_top", "virtual_agents", "velocities",
                "formation_error", "transition"):
        assert (out / f"{png}.png").stat().st_size > 10_000
    assert "convergence time" in p.stdout


@pytest.mark.slow
def test_gcs_sim_monte_carlo_and_replay_commands(tmp_path) -> None:
    p = _gcs("sim", str(CONFIGS / "paper_predefined.yaml"), "--out", str(tmp_path),
             "--monte-carlo", "6", "--seed", "40", "--jobs", "2")
    assert p.returncode == 0, p.stderr
    mc = json.loads((tmp_path / "montecarlo.json").read_text())
    assert mc["runs"] == 6 and len(mc["per_run"]) == 6
    seed = mc["per_run"][0]["seed"]
    p = _gcs("sim", str(CONFIGS / "paper_predefined.yaml"), "--out", str(tmp_path / "one"),
             "--random-start", str(seed), "--no-figures")
    assert p.returncode == 0, p.stderr
    m = json.loads((tmp_path / "one" / "metrics.json").read_text())
    assert m["random_start_seed"] == seed
    assert m["convergence_time_s"] == mc["per_run"][0]["convergence_time_s"]


def test_gcs_sim_rejects_a_bad_config_with_its_path(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    data = yaml.safe_load((CONFIGS / "paper_predefined.yaml").read_text())
    data["graph"]["edges"].append([1, 99])
    bad.write_text(yaml.safe_dump(data))
    p = _gcs("sim", str(bad), "--out", str(tmp_path / "o"))
    assert p.returncode == 2
    assert "graph.edges[9]" in p.stderr and "agent 99 is not in agents" in p.stderr


def test_kd_tree_neighbour_search_matches_all_pairs(monkeypatch) -> None:
    """Large fleets find nearby agents with a k-d tree; on a fleet where both apply, the
    trajectories agree with the all-pairs search."""
    import gcs.sim as sim_mod
    from bench.sim_speed import big_fleet

    cfg = parse(big_fleet(60, seed=3))
    monkeypatch.setattr(sim_mod, "ALL_PAIRS_MAX_N", 1000)
    ref = sim_mod.simulate(cfg, duration_s=1.5)
    monkeypatch.setattr(sim_mod, "ALL_PAIRS_MAX_N", 10)
    tree = sim_mod.simulate(cfg, duration_s=1.5)
    assert np.count_nonzero(ref.h.max(axis=0) > 0) >= 5  # avoidance really happens
    np.testing.assert_allclose(tree.q, ref.q, atol=1e-9)


def _live_world(**control) -> dict:
    data = yaml.safe_load((CONFIGS / "paper_predefined_live.yaml").read_text())
    data["control"].update(control)
    return data


def test_estimate_noise_is_seeded_and_the_formation_is_judged_on_what_the_vehicles_report():
    cfg = parse(_live_world())
    a = simulate(cfg, noise_seed=3, duration_s=6.0, dynamics="px4")
    b = simulate(cfg, noise_seed=3, duration_s=6.0, dynamics="px4")
    c = simulate(cfg, noise_seed=4, duration_s=6.0, dynamics="px4")
    np.testing.assert_array_equal(a.q, b.q)
    assert not np.allclose(a.q, c.q)
    off = np.linalg.norm(a.q_est - a.q, axis=2)  # the estimate errors, PX4 SIH's size
    assert 0.05 < np.median(off) < 0.8
    assert simulate(cfg, duration_s=0.5).q_est is None
    m = metrics_of(cfg, a)
    assert m["tolerance_m"] == cfg.vehicles.live_tolerance_m(cfg.simulation.tolerance_m, True) \
        == NOISE_FLOOR_M
    # a live mock fleet with its noise on is judged alike
    noisy = cfg.vehicles.model_copy(update={"mock_noise_seed": 1})
    assert noisy.live_tolerance_m(0.05) == NOISE_FLOOR_M > cfg.vehicles.live_tolerance_m(0.05)
    true_err = np.linalg.norm(a.q_v[-1] - a.q_v[-1].mean(axis=0), axis=1).max()
    assert m["formation_error_true_final_m"] == pytest.approx(true_err)
    seen = a.q_est[-1] + a.offsets
    assert m["formation_error_final_m"] == pytest.approx(
        np.linalg.norm(seen - seen.mean(axis=0), axis=1).max())


def test_lookahead_starts_avoiding_before_the_security_distance_on_px4_dynamics() -> None:
    """A vehicle that lags its command overshoots into the security distance; judging the
    obstacles 0.3 s ahead brakes earlier: more separation, and the formation reached (in the
    live world without it, measured: not within 26 s, closest approach 0.94 m)."""
    ms = {}
    for ahead in (0.0, 0.3):
        cfg = parse(_live_world(lookahead_s=ahead, avoidance="seed", clear_slots=False))
        ms[ahead] = metrics_of(cfg, simulate(cfg, dynamics="px4"))
    assert all(m["collisions"] == [] for m in ms.values())
    assert ms[0.3]["convergence_time_s"] is not None, ms[0.3]
    assert ms[0.3]["min_agent_distance_m"] > ms[0.0]["min_agent_distance_m"] + 0.1, ms
    assert ms[0.3]["min_obstacle_clearance_m"] > ms[0.0]["min_obstacle_clearance_m"], ms


def test_gcs_sim_noise_monte_carlo_from_the_config_start_and_its_replay(tmp_path) -> None:
    cfg = str(CONFIGS / "triangle_live.yaml")
    p = _gcs("sim", cfg, "--out", str(tmp_path), "--monte-carlo", "2", "--seed", "5",
             "--noise", "--keep-start", "--jobs", "2")
    assert p.returncode == 0, p.stderr
    mc = json.loads((tmp_path / "montecarlo.json").read_text())
    assert mc["noise"] is True and mc["starts"] == "config" and mc["runs"] == 2
    p = _gcs("sim", cfg, "--out", str(tmp_path / "one"), "--noise-seed", "5", "--no-figures")
    assert p.returncode == 0, p.stderr
    m = json.loads((tmp_path / "one" / "metrics.json").read_text())
    assert m["noise_seed"] == 5 and m["dynamics"].endswith("+noise")
    # judged as a live run with the mock's noise is: at the noisy vehicles' 0.4 m floor
    assert m["tolerance_m"] == NOISE_FLOOR_M == 0.4
    assert m["convergence_time_s"] == mc["per_run"][0]["convergence_time_s"]
    p = _gcs("sim", cfg, "--out", str(tmp_path / "bad"), "--monte-carlo", "2", "--keep-start")
    assert p.returncode == 2 and "keep_start without noise or stress" in p.stdout + p.stderr


def _seed_scheme():
    """The live config with the seed's avoidance (and no shift of its point)."""
    return parse(_live_world(avoidance="seed", clear_slots=False))


def _stressed(cfg, delay: str, seed: int, degrade: bool) -> dict:
    """30 s of the config with 30 % of its periods 0.3 s late and neighbour data `delay` old."""
    from gcs.sim import Stress

    return metrics_of(cfg, simulate(cfg, duration_s=30.0,
                                    stress=Stress.parse("0.3:0.3", delay, degrade, seed=seed)))


def test_a_loaded_machines_timing_slows_the_formation_and_never_collides() -> None:
    """`gcs sim --late 0.3:0.3 --delay uniform:0.1:0.45` (issue 11): 30 % of the control periods
    300 ms late, neighbour data 0.1-0.45 s old (within the 0.5 s neighbour timeout). With the
    agents' degradation the formation is slowed and no body touches another or a column; with
    the seed's scheme and fixed gains the same timing (same draws) drives agents into each
    other and into a column. (The config's barriers with fixed gains: no contact here, closest
    0.89 m; the next test's older data is where they need the degradation too.)"""
    safe = _stressed(load(CONFIGS / "paper_predefined_live.yaml"), "uniform:0.1:0.45", 0, True)
    fixed = _stressed(_seed_scheme(), "uniform:0.1:0.45", 0, False)
    assert safe["collisions"] == [], safe["collisions"]
    assert safe["min_obstacle_clearance_m"] > 0.2 and safe["min_agent_distance_m"] > 0.6
    assert safe["formation_error_final_m"] < safe["formation_error_initial_m"]
    assert fixed["collisions"], "the seed's fixed gains were expected to collide here"
    assert fixed["min_agent_distance_m"] < safe["min_agent_distance_m"]


@pytest.mark.parametrize("delay,seed", [("uniform:0.2:0.8", 0), ("uniform:0.2:0.8", 3),
                                        ("exp:0.3", 1)])
def test_data_older_than_the_neighbour_timeout_caps_the_speed_and_never_collides(
        delay: str, seed: int) -> None:
    """Neighbour data 0.2-0.8 s old (often past the 0.5 s timeout, so the formation pauses and
    resumes) or exponentially distributed: the degradation of the gain alone let two agents
    touch here (0.155 m at 21.6 s, uniform:0.2:0.8, seed 0); the speed cap on stale data
    (`age_speed_cap`, avoidance included) keeps every body apart, and the formation still
    closes in; without any degradation the same draws collide, with the seed's scheme and
    (uniform:0.2:0.8, measured: 0.28 and 0.41 m) with the config's barriers, which then judge
    stale positions."""
    safe = _stressed(load(CONFIGS / "paper_predefined_live.yaml"), delay, seed, True)
    fixed = _stressed(_seed_scheme(), delay, seed, False)
    assert safe["collisions"] == [], safe["collisions"]
    assert safe["min_agent_distance_m"] > 0.9 and safe["min_obstacle_clearance_m"] > 0.2
    assert safe["formation_error_final_m"] < 0.9 * safe["formation_error_initial_m"]
    assert fixed["collisions"] and fixed["min_agent_distance_m"] < 0.5


def test_the_stale_data_speed_cap() -> None:
    """`age_speed_cap` = margin / (2 · age beyond nominal), none at nominal age; the ages that
    count are of agents that could be within sensing range, a silent one counting at most
    its drift time and not at all once it must be holding; the envelope drops at once and
    recovers at 1 s per s."""
    from agents.assemble import control_params
    from agents.formation import (
        HELD_AFTER_S,
        NOMINAL_DATA_AGE_S,
        StaleGuard,
        age_speed_cap,
        avoidance_margin,
        stale_excess_age,
    )

    assert np.isinf(age_speed_cap(0.0, 0.5))
    assert age_speed_cap(0.5, 0.5) == pytest.approx(0.5)
    cfg = load(CONFIGS / "paper_predefined_live.yaml")
    # ellipsoid 0.8 m, security 1.6: avoidance starts at 0.8·sqrt(1 + 1.6²); bodies 0.25 m
    assert avoidance_margin(cfg) == pytest.approx(0.5 * (0.8 * np.sqrt(1 + 1.6**2) - 0.5))
    pos = np.zeros((1, 3))
    others = np.array([[[2.0, 0, 0], [20.0, 0, 0], [1.0, 0, 0], [0, 1.5, 0]]])
    ages = np.array([[0.3, 0.9, 0.05, HELD_AFTER_S + 1]])
    # the far one (20 m) is out of reach even 0.9 s old at 3 m/s: 3 + 2·3·0.9 = 8.4 m
    got = stale_excess_age(pos, others, ages, 3.0, 3.0)
    assert got[0] == pytest.approx(0.3 - NOMINAL_DATA_AGE_S)
    assert stale_excess_age(pos, others, ages, 3.0, 12.0)[0] == pytest.approx(
        0.9 - NOMINAL_DATA_AGE_S)  # at 12 m/s it could be here
    silent = stale_excess_age(pos, others[:, 3:], np.array([[2.0]]), 3.0, 3.0, drift_s=1.0)
    assert silent[0] == pytest.approx(1.0 - NOMINAL_DATA_AGE_S)
    # the guard holds the age's peak and lets it down at 1 s per s
    guard = StaleGuard.of(cfg, control_params(cfg), 1.0)
    near = np.array([[[1.0, 0, 0]]])
    held, cap = guard.step(pos, near, np.array([[0.6]]), np.zeros(1), 0.02)
    assert held[0] == pytest.approx(0.5) and cap[0] == pytest.approx(guard.margin_m / 1.0)
    held, cap = guard.step(pos, near, np.array([[0.05]]), held, 0.1)
    assert held[0] == pytest.approx(0.4)
    held, cap = guard.step(pos, near, np.array([[0.05]]), held, 1.0)
    assert held[0] == 0.0 and np.isinf(cap[0])
    # a silent agent stops counting after HELD_AFTER_S only if its vehicle holds: with the
    # vehicle's own failsafe (offboard_loss: keep, PX4's RTL) it always counts
    silent = np.array([[HELD_AFTER_S + 2.0]])
    assert guard.step(pos, near, silent, np.zeros(1), 0.02)[0][0] == 0.0
    keep = cfg.model_copy(update={"vehicles": cfg.vehicles.model_copy(
        update={"offboard_loss": "keep"})})
    kept = StaleGuard.of(keep, control_params(keep), 1.0)
    assert kept.step(pos, near, silent, np.zeros(1), 0.02)[0][0] == pytest.approx(
        1.0 - NOMINAL_DATA_AGE_S)


def test_stress_arguments_are_checked() -> None:
    from gcs.sim import Stress

    s = Stress.parse("0.25:0.2", "exp:0.3", True, 4)
    assert (s.late_p, s.late_s, s.delay, s.seed) == (0.25, 0.2, ("exp", 0.3), 4)
    for late, delay in (("1.5:0.1", None), ("0.1:-1", None), (None, "gauss:1"),
                        (None, "uniform:0.1"), (None, "fixed:-0.2")):
        with pytest.raises(ValueError):
            Stress.parse(late, delay, True, 0)
    ages = Stress(delay=("uniform", 0.1, 0.3)).ages(np.random.default_rng(0), (50, 50))
    assert 0.1 <= ages.min() and ages.max() <= 0.3


def test_jitter_stretches_each_period_up_to_its_factor_and_is_checked() -> None:
    """`--jitter 3`: each control period lasts between 1 and 3 nominal periods, drawn uniformly;
    without jitter the draws are those of the late-only stress (same seed, same faults)."""
    from gcs.sim import Stress

    rng = np.random.default_rng(7)
    s = Stress.parse(None, None, True, 0, jitter=3.0)
    lengths = np.array([s.next_start(rng, 0.0, 0.04) for _ in range(4000)])
    assert lengths.min() >= 0.04 and lengths.max() <= 0.12 + 1e-12
    assert abs(lengths.mean() - 0.08) < 0.002  # uniform on [1, 3] periods: mean 2
    late = Stress.parse("0.5:0.2", None, True, 0)
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    got = [late.next_start(a, 0.0, 0.04) for _ in range(200)]
    want = [0.04 + (0.2 if b.random() < 0.5 else 0.0) for _ in range(200)]
    assert got == want
    for bad in (0.5, 11.0):
        with pytest.raises(ValueError, match="--jitter"):
            Stress.parse(None, None, True, 0, jitter=bad)


def test_a_stressed_monte_carlo_replays_from_its_printed_command(tmp_path) -> None:
    """`gcs sim --monte-carlo N --jitter F --late P:S --duration D`: every run is stressed
    (each with its own draws, `--stress-seed` + its seed) for D seconds, the study says so, and
    the replay command it prints gives that run's metrics again."""
    cfg = str(CONFIGS / "paper_predefined_live.yaml")
    p = _gcs("sim", cfg, "--out", str(tmp_path), "--monte-carlo", "2", "--seed", "3",
             "--jitter", "3", "--late", "0.2:0.1", "--stress-seed", "10", "--duration", "12",
             "--jobs", "2")
    assert p.returncode == 0, p.stderr
    mc = json.loads((tmp_path / "montecarlo.json").read_text())
    assert mc["stress"]["jitter"] == 3.0 and mc["stress"]["late_p"] == 0.2
    assert mc["duration_s"] == 12.0
    plain = monte_carlo(load(cfg), runs=2, seed=3, duration_s=12.0)
    assert [r["formation_error_final_m"] for r in plain["per_run"]] != \
        [r["formation_error_final_m"] for r in mc["per_run"]]
    # 12 s is short of t_f = 20 s: no run converges, and the table prints the first's replay
    line = " ".join(p.stdout.split())  # rich wraps the command over lines
    assert "replay a failure: gcs sim " in line, p.stdout[-800:]
    cmd = line.split("replay a failure: gcs sim ")[1].split(" --out DIR")[0].split()
    assert "--jitter" in cmd and "--stress-seed" in cmd
    seed = int(cmd[cmd.index("--random-start") + 1])
    p = _gcs("sim", *cmd, "--out", str(tmp_path / "one"), "--no-figures")
    assert p.returncode == 0, p.stderr
    m = json.loads((tmp_path / "one" / "metrics.json").read_text())
    run = next(r for r in mc["per_run"] if r["seed"] == seed)
    assert m["formation_error_final_m"] == pytest.approx(run["formation_error_final_m"])
    assert m["min_agent_distance_m"] == pytest.approx(run["min_agent_distance_m"])


def test_switching_counts_chatter_per_encounter() -> None:
    from gcs.metrics import switching

    t = np.arange(0.0, 10.0, 0.1)
    on = np.zeros((t.size, 3), bool)
    on[10:30, 0] = True  # one clean encounter
    on[50:52, 1] = on[53:55, 1] = on[56:58, 1] = True  # one encounter that chatters: 3 ons
    on[80:85, 1] = True  # a second encounter of agent 1, 2.3 s later
    assert switching(t, on) == (5, 3)
    assert switching(t, np.zeros((t.size, 2), bool)) == (0, 0)


def test_random_graphs_are_connected_seeded_and_of_the_asked_size() -> None:
    """`simulation.random_graph_edges`: each random start draws its own connected graph of
    that many edges (configs/dense_world.yaml: 20 agents, 40 edges), the same for the same
    seed; the config's own graph otherwise."""
    from agents.assemble import graph_adjacency
    from agents.checks import semantic_problems
    from agents.control.graph import laplacian_spectrum
    from gcs.sim import random_graph

    cfg = load(CONFIGS / "dense_world.yaml")
    graphs = []
    for seed in range(12):
        g = random_graph(cfg, seed)
        edges = {tuple(sorted(e[:2])) for e in g.graph.edges}
        assert len(edges) == len(g.graph.edges) == 40
        assert all(a != b and {a, b} <= set(cfg.ids) for a, b in edges)
        lam = laplacian_spectrum(graph_adjacency(g))
        assert lam[1] > 1e-9  # connected: λ₂ > 0
        assert random_graph(cfg, seed).graph.edges == g.graph.edges
        graphs.append(edges)
    assert len({frozenset(e) for e in graphs}) == 12
    plain = load(CONFIGS / "paper_predefined.yaml")
    assert random_graph(plain, 3) is plain
    bad = cfg.model_copy(update={"simulation": cfg.simulation.model_copy(
        update={"random_graph_edges": 500})})
    assert [p for p, _ in semantic_problems(bad)] == ["simulation.random_graph_edges"]


def test_blocked_slots_counts_slots_inside_an_obstacles_security_distance() -> None:
    """`blocked_slots`: the slots (end consensus point − v_i) within the security distance of
    an obstacle, the reason most runs that neither collide nor stall miss the tolerance."""
    from gcs.simrun import blocked_slots
    from gcs.trajectory import SimResult

    cfg = load(CONFIGS / "paper_predefined.yaml")  # columns at (4,6), (6,2), ...; R = 0.5
    offsets = cfg.offsets_enu_m()
    n = len(cfg.agents)

    def ending_at(consensus):
        qv = np.broadcast_to(np.asarray(consensus, float), (1, n, 3)).copy()
        return SimResult(t=np.zeros(1), q=qv - offsets, v=np.zeros((1, n, 3)),
                         u=np.zeros((1, n, 3)), q_v=qv, h=np.zeros((1, n)),
                         ids=np.array(cfg.ids), offsets=offsets, dynamics="ideal")

    # agent 7's slot (consensus − (0, 0, 1)) and 6's are on the column axis at (6, 2): inside
    assert blocked_slots(cfg, ending_at([6.0, 2.0, 2.5])) >= 2
    assert blocked_slots(cfg, ending_at([20.0, 20.0, 2.5])) == 0


def test_replay_flags_keep_every_stress_exactly_and_chatter_gaps_count_off_time() -> None:
    from gcs.metrics import switching
    from gcs.sim import Stress
    from gcs.simcmd import _stress_flags

    plain = Stress.parse(None, None, True, 2, jitter=1.0).describe()  # still the stressed path
    assert _stress_flags(plain, 3) == " --jitter 1.0 --stress-seed 5"
    odd = Stress.parse("0.123456789:0.3", "uniform:0.1:0.4567891", False, 0,
                       jitter=1.2345678).describe()
    flags = _stress_flags(odd, 1).split()
    assert flags[flags.index("--jitter") + 1] == "1.2345678"
    assert flags[flags.index("--late") + 1] == "0.123456789:0.3"
    assert "--no-degrade" in flags
    # 24 samples off at 50 Hz (0.48 s): one encounter; 25 (0.50 s): two
    t = np.arange(0.0, 3.0, 0.02)
    on = np.zeros((t.size, 2), bool)
    on[0:10, 0] = on[34:40, 0] = True
    on[0:10, 1] = on[35:40, 1] = True
    assert switching(t, on[:, :1]) == (2, 1)
    assert switching(t, on[:, 1:]) == (2, 2)


def test_gcs_sim_refuses_options_of_the_other_kind_of_run(tmp_path) -> None:
    cfg = str(CONFIGS / "paper_predefined.yaml")
    for args in (("--monte-carlo", "2", "--random-start", "1"),
                 ("--monte-carlo", "2", "--noise-seed", "1"), ("--noise",), ("--keep-start",),
                 ("--seed", "4"), ("--jitter", "0")):
        p = _gcs("sim", cfg, "--out", str(tmp_path / "x"), "--no-figures", *args)
        assert p.returncode == 2, (args, p.stdout[-500:])
