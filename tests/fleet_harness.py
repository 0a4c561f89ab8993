"""A test harness acting as the ground station: a Zenoh router session, fleet commands,
agent statuses and beacons, and true vehicle positions from the mock's GCS link."""

from __future__ import annotations

import subprocess
import sys
import tempfile
import threading
import time
import uuid
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import yaml
from mockfleet import ROOT, running_vehicles

from agents.config import parse
from agents.frames import geodetic_to_enu
from gcs.ground import Ground as _Ground
from gcs.ground import free_tcp_port, session
from gcs.keyscmd import beacon_verifier, operator_signer
from gcs.launch import die_with_parent

LOGS = Path(tempfile.gettempdir()) / "fleetgcs-harness"  # agents' logs, by fleet


class Ground(_Ground):
    """The ground side of the bus (gcs.ground.Ground) on its own router-mode session."""

    logs: Path | None = None  # where the agents' logs are (said when a wait runs out)

    def __init__(self, fleet: str, port: int, signer=None, verifier=None, ids=None):
        self._zs = session(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
        # with the fleet's ids a command goes again to the agents that have not answered, as
        # `gcs launch`'s ground sends it (without: once; CI saw a start_formation lost to one
        # of three agents on the loaded machine, and the test fail on it)
        super().__init__(fleet, self._zs, keep_track=False, signer=signer, origin="test",
                         verifier=verifier, ids=ids)

    def wait_states(self, ids, states, timeout: float) -> dict[int, str | None]:
        states = {states} if isinstance(states, str) else set(states)
        deadline = time.monotonic() + timeout
        now = self.states(ids)
        while time.monotonic() < deadline:
            now = self.states(ids)
            if all(s in states for s in now.values()):
                return now
            time.sleep(0.1)
        raise AssertionError(f"agents not in {states} after {timeout} s: {now}"
                             + (f" (agents' logs: {self.logs})" if self.logs else ""))

    def close(self) -> None:
        super().close()
        self._zs.close()


def fly_to_formation(g: Ground, ids, t0_delay_s: float = 1.0) -> float:
    """healthy → takeoff → hold → goto start → ready → start_formation; returns t0."""
    g.wait_states(ids, "HEALTHY", 40)
    g.send("takeoff")
    g.wait_states(ids, "HOLD", 60)
    g.send("goto_start")
    g.wait_states(ids, "READY", 60)
    t0 = time.time() + t0_delay_s
    g.send("start_formation", t0=t0)
    return t0


def formation_error(pos: dict[int, np.ndarray], offsets: dict[int, np.ndarray]) -> float:
    """The largest distance of a virtual agent (position + offset) from their mean, m."""
    qv = np.array([pos[i] + offsets[i] for i in sorted(offsets)])
    return float(np.linalg.norm(qv - qv.mean(axis=0), axis=1).max())


def settled_error(w: VehicleWatcher, offsets: dict[int, np.ndarray], t0: float, tf: float,
                  bar: float) -> float:
    """The formation error from the vehicles' own telemetry (the mock's GCS link, not the
    agents) at t0 + tf + 2 s, or, where it is not yet under `bar` then, the first time it is
    until t0 + tf + 8 s: a loaded machine slows the formation on purpose (`degrade_scale`);
    it is in by t_f + 2 s on a quiet one."""
    time.sleep(max(0.0, t0 + tf + 2.0 - time.time()))
    err = formation_error({i: w.pos[i] for i in offsets}, offsets)
    while err >= bar and time.time() < t0 + tf + 8.0:
        time.sleep(0.1)
        err = formation_error({i: w.pos[i] for i in offsets}, offsets)
    return err


def convergence_s(w: VehicleWatcher, offsets: dict[int, np.ndarray], t0: float,
                  tol: float) -> float | None:
    """Seconds from t0 until the formation error, from the vehicles' telemetry, first came
    under `tol` (None: not yet)."""
    latest: dict[int, np.ndarray] = {}
    for t, sysid, p in list(w.track):
        latest[sysid] = p
        if t >= t0 and latest.keys() >= offsets.keys() and \
                formation_error(latest, offsets) < tol:
            return t - t0
    return None


class VehicleWatcher:
    """True positions of every vehicle, from the mock's GCS link (18570+i → gcs_target)."""

    def __init__(self, port: int, datum):
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
        self.datum = datum
        self.pos: dict[int, np.ndarray] = {}
        self.track: list[tuple[float, int, np.ndarray]] = []
        self.modes: dict[int, int] = {}
        self.mode_changes: list[tuple[float, int, int]] = []  # (wall s, system id, new mode)
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        said = 0.0
        while not self._stop:
            if time.monotonic() - said >= 1.0 and self.conn.clients:
                # a ground station's HEARTBEAT: each vehicle's GCS link keeps its first
                # partner (as PX4), so a watcher that never spoke would lose the stream to the
                # first other process that sends there
                said = time.monotonic()
                self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)  # GCS, no autopilot, active
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            if m.get_type() == "GLOBAL_POSITION_INT":
                p = geodetic_to_enu(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, *self.datum)
                self.pos[m.get_srcSystem()] = p
                self.track.append((time.time(), m.get_srcSystem(), p))
            elif m.get_type() == "HEARTBEAT":
                if self.modes.get(m.get_srcSystem()) != m.custom_mode:
                    self.mode_changes.append((time.time(), m.get_srcSystem(), m.custom_mode))
                self.modes[m.get_srcSystem()] = m.custom_mode

    def close(self) -> None:
        self._stop = True
        self._t.join(timeout=2)
        self.conn.close()


