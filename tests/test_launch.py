"""`gcs launch` end to end: real mock, agent processes, Zenoh, UDP; and its failures."""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
import yaml
from conftest import CONFIGS, ROOT

from agents.config import load
from agents.keys import load_mavlink_key

pytestmark = pytest.mark.slow


def _children_gone(pid_list: list[int]) -> bool:
    return not [p for p in pid_list if psutil.pid_exists(p) and
                psutil.Process(p).status() != psutil.STATUS_ZOMBIE]


def _launch(config: Path, out: Path, *extra: str, timeout: float = 240):
    return subprocess.run([sys.executable, "-m", "gcs.cli", "launch", str(config), "--headless",
                           "--out", str(out), "--no-figures", *extra], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def _descendants_of_run(out: Path) -> list[int]:
    """Processes started for this run (their command lines name its config)."""
    used = str(out / "config.yaml")
    return [p.pid for p in psutil.process_iter(["cmdline"])
            if used in " ".join(p.info["cmdline"] or [])]


def _check_main_command_run(out: Path, stdout: str, late_s: float | None = 2.0) -> None:
    """What the README's main command leaves: metrics, a tlog per vehicle, the landing; the
    formation within `late_s` of t_f (None: only that it formed, as the launcher's exit 0
    says, within its own wait)."""
    m = json.loads((out / "metrics.json").read_text())
    assert m["collisions"] == []
    assert m["convergence_time_s"] is not None
    if late_s is not None:
        assert m["convergence_time_s"] <= m["tf_s"] + late_s
    assert m["agents"] == 7
    for k in ("formation_error_initial_m", "formation_error_at_tf_m", "consensus_point_m",
              "min_agent_distance_m", "min_obstacle_clearance_m", "deadlocked"):
        assert k in m
    assert "convergence time" in stdout
    # a tlog per vehicle that pymavlink reads; logs; the config used
    from pymavlink import mavutil

    for sysid in range(1, 8):
        t = mavutil.mavlink_connection(str(out / "tlogs" / f"vehicle-{sysid}.tlog"))
        msg = t.recv_match(type="GLOBAL_POSITION_INT")
        assert msg is not None and msg.get_srcSystem() == sysid
    # the whole flight, landing included: agent 6's slot is 2 m above agent 7's, and PX4 lands
    # straight down, so agent 6 steps aside first; no two vehicles ever touch
    tracks = _tlog_tracks(out, 7)
    d67 = np.linalg.norm(tracks[5][-1, :2] - tracks[6][-1, :2])
    assert d67 > 0.75, d67  # 2 × 0.25 m bodies + 0.3 m, less the mock's 5 cm on the ground
    n = min(len(tr) for tr in tracks)
    q = np.stack([tr[:n] for tr in tracks], axis=1)
    gaps = np.linalg.norm(q[:, :, None] - q[:, None], axis=3) + np.eye(7) * 1e9
    assert gaps.min() > 0.5, gaps.min()
    assert (out / "logs" / "agents-1.log").stat().st_size > 0  # the one agent host
    assert yaml.safe_load((out / "config.yaml").read_text())["fleet"]["name"]
    assert _children_gone(_descendants_of_run(out))
    # the flight that metrics.json judges, kept as `gcs sim` keeps its own: the same numbers
    # come out of it; the launch drew its figures once the fleet was down, and `gcs report`
    # draws them again
    from gcs.metrics import convergence_time, formation_error
    from gcs.trajectory import load_trajectory

    cfg = load(out / "config.yaml")
    r = load_trajectory(out / "trajectory.npz")
    assert r.live and r.ids.tolist() == cfg.ids
    tol = cfg.vehicles.live_tolerance_m(cfg.simulation.tolerance_m)
    assert convergence_time(r.t, formation_error(r.q_v), tol) == \
        pytest.approx(m["convergence_time_s"], abs=0.021)
    from gcs.trajectory import FIGURES as names

    drawn = {n: (out / f"{n}.png").stat().st_size for n in names}
    assert min(drawn.values()) > 10_000, drawn
    rep = subprocess.run([sys.executable, "-m", "gcs.cli", "report", str(out), "--out",
                          str(out / "again")], capture_output=True, text=True, timeout=120,
                         cwd=ROOT)
    assert rep.returncode == 0, rep.stderr
    assert all((out / "again" / f"{n}.png").stat().st_size > 10_000 for n in names)


def _tlog_tracks(out: Path, n: int) -> list[np.ndarray]:
    """Each vehicle's GLOBAL_POSITION_INT in the fleet frame, on a common 0.1 s grid."""
    from pymavlink import mavutil

    from agents.frames import geodetic_to_enu

    d = load(out / "config.yaml").fleet.datum
    raw = []
    for sysid in range(1, n + 1):
        t = mavutil.mavlink_connection(str(out / "tlogs" / f"vehicle-{sysid}.tlog"))
        ts, ps = [], []
        while (m := t.recv_match(type="GLOBAL_POSITION_INT")) is not None:
            ts.append(m._timestamp)
            ps.append(geodetic_to_enu(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3,
                                      d.lat_deg, d.lon_deg, d.alt_m))
        raw.append((np.array(ts), np.array(ps)))
    grid = np.arange(max(r[0][0] for r in raw), min(r[0][-1] for r in raw), 0.1)
    return [np.stack([np.interp(grid, ts, ps[:, k]) for k in range(3)], axis=1)
            for ts, ps in raw]


# PX4's custom_mode: main mode in bits 16-23, sub mode in 24-31
OFFBOARD, RTL, LOITER = 6 << 16, (4 << 16) | (5 << 24), (4 << 16) | (3 << 24)


def _tlog_modes(out: Path, sysid: int) -> list[int]:
    """The custom_modes vehicle `sysid`'s HEARTBEATs reported in its tlog, each change once,
    in order."""
    from pymavlink import mavutil

    t = mavutil.mavlink_connection(str(out / "tlogs" / f"vehicle-{sysid}.tlog"))
    modes: list[int] = []
    while (m := t.recv_match(type="HEARTBEAT")) is not None:
        if m.get_srcSystem() == sysid and m.get_srcComponent() == 1 and \
                (not modes or modes[-1] != m.custom_mode):
            modes.append(m.custom_mode)
    return modes


def test_invalid_config_is_refused_before_anything_starts(tmp_path) -> None:
    data = yaml.safe_load((CONFIGS / "triangle_live.yaml").read_text())
    data["graph"]["edges"] = [[1, 2]]
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    p = _launch(bad, tmp_path / "run", timeout=60)
    assert p.returncode == 2
    assert "graph.edges" in p.stderr and "not connected" in p.stderr
    assert not (tmp_path / "run").exists()


def test_a_vehicle_that_never_becomes_healthy_is_named(tmp_path) -> None:
    data = yaml.safe_load((CONFIGS / "triangle_live.yaml").read_text())
    data["vehicles"].update({"mock_boot_time_s": 1e6, "health_timeout_s": 3.0})
    cfg = tmp_path / "slow.yaml"
    cfg.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    p = _launch(cfg, out, timeout=120)
    assert p.returncode == 1
    text = p.stderr + (out / "result.txt").read_text()
    # every vehicle is unhealthy: the first agent to time out is named (which one is a race)
    assert re.search(r"agents? [-,123]+: vehicle not healthy after 3 s", text), text
    assert _children_gone(_descendants_of_run(out))


def _start_launch(config: Path, out: Path, *extra: str, env=None,
                  figures: bool = False) -> subprocess.Popen:
    """`gcs launch` as a user runs it (the figures, drawn once the fleet is down, only when
    asked: they add seconds to every flight of the suite)."""
    return subprocess.Popen([sys.executable, "-m", "gcs.cli", "launch", str(config),
                             "--headless", "--out", str(out),
                             *([] if figures else ["--no-figures"]), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env=env)


def _long_formation(tmp_path: Path) -> Path:
    """triangle_live.yaml with t_f = 60 s: still mid-formation whenever an operator's commands
    arrive, however slowly a loaded machine starts them (each `gcs` command is a Python start
    of seconds there; at t_f = 8 s CI once found the fleet converged and landing)."""
    data = yaml.safe_load((CONFIGS / "triangle_live.yaml").read_text())
    data["control"]["predefined"]["tf_s"] = 60.0
    path = tmp_path / "triangle.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _wait_for_formation(out: Path, timeout: float = 90) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for log in (out / "logs").glob("agent*.log") if (out / "logs").exists() else []:
            if "READY -> FORMATION" in log.read_text():
                return
        time.sleep(0.5)
    raise AssertionError("the formation never started")


def test_an_agent_crash_fails_the_run_and_lands_the_rest(tmp_path) -> None:
    """One process per drone (companion computers): one dies, the others land."""
    out = tmp_path / "run"
    launcher = _start_launch(CONFIGS / "triangle_live.yaml", out, "--agent-processes", "3")
    _wait_for_formation(out)
    victim = [p for p in psutil.process_iter(["cmdline"])
              if str(out / "config.yaml") in " ".join(p.info["cmdline"] or [])
              and "--id" in (p.info["cmdline"] or []) and p.info["cmdline"][-1] == "2"]
    assert victim
    victim[0].kill()
    _, err = launcher.communicate(timeout=150)
    result = (out / "result.txt").read_text()
    assert launcher.returncode == 1
    assert "process died: agent 2" in err + result
    for i in (1, 3):
        log = (out / "logs" / f"agent-{i}.log").read_text()
        assert "LANDING -> LANDED" in log
        assert "AUTO.RTL" not in log  # landed where it was, never through a return home
    # agent 2's vehicle, holding on offboard loss, was landed by the ground over its GCS
    # link and seen disarmed there: no vehicle is left in the air
    assert "landing over the GCS link the vehicles of agents [2]" in err
    assert "not landed" not in result, result
    assert _children_gone(_descendants_of_run(out))


def test_ctrl_c_mid_formation_lands_the_fleet_and_leaves_nothing_running(tmp_path) -> None:
    out = tmp_path / "run"
    launcher = _start_launch(_long_formation(tmp_path), out)
    _wait_for_formation(out)
    time.sleep(1.0)
    # fleet commands from another terminal, on the launcher's bus: the run directory names
    # its endpoint and namespace; the plain config (no namespace) reaches nobody, and says why
    plain = subprocess.run([sys.executable, "-m", "gcs.cli", "status",
                            str(CONFIGS / "triangle_live.yaml"), "--connect",
                            (out / "zenoh_endpoint.txt").read_text().strip()],
                           capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert plain.returncode == 1 and "run directory" in plain.stderr, plain.stderr
    st = subprocess.run([sys.executable, "-m", "gcs.cli", "status", str(out)],
                        capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert st.returncode == 0, st.stderr
    assert st.stdout.count("FORMATION") == 3, st.stdout
    hold = subprocess.run([sys.executable, "-m", "gcs.cli", "hold", str(out)],
                          capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert hold.returncode == 0, hold.stdout + hold.stderr
    assert hold.stdout.count("hold ok") == 3
    launcher.send_signal(signal.SIGINT)
    _, err = launcher.communicate(timeout=120)
    assert launcher.returncode == 130, err[-2000:]
    assert "interrupted" in (out / "result.txt").read_text()
    host_log = (out / "logs" / "agents-1.log").read_text()  # one agent host for the fleet
    for i in (1, 2, 3):
        assert f"agent {i}: LANDING -> LANDED" in host_log
    assert _children_gone(_descendants_of_run(out))
    assert os.path.exists(out / "metrics.json")


def test_an_operators_hold_then_land_is_the_outcome_and_every_vehicle_is_down(tmp_path) -> None:
    """`gcs hold RUN` from another terminal mid-formation stops the mission (the launcher no
    longer waits for a formation that cannot come, and says how to go on); `gcs land RUN`
    then lands the fleet; the launcher waits until every vehicle is landed and disarmed and
    exits 3, the operator's outcome, with both commands in its result. The commands find the
    launch without its run directory (the per-user registry, `gcs.state`): `gcs hold` with no
    argument, `gcs land FLEET.yaml` by the fleet's name; once it has ended, nothing is found."""
    out = tmp_path / "run"
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}  # this test's own registry
    launcher = _start_launch(_long_formation(tmp_path), out, "--no-dashboard", env=env)
    _wait_for_formation(out)
    time.sleep(1.0)
    for cmd, where in (("hold", []), ("land", [str(CONFIGS / "triangle_live.yaml")])):
        p = subprocess.run([sys.executable, "-m", "gcs.cli", cmd, *where],
                           capture_output=True, text=True, timeout=30, cwd=ROOT, env=env)
        assert p.returncode == 0, p.stdout + p.stderr
        assert p.stdout.count(f"{cmd} ok") == 3
        time.sleep(3.0)
    _, err = launcher.communicate(timeout=150)
    gone = subprocess.run([sys.executable, "-m", "gcs.cli", "status"], capture_output=True,
                          text=True, timeout=30, cwd=ROOT, env=env)
    assert gone.returncode == 1 and "no running launch found" in gone.stderr, gone.stderr
    assert "Traceback" not in gone.stderr
    result = (out / "result.txt").read_text()
    assert launcher.returncode == 3, err[-2000:]
    assert "operator hold" in result and "operator land" in result, result
    assert "not landed" not in result
    assert "gcs land" in err  # the launcher said how to go on from the hold
    host_log = (out / "logs" / "agents-1.log").read_text()
    for i in (1, 2, 3):
        assert f"agent {i}: LANDING -> LANDED" in host_log
    assert _children_gone(_descendants_of_run(out))


def _busy() -> subprocess.Popen:
    """A process that keeps one core busy at normal priority."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def _freeze(pids: list[int], seconds: float) -> None:
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    time.sleep(seconds)
    for pid in pids:
        os.kill(pid, signal.SIGCONT)


def _pids(out: Path, what: str) -> list[int]:
    used = str(out / "config.yaml")
    return [p.pid for p in psutil.process_iter(["cmdline"])
            if used in " ".join(p.info["cmdline"] or []) and what in (p.info["cmdline"] or [])]


@pytest.mark.xdist_group("heavy")
def test_main_command_under_load_with_the_ground_and_dashboard_frozen(tmp_path) -> None:
    """The README's main command while two busy processes take both cores for the whole
    flight, the launcher is frozen (SIGSTOP) for 5 s and the dashboard for 5 s during the
    formation: it completes, no contact, no vehicle ever leaves OFFBOARD before the landing;
    and it leaves what a quiet run does (metrics, tlogs, the landing side-step)."""
    out = tmp_path / "run"
    busy = [_busy(), _busy()]
    try:
        launcher = _start_launch(CONFIGS / "paper_predefined_live.yaml", out, figures=True)
        _wait_for_formation(out, timeout=150)
        time.sleep(3.0)
        _freeze([launcher.pid], 5.0)
        time.sleep(2.0)
        _freeze(_pids(out, "dashboard"), 5.0)
        stdout, err = launcher.communicate(timeout=300)
    finally:
        for b in busy:
            b.kill()
    assert launcher.returncode == 0, (err[-3000:], (out / "result.txt").read_text())
    m = json.loads((out / "metrics.json").read_text())
    assert m["collisions"] == [] and m["offboard_losses"] == [], m
    # loaded, the agents slow their formation on purpose (late data and periods): measured
    # 20.4-20.5 s with the bench's load, 23.9 s with one more busy process beside the suite,
    # 33.6 s in a CI run whose other worker was busy too (host periods of up to 0.1 s, the
    # formation at 65-73 %): what is held here is safety and completion, within the
    # launcher's own wait (2 t_f + 10 s), not a time
    _check_main_command_run(out, stdout, late_s=None)


@pytest.mark.xdist_group("heavy")
def test_a_frozen_agent_host_is_avoided_holds_and_takes_its_vehicles_back(tmp_path) -> None:
    """Two agent hosts (agents 1, 3, 5, 7 and 2, 4, 6); the second is frozen 3 s mid-formation.
    Its vehicles hold where they are (the failsafe the agents set at connect: not PX4's RTL
    through the fleet), the other host's agents keep avoiding them, and when the host resumes
    its agents take their vehicles back (setpoints, then OFFBOARD); the formation completes
    with no contact."""
    out = tmp_path / "run"
    launcher = _start_launch(CONFIGS / "paper_predefined_live.yaml", out,
                             "--agent-processes", "2", "--no-dashboard")
    _wait_for_formation(out, timeout=150)
    time.sleep(4.0)
    victim = [p.pid for p in psutil.process_iter(["cmdline"])
              if str(out / "config.yaml") in " ".join(p.info["cmdline"] or [])
              and (p.info["cmdline"] or [])[-6:] == ["--id", "2", "--id", "4", "--id", "6"]]
    assert len(victim) == 1
    _freeze(victim, 3.0)
    _, err = launcher.communicate(timeout=240)
    log = (out / "logs" / "agents-2.log").read_text()
    assert "control loop stalled" in log and "taking it back" in log, log[-2000:]
    assert "vehicle back in OFFBOARD" in log
    assert launcher.returncode == 0, (err[-3000:], (out / "result.txt").read_text())
    m = json.loads((out / "metrics.json").read_text())
    assert m["collisions"] == [], m["collisions"]
    # only the frozen host's vehicles left OFFBOARD (the hold), each at most once
    lost = [sysid for _, sysid in m["offboard_losses"]]
    assert set(lost) <= {2, 4, 6} and len(lost) == len(set(lost)), m["offboard_losses"]
    # the frozen host's vehicles held: none ever flew PX4's RTL (which climbs and flies home
    # through the fleet). Their height alone cannot tell: agent 6's planned detour climbs to 7 m
    for sysid in (2, 4, 6):
        modes = _tlog_modes(out, sysid)
        left = [b for a, b in itertools.pairwise(modes) if a == OFFBOARD]
        assert RTL not in modes and (sysid not in lost or left[0] == LOITER), \
            (sysid, [hex(m) for m in modes])


@pytest.mark.slow
@pytest.mark.xdist_group("heavy")
def test_two_launches_of_one_config_fly_side_by_side(tmp_path) -> None:
    """Issue 11: the same config launched twice at once on one machine: each launch has its
    own ports and bus namespace, each fleet flies its own vehicles and hears only itself."""
    outs = [tmp_path / "a", tmp_path / "b"]
    procs = []
    for out in outs:
        procs.append(_start_launch(CONFIGS / "triangle_live.yaml", out, "--no-dashboard"))
        time.sleep(3.0)  # ports are picked free when a launch starts
    results = [p.communicate(timeout=240) for p in procs]
    for p, (_, err), out in zip(procs, results, outs, strict=True):
        assert p.returncode == 0, err[-3000:]
        m = json.loads((out / "metrics.json").read_text())
        assert m["collisions"] == [] and m["convergence_time_s"] is not None
    used = [yaml.safe_load((o / "config.yaml").read_text()) for o in outs]
    assert used[0]["bus"]["namespace"] != used[1]["bus"]["namespace"]
    assert used[0]["bus"]["connect"] != used[1]["bus"]["connect"]
    assert used[0]["vehicles"]["base_port"] != used[1]["vehicles"]["base_port"]
    for out in outs:  # every tlog is of this launch's own three vehicles
        assert sorted(f.name for f in (out / "tlogs").iterdir()) == \
            [f"vehicle-{i}.tlog" for i in (1, 2, 3)]
        # one agent host per launch: it hears no other host, so any beacon it received over
        # Zenoh would have come from the other launch
        totals = re.search(r"bus totals: (.*)", (out / "logs" / "agents-1.log").read_text())
        assert totals is not None
        stats = dict(kv.split("=") for kv in totals.group(1).split())
        assert stats["received"] == "0" and int(stats["published"]) > 500, stats


def test_an_agent_fault_stops_the_mission_within_2_s_and_lands_every_vehicle(tmp_path) -> None:
    """A pilot switches vehicle 2 to AUTO.LOITER from a second GCS mid-formation (DO_SET_MODE,
    signed with the vehicle's key, on its GCS link): agent 2 no longer commands it (FAULT,
    "vehicle left OFFBOARD"), and the launcher stops the mission within 2 s — the fleet's land
    command follows the fault by at most that, in the agents' own log — names the agent and the
    cause, lands every vehicle (the faulted one too, by its agent) and waits until all are
    landed and disarmed."""
    import re
    from datetime import datetime

    from pymavlink import mavutil

    out = tmp_path / "run"
    launcher = _start_launch(CONFIGS / "triangle_live.yaml", out, "--no-dashboard")
    _wait_for_formation(out)
    time.sleep(1.0)
    mock = [p.info["cmdline"] for p in psutil.process_iter(["cmdline"])
            if "sitl_mock" in " ".join(p.info["cmdline"] or [])
            and str(out / "config.yaml") in " ".join(p.info["cmdline"] or [])]
    assert len(mock) == 1
    gcs_port = int(mock[0][mock[0].index("--gcs-port") + 1])
    pilot = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_port + 1}", source_system=200,
                                       dialect="common")
    # the vehicles sign (issue 16): the pilot's GCS holds vehicle 2's key, as a field GCS would
    keys = Path(yaml.safe_load((out / "config.yaml").read_text())["security"]["keys_dir"])
    pilot.setup_signing(load_mavlink_key(keys, 2), sign_outgoing=True, link_id=1)
    for _ in range(3):  # a datagram can be lost: as a GCS does, ask again
        pilot.mav.command_long_send(2, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0)  # AUTO.LOITER
        time.sleep(0.1)
    _, err = launcher.communicate(timeout=150)
    pilot.close()
    result = (out / "result.txt").read_text()
    assert launcher.returncode == 1, err[-3000:]
    assert "agent fault agent 2: vehicle left OFFBOARD (now AUTO.LOITER)" in result, result
    assert "not landed" not in result, result
    log = (out / "logs" / "agents-1.log").read_text()

    def when(pattern: str) -> datetime:
        line = next(ln for ln in log.splitlines() if re.search(pattern, ln))
        return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")

    fault, land = when(r"agent 2: \w+ -> FAULT"), when(r"command land: ok")
    assert 0 <= (land - fault).total_seconds() <= 2.0, (fault, land)
    for i in (1, 3):
        assert f"agent {i}: LANDING -> LANDED" in log
    assert _children_gone(_descendants_of_run(out))
