"""`gcs px4-sitl start | stop | status`: N PX4 SITL instances with the SIH simulator (no Gazebo).

Uses an existing PX4 build — `--px4-bin`, or `$PX4_BIN` (the `px4` binary), or `$PX4_DIR` (a
PX4-Autopilot tree built with `make px4_sitl_default`); it never builds or downloads PX4.

Instance i runs in its own working directory `WORKDIR/<i>` (PX4 writes parameters, dataman and
ULogs there) as

    PX4_SYS_AUTOSTART=10040 PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx \\
    PX4_HOME_LAT=… PX4_HOME_LON=… PX4_HOME_ALT=… px4 -i i -d ETC

with MAVLink system id i + 1, its offboard/API link sending to 127.0.0.1:14540+i (from 14580+i;
instances from 10 on all send to 14549) and its GCS link sending to 127.0.0.1:14550. Given a
fleet file, instance `vehicles.first_instance + k` gets its home under agent k's start position
(the fleet datum's altitude is the ground), so the vehicles stand apart on the ground as the fleet
file places them; without one they stand 3 m apart along east from the datum's default.

`start` waits until every instance prints "Ready for takeoff" (a global position, home set and
the pre-arm checks passed), naming any that did not, and keeps the pids in `WORKDIR/pids.json`;
`stop` sends SIGTERM to those pids only (never `pkill px4`: other users' instances are safe),
then SIGKILL to what is left after 10 s.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from agents.frames import enu_to_geodetic

DEFAULT_DATUM = (47.397742, 8.545594, 488.0)
READY = "Ready for takeoff"
AIRFRAME = "10040"  # 10040_sihsim_quadx


class Px4Error(RuntimeError):
    """PX4 SITL cannot be started or found; the message says why and what to do."""


@dataclass(frozen=True)
class Px4Build:
    binary: Path
    etc: Path

    @staticmethod
    def find(px4_bin: str | None = None) -> Px4Build:
        src = px4_bin or os.environ.get("PX4_BIN")
        if src is None and os.environ.get("PX4_DIR"):
            src = str(Path(os.environ["PX4_DIR"]) / "build" / "px4_sitl_default" / "bin" / "px4")
        if src is None:
            raise Px4Error("no PX4 build given: set PX4_BIN to the px4 binary "
                           "(build/px4_sitl_default/bin/px4) or PX4_DIR to a PX4-Autopilot tree "
                           "built with `make px4_sitl_default`, or pass --px4-bin")
        binary = Path(src).resolve()
        if not binary.is_file() or not os.access(binary, os.X_OK):
            raise Px4Error(f"{binary} is not an executable PX4 binary")
        etc = binary.parent.parent / "etc"
        if not (etc / "init.d-posix" / "rcS").exists():
            raise Px4Error(f"{etc} has no init.d-posix/rcS: is {binary} a px4_sitl build?")
        return Px4Build(binary, etc)


def offboard_port(instance: int) -> int:
    return 14540 + min(instance, 9)


def homes(count: int, first_instance: int, cfg=None) -> list[tuple[float, float, float]]:
    """Each instance's home (lat, lon, alt) from the fleet file's starts, or 3 m apart."""
    if cfg is not None:
        d = cfg.fleet.datum
        datum = (d.lat_deg, d.lon_deg, d.alt_m)
        xy = [a.start_enu_m[:2] for a in cfg.agents[:count]]
        xy += [(3.0 * k, 0.0) for k in range(len(xy), count)]
    else:
        datum = DEFAULT_DATUM
        xy = [(3.0 * k, 0.0) for k in range(count)]
    return [tuple(float(v) for v in enu_to_geodetic([x, y, 0.0], *datum)) for x, y in xy]


def start(count: int, workdir: Path, *, first_instance: int = 0, cfg=None,
          px4_bin: str | None = None, timeout_s: float = 90.0, speed_factor: float = 1.0,
          params: dict[str, str] | None = None) -> list[dict]:
    """Start `count` instances and wait until each is ready; returns what was started."""
    build = Px4Build.find(px4_bin)
    workdir.mkdir(parents=True, exist_ok=True)
    if (workdir / "pids.json").exists() and any(_alive(r) for r in _load(workdir)):
        raise Px4Error(f"PX4 instances from {workdir} are still running: "
                       f"`gcs px4-sitl stop --workdir {workdir}` first")
    started: list[dict] = []
    procs: dict[int, subprocess.Popen] = {}
    for k, (lat, lon, alt) in enumerate(homes(count, first_instance, cfg)):
        i = first_instance + k
        d = workdir / str(i)
        d.mkdir(exist_ok=True)
        for old in ("out.log", "err.log"):
            (d / old).unlink(missing_ok=True)
        env = {**os.environ, "PX4_SYS_AUTOSTART": AIRFRAME, "PX4_SIMULATOR": "sihsim",
               "PX4_SIM_MODEL": "sihsim_quadx", "PX4_HOME_LAT": f"{lat:.9f}",
               "PX4_HOME_LON": f"{lon:.9f}", "PX4_HOME_ALT": f"{alt:.3f}",
               "PX4_SIM_SPEED_FACTOR": f"{speed_factor:g}"}
        for name, value in (params or {}).items():
            env[f"PX4_PARAM_{name}"] = str(value)
        with open(d / "out.log", "w") as out, open(d / "err.log", "w") as err:
            p = subprocess.Popen([str(build.binary), "-i", str(i), "-d", str(build.etc)],
                                 cwd=d, env=env, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                 start_new_session=True)
        procs[i] = p
        started.append({"instance": i, "pid": p.pid, "sysid": i + 1, "dir": str(d),
                        "offboard_port": offboard_port(i), "gcs_port": 14550,
                        "home": [lat, lon, alt], "binary": str(build.binary)})
    (workdir / "pids.json").write_text(json.dumps(started, indent=2) + "\n")
    deadline = time.monotonic() + timeout_s
    waiting = {r["instance"] for r in started}
    while waiting and time.monotonic() < deadline:
        for r in started:
            if r["instance"] not in waiting:
                continue
            text = (Path(r["dir"]) / "out.log").read_text(errors="replace")
            if READY in text:
                waiting.discard(r["instance"])
            elif procs[r["instance"]].poll() is not None:
                _kill(procs.values())
                raise Px4Error(f"PX4 instance {r['instance']} exited at start-up; see "
                               f"{r['dir']}/out.log and err.log")
        time.sleep(0.2)
    if waiting:
        _kill(procs.values())
        raise Px4Error(f"PX4 instances {sorted(waiting)} not ready for takeoff after "
                       f"{timeout_s:g} s (their out.log says why); all stopped")
    return started


def _kill(procs, timeout_s: float = 10.0) -> None:
    """Stop the instances this process started, by their Popen handles (a pid's command line
    is not yet px4's between fork and exec, so `stop`'s check would miss a fresh one)."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=5)


def _load(workdir: Path) -> list[dict]:
    try:
        return json.loads((workdir / "pids.json").read_text())
    except (OSError, ValueError):
        return []


def _alive(r: dict) -> bool:
    """The pid is still the px4 this launcher started (not a recycled pid)."""
    try:
        cmd = Path(f"/proc/{r['pid']}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return r["binary"] in [c.decode(errors="replace") for c in cmd[:2]]  # [sh] px4 -i …


def status(workdir: Path) -> list[dict]:
    return [{**r, "running": _alive(r)} for r in _load(workdir)]


def stop(workdir: Path, timeout_s: float = 10.0) -> int:
    """Stop the instances this launcher started from `workdir`; returns how many were running."""
    rs = [r for r in _load(workdir) if _alive(r)]
    for r in rs:
        try:
            os.killpg(r["pid"], signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + timeout_s
    while any(_alive(r) for r in rs) and time.monotonic() < deadline:
        time.sleep(0.1)
    for r in rs:
        if _alive(r):
            try:
                os.killpg(r["pid"], signal.SIGKILL)
            except ProcessLookupError:
                pass
    for r in _load(workdir):
        Path(f"/tmp/px4-sock-{r['instance']}").unlink(missing_ok=True)
    return len(rs)