@contextmanager
def live_fleet(config_path: Path, *, link: str = "pymavlink", extra_agent_args=(),
               mock_args=(), backend: str = "mock", one_host: bool = False,
               insecure: bool = False):
    """Vehicles (the mock, or PX4 SITL with backend="px4") + one fleet-agent per agent (or,
    with `one_host`, one agent host for all, as `gcs launch` runs them) + a ground harness,
    all on fresh ports (PX4's own are fixed). Commands are signed by the fleet's operator key
    (made in $FLEETGCS_KEYS, tests/conftest.py), or, with `insecure`, not; the vehicles sign
    MAVLink where the config says so (`FleetConfig.signs_mavlink`)."""
    data = yaml.safe_load(Path(config_path).read_text())
    n = len(data["agents"])
    fleet = f"{data['fleet']['name']}-{uuid.uuid4().hex[:6]}"
    zport = free_tcp_port()
    data["fleet"]["name"] = fleet
    data.setdefault("vehicles", {})["link"] = link
    if backend == "px4":  # PX4 SITL signs only once provisioned (docs/security.md)
        data["vehicles"]["mavlink_signing"] = "off"
    data["bus"] = {**data.get("bus", {}), "mode": "client",
                   "connect": [f"tcp/127.0.0.1:{zport}"], "listen": []}
    if insecure:
        data["bus"]["insecure"] = True
    cfg = parse(data)
    signer = operator_signer(cfg, data, link=link)  # the keys made first, named in `data`
    if cfg.signs_mavlink(link):  # the mock signs with them, as `gcs launch` has it do
        mock_args = (*mock_args, "--keys-dir", str(cfg.keys_dir()))
    with running_vehicles(n, backend, *mock_args, config=config_path) as (ports, mock):
        data["vehicles"].update({"base_port": ports.onboard_target,
                                 "url": "udpin://127.0.0.1:{port}"})
        cfg_file = Path(config_path).with_name(f".{fleet}.yaml")
        tmp = Path("/tmp") / cfg_file.name
        tmp.write_text(yaml.safe_dump(data))
        ground = Ground(fleet, zport, signer=signer, verifier=beacon_verifier(cfg), ids=cfg.ids)
        # the agents' logs, kept after the test (small): what a failure is diagnosed from
        ground.logs = LOGS / fleet
        ground.logs.mkdir(parents=True, exist_ok=True)
        d = data["fleet"].get("datum", {"lat_deg": 47.397742, "lon_deg": 8.545594,
                                        "alt_m": 488.0})
        watcher = VehicleWatcher(ports.gcs_target, (d["lat_deg"], d["lon_deg"], d["alt_m"]))
        agents = []
        try:
            groups = [[a["id"] for a in data["agents"]]] if one_host else \
                [[a["id"]] for a in data["agents"]]
            for group in groups:
                ids = [x for aid in group for x in ("--id", str(aid))]
                with open(ground.logs / f"agents-{'-'.join(map(str, group))}.log", "w") as log:
                    agents.append(subprocess.Popen(
                        [sys.executable, "-m", "agents", "--config", str(tmp), *ids,
                         *extra_agent_args], cwd=ROOT, stdout=log,
                        stderr=subprocess.STDOUT, text=True, start_new_session=True,
                        preexec_fn=die_with_parent))
            yield {"ground": ground, "watcher": watcher, "agents": agents, "mock": mock,
                   "config": tmp, "ids": [a["id"] for a in data["agents"]], "ports": ports,
                   "data": data}
        finally:
            for p in agents:
                if p.poll() is None:
                    p.terminate()
            for p in agents:
                try:
                    p.wait(timeout=8)
                except subprocess.TimeoutExpired:
                    p.kill()
            watcher.close()
            ground.close()
            tmp.unlink(missing_ok=True)
