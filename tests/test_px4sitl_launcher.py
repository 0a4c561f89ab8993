"""`gcs px4-sitl`'s mechanics without PX4: a stand-in `px4` executable (a shell script that
prints what PX4 prints when ready) checks the working directories, the environment each
instance gets, waiting for ready, naming an instance that dies, and stopping by pid only.
The real thing is flown by the `px4`-marked tests."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import CONFIGS

from agents.config import load
from agents.frames import geodetic_to_enu
from gcs import px4sitl


def fake_build(tmp: Path, body: str) -> Path:
    bin_dir = tmp / "build" / "px4_sitl_default" / "bin"
    bin_dir.mkdir(parents=True)
    (tmp / "build" / "px4_sitl_default" / "etc" / "init.d-posix").mkdir(parents=True)
    (tmp / "build" / "px4_sitl_default" / "etc" / "init.d-posix" / "rcS").write_text("")
    exe = bin_dir / "px4"
    exe.write_text("#!/bin/sh\n" + body)
    exe.chmod(exe.stat().st_mode | stat.S_IEXEC)
    return exe


READY = ('env | grep "^PX4_" > env.txt; echo "args $*" >> env.txt; '
         'echo "INFO  [commander] Ready for takeoff!"; sleep 60\n')


def test_no_build_given_says_what_to_set(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.delenv("PX4_BIN", raising=False)
    monkeypatch.delenv("PX4_DIR", raising=False)
    with pytest.raises(px4sitl.Px4Error, match="PX4_BIN"):
        px4sitl.Px4Build.find()
    with pytest.raises(px4sitl.Px4Error, match="not an executable"):
        px4sitl.Px4Build.find(str(tmp_path / "nope"))


def test_start_waits_for_ready_gives_each_its_home_and_stops_by_pid(tmp_path: Path) -> None:
    exe = fake_build(tmp_path / "px4", READY)
    cfg = load(CONFIGS / "px4_sitl.yaml")
    work = tmp_path / "work"
    rows = px4sitl.start(3, work, cfg=cfg, px4_bin=str(exe), timeout_s=20)
    try:
        assert [r["instance"] for r in rows] == [0, 1, 2]
        assert [r["sysid"] for r in rows] == [1, 2, 3]
        assert [r["offboard_port"] for r in rows] == [14540, 14541, 14542]
        assert all(r["running"] for r in px4sitl.status(work))
        d = cfg.fleet.datum
        for k in range(3):
            env = dict(line.split("=", 1) for line in
                       (work / str(k) / "env.txt").read_text().splitlines() if "=" in line)
            assert env["PX4_SYS_AUTOSTART"] == "10040" and env["PX4_SIMULATOR"] == "sihsim"
            assert env["PX4_SIM_MODEL"] == "sihsim_quadx"
            home = geodetic_to_enu(float(env["PX4_HOME_LAT"]), float(env["PX4_HOME_LON"]),
                                   float(env["PX4_HOME_ALT"]), d.lat_deg, d.lon_deg, d.alt_m)
            # under agent k's start, on the ground
            assert np.allclose(home, [*cfg.agents[k].start_enu_m[:2], 0.0], atol=0.01)
            assert f"-i {k} -d " in (work / str(k) / "env.txt").read_text()
        with pytest.raises(px4sitl.Px4Error, match="still running"):
            px4sitl.start(1, work, px4_bin=str(exe))
    finally:
        assert px4sitl.stop(work) == 3
    assert not any(r["running"] for r in px4sitl.status(work))


def test_an_instance_that_dies_is_named_and_the_rest_stopped(tmp_path: Path) -> None:
    exe = fake_build(tmp_path / "px4", 'if [ "$2" = 1 ]; then echo "ERROR boom"; exit 3; fi\n'
                     + READY)
    with pytest.raises(px4sitl.Px4Error, match="instance 1 exited"):
        px4sitl.start(3, tmp_path / "w", px4_bin=str(exe), timeout_s=20)
    assert not any(r["running"] for r in px4sitl.status(tmp_path / "w"))


def test_stop_never_signals_a_pid_that_is_no_longer_its_px4(tmp_path: Path) -> None:
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"],
                             start_new_session=True)
    try:
        work = tmp_path / "w"
        work.mkdir()
        (work / "pids.json").write_text(json.dumps([{
            "instance": 0, "pid": other.pid, "sysid": 1, "dir": str(work / "0"),
            "offboard_port": 14540, "gcs_port": 14550, "home": [0, 0, 0],
            "binary": "/opt/px4/bin/px4"}]))
        assert px4sitl.stop(work, timeout_s=1) == 0
        assert other.poll() is None  # a recycled pid: left alone
    finally:
        os.killpg(other.pid, 9)
        other.wait()


def test_cli_start_without_a_build_fails_clearly(monkeypatch, capsys) -> None:
    from gcs.cli import main

    monkeypatch.delenv("PX4_BIN", raising=False)
    monkeypatch.delenv("PX4_DIR", raising=False)
    assert main(["px4-sitl", "start", "2", "--workdir", "/tmp/never-started"]) == 1


def test_cli_start_refuses_homes_that_would_touch(tmp_path: Path, capsys) -> None:
    """`--config` puts each instance's home below its agent's start: two starts 0.30 m apart
    across (2 m apart in height) would stand two vehicles in contact; nothing is started."""
    import yaml

    from gcs.cli import main

    data = yaml.safe_load((CONFIGS / "px4_sitl.yaml").read_text())
    x, y, z = data["agents"][0]["start_enu_m"]
    data["agents"][1]["start_enu_m"] = [x + 0.3, y, z + 2.0]
    config = tmp_path / "touch.yaml"
    config.write_text(yaml.safe_dump(data, sort_keys=False))
    work = tmp_path / "work"
    code = main(["px4-sitl", "start", "--config", str(config), "--workdir", str(work)])
    got = capsys.readouterr()
    said = " ".join((got.out + got.err).split())
    assert code == 2 and "refused: agents 1 and 2 (0.30 m)" in said, said
    assert not work.exists()
