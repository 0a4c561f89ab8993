"""The Rerun dashboard: the recording read back with Rerun's own reader, a real Zenoh bus, and
the web viewer opened in headless Chromium while a mock fleet flies."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc
import yaml
from conftest import CONFIGS, ROOT

from agents.config import load
from agents.frames import geodetic_to_enu
from agents.wire import Lifecycle, StateBeacon, encode_state, state_key
from gcs.dashboard import Dashboard
from gcs.fleetlog import open_fleet_log
from gcs.ground import free_tcp_port, session


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """entity path → column name → the values of every row, temporal rows in time order."""
    rows: dict[str, list] = defaultdict(list)
    for c in rrc.RrdReader(str(path)).stream().to_chunks():
        rows[c.entity_path].append(c.to_record_batch())
    out: dict[str, dict[str, list]] = {}
    for ent, batches in rows.items():
        cols: dict[str, list] = defaultdict(list)
        temporal = [b for b in batches if "time" in b.schema.names]
        static = [b for b in batches if "time" not in b.schema.names]
        for b in static:
            for name in b.schema.names:
                cols["static:" + name] += b.column(name).to_pylist()
        for b in sorted(temporal, key=lambda b: b.column("time")[0].value):
            for name in b.schema.names:
                vals = b.column(name)
                cols[name] += ([v.value for v in vals] if name in ("time", "log_time")
                               else vals.to_pylist())
        out[ent] = dict(cols)
    return out


def test_gcs_sim_writes_the_dashboard_layout(tmp_path: Path) -> None:
    from gcs.cli import main

    assert main(["sim", str(CONFIGS / "paper_predefined.yaml"), "--out", str(tmp_path),
                 "--duration", "3", "--no-figures"]) == 0
    rec = read_rrd(tmp_path / "run.rrd")
    traj = np.load(tmp_path / "trajectory.npz")
    cfg = load(CONFIGS / "paper_predefined.yaml")
    for name in ("o1", "o2", "o3", "o4", "o5"):
        assert "static:Cylinders3D:radii" in rec[f"/world/obstacles/{name}"]
    for p in ("/plots/formation_error/fleet", "/plots/cmd/east", "/plots/h", "/plots/h_p",
              "/world/safety", "/world/graph", "/world/formation/slots", "/world/trails", "/log"):
        assert p in rec, p
    t = np.array(traj["t"])
    for k, aid in enumerate(cfg.ids):
        d = rec[f"/world/drone/{aid}"]
        assert d["static:Points3D:labels"] == [[str(aid)]]
        stamps = np.array(d["time"]) * 1e-9  # a duration timeline, ns from the formation start
        pos = np.array([r[0] for r in d["Points3D:positions"]])
        j = np.searchsorted(t, stamps - 1e-9)
        assert len(stamps) > 100 and np.allclose(t[j], stamps, atol=1e-6)
        assert np.allclose(pos, traj["q"][j, k], atol=1e-5)  # float32 in the recording
    # one series per drone, the time base generator from 1 to 0 over t_f
    hp = np.array(rec["/plots/h_p"]["Scalars:scalars"]).ravel()
    assert hp[0] == pytest.approx(1.0) and hp.min() >= 0.0
    assert np.array(rec["/plots/h"]["Scalars:scalars"]).shape[1] == len(cfg.ids)
    err = np.array(rec["/plots/formation_error/fleet"]["Scalars:scalars"]).ravel()
    assert err[0] > 1.0 > err[-1]


def test_dashboard_on_a_real_bus_drops_garbage_and_keeps_order(tmp_path: Path) -> None:
    """Beacons through a real Zenoh router: out of order, replayed, garbled, impersonating
    (security off: the beacons are not sealed; tests/test_beaconseal.py has them sealed)."""
    cfg = load(CONFIGS / "lab_triangle.yaml")
    cfg = cfg.model_copy(update={"bus": cfg.bus.model_copy(update={"insecure": True})})
    port = free_tcp_port()
    router = session(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    client = session(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    fl, _ = open_fleet_log(cfg, tmp_path / "run.rrd", live=True)
    dash = Dashboard(cfg, router, fl)
    fleet = cfg.fleet.name
    a, b = cfg.ids[:2]
    pubs = {i: client.declare_publisher(state_key(fleet, i)) for i in (a, b)}
    t0 = time.time()

    def beacon(aid: int, seq: int, t: float, x: float) -> bytes:
        return encode_state(StateBeacon(aid, seq, t, Lifecycle.FORMATION, np.array([x, 0, 1.0]),
                                        np.zeros(3), np.array([x, 0, 1.0]), 1,
                                        np.array([0.5, 0, 0]), 0.25, 0.02, 3))

    try:
        time.sleep(0.5)  # the subscription reaches the client
        for seq, dt in [(1, 0.00), (3, 0.08), (2, 0.04), (4, 0.12), (5, 0.16)]:
            pubs[a].put(beacon(a, seq, t0 + dt, 10 * dt))
            pubs[b].put(beacon(b, seq, t0 + dt, -10 * dt))
        pubs[a].put(b"\x00garbage")
        pubs[a].put(beacon(b, 9, t0 + 0.2, 99.0))  # agent b's beacon on a's key
        time.sleep(0.5)
        dash.tick(now=t0 + 0.3)
        pubs[a].put(beacon(a, 2, t0 + 0.04, 5.0))  # replayed, older than what was logged
        pubs[a].put(beacon(a, 6, t0 + 0.40, 4.0))
        time.sleep(0.3)
        dash.tick(now=t0 + 0.5)
        assert dash.stats.garbled == 2
        dash.close()
    finally:
        client.close()
        router.close()
    rec = read_rrd(tmp_path / "run.rrd")
    da = rec[f"/world/drone/{a}"]
    stamps = np.array(da["time"]) * 1e-9
    xs = [p[0][0] for p in da["Points3D:positions"]]
    assert np.all(np.diff(stamps) > 0)
    assert xs == pytest.approx([0.0, 0.4, 0.8, 1.2, 1.6, 4.0])  # sorted; replay and fakes gone
    rows = rec["/plots/h"]
    assert np.allclose(np.array(rows["Scalars:scalars"])[:, :2], 0.25)
    age = np.array(rec["/plots/neighbour_age_ms"]["Scalars:scalars"])[:, :2]
    assert np.allclose(age, 20.0, atol=1e-3)
    text = " ".join(t for row in rec.get("/log", {}).get("TextLog:text", []) for t in row)
    assert f"agent {cfg.ids[2]}" not in text  # never heard: no event invented for it


# ---- a mock fleet flown by `gcs launch`, with the dashboard serving the web viewer -------------

@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    out = tmp_path_factory.mktemp("launch-dashboard")
    # the triangle, held 60 s once formed (3 s in the file): on a loaded machine Chromium took
    # 28 s to open the viewer, and a fleet that had landed by then had closed its data source
    data = yaml.safe_load((CONFIGS / "triangle_live.yaml").read_text())
    data["runtime"]["hold_s"] = 60.0  # formed by t_f = 8 s: within --duration 70
    config = out.parent / f"{out.name}-triangle.yaml"
    config.write_text(yaml.safe_dump(data, sort_keys=False))
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs", "launch", str(config),
         "--headless", "--web", "--duration", "70", "--no-figures", "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        yield out, proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=90)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.mark.slow
@pytest.mark.xdist_group("heavy")
def test_a_launch_opens_no_port_beyond_loopback(launched) -> None:
    """Issue 16: what `ss -tlnp` (and `ss -ulnp`) show of a flying launch with the web
    dashboard on: every socket of the launcher and of every process it started (the Zenoh
    router, the agent host, the mock, the dashboard and Rerun's servers) is bound to
    loopback, none to a wildcard or an outside address (docs/security.md, "Ports")."""
    import psutil

    out, proc = launched
    deadline = time.monotonic() + 90
    while not any("FORMATION" in line for line in _agent_log(out)):
        assert proc.poll() is None and time.monotonic() < deadline, "fleet never in FORMATION"
        time.sleep(0.5)
    root = psutil.Process(proc.pid)
    bound = []
    for p in [root, *root.children(recursive=True)]:
        try:
            name, conns = " ".join(p.cmdline()[1:4]), p.net_connections(kind="inet")
        except psutil.NoSuchProcess:
            continue
        bound += [(name, c.type.name, c.laddr.ip, c.laddr.port) for c in conns
                  if c.status == psutil.CONN_LISTEN or not c.raddr]
    tcp = [b for b in bound if b[1] == "SOCK_STREAM"]
    udp = [b for b in bound if b[1] == "SOCK_DGRAM"]
    print(f"{len(tcp)} TCP listeners, {len(udp)} UDP sockets: {sorted(set(bound))}")
    # the router, the web viewer and Rerun's gRPC server; every vehicle's two links, the agents'
    assert len(tcp) >= 3 and len(udp) >= 9, bound
    assert all(ip in ("127.0.0.1", "::1") for *_, ip, _ in bound), bound
    # and the README's config, with nothing said of it, flies its bus over mTLS
    assert (out / "zenoh_endpoint.txt").read_text().startswith("tls/127.0.0.1:")
    assert load(out / "config.yaml").bus.tls is True


@pytest.mark.slow
@pytest.mark.xdist_group("heavy")
def test_web_viewer_in_headless_chromium_shows_the_running_fleet(launched) -> None:
    from cdp import Browser, chromium

    if chromium() is None:
        if os.environ.get("CI"):
            pytest.fail("chromium missing in CI: .ci/run installs Debian's package")
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")
    out, proc = launched
    deadline = time.monotonic() + 90
    while not (out / "viewer_url.txt").exists():
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < deadline, "no web viewer URL from gcs launch"
        time.sleep(0.2)
    url = (out / "viewer_url.txt").read_text().strip()
    grpc = url.split("url=", 1)[1]
    grpc_host = grpc.split("//", 1)[1].split("/", 1)[0]
    # wait until the formation is flying, so the viewer has drones to show
    while not any("FORMATION" in line for line in _agent_log(out)):
        assert proc.poll() is None and time.monotonic() < deadline, "fleet never in FORMATION"
        time.sleep(0.5)
    import matplotlib.image as mpimg

    with Browser() as b:
        b.goto(url.replace("url=rerun+", "url=rerun%2B"))
        t_open = time.monotonic()
        title, scene = None, (0.0, 0)
        # the viewer first opens with an empty panel, and on a loaded machine its wasm takes tens
        # of seconds to draw what it has been sent: screenshots until the scene is drawn, while
        # the fleet is still in the air (it holds until about 70 s after the launch)
        shots = seen = 0
        while time.monotonic() - t_open < 120 and proc.poll() is None:
            streams = [u for u in b.requests if grpc_host in u and "ReadMessages" in u]
            try:  # the page's main thread can be busy compiling the viewer's wasm, or drawing
                title = b.evaluate("document.title") or title
            except TimeoutError:
                pass  # (a screenshot still comes from the compositor)
            if streams and title == "Rerun Viewer" and time.monotonic() - t_open > 12:
                shot, shots = b.screenshot(out / "web_viewer.png"), shots + 1
                scene = _scene(mpimg.imread(shot)[..., :3])
                if scene[0] > 0.01 and scene[1] > 50:
                    break
            time.sleep(1.0)
            seen = len(b.console)
        if proc.poll() is None:
            seen = len(b.console)
        # what the page logged while the fleet flew (the launch's exit closes its data source)
        errors = [c for c in b.console[:seen] if "Data source failed" in c]
        print(f"web viewer: {shots} screenshot(s) in {time.monotonic() - t_open:.0f} s, the "
              f"last {scene[0]:.1%} busy, {scene[1]} colours; launch "
              f"{'running' if proc.poll() is None else f'ended ({proc.returncode})'}")
    assert title == "Rerun Viewer", title
    assert streams, f"the viewer never asked {grpc_host} for data: {b.requests[:20]}"
    assert not errors, errors
    # the 3-D view holds the scene (obstacle-free triangle: drones, ellipsoids, edges, grid), not
    # an empty panel: many distinct colours and a good share of non-background pixels
    assert scene[0] > 0.01 and scene[1] > 50, (scene, out / "web_viewer.png")


def _scene(img: np.ndarray) -> tuple[float, int]:
    """A screenshot's 3-D view: its share of non-background pixels, and its distinct colours."""
    h, w = img.shape[:2]
    view3d = img[int(0.08 * h):int(0.55 * h), int(0.02 * w):int(0.5 * w)]
    bg = np.median(view3d.reshape(-1, 3), axis=0)
    busy = np.abs(view3d - bg).max(axis=2) > 0.08
    colours = len(np.unique((view3d * 31).astype(int).reshape(-1, 3), axis=0))
    return float(busy.mean()), colours


def _agent_log(out: Path) -> list[str]:
    log = out / "logs" / "agents-1.log"  # the one agent host of the launch
    return log.read_text(errors="replace").splitlines() if log.exists() else []


@pytest.mark.slow
@pytest.mark.xdist_group("heavy")
def test_run_rrd_positions_match_the_vehicle_telemetry(launched) -> None:
    """Every drone's positions in DIR/run.rrd against its GLOBAL_POSITION_INT in DIR/tlogs."""
    from pymavlink import mavutil

    out, proc = launched
    assert proc.wait(timeout=240) == 0, proc.stdout.read()
    cfg = load(out / "config.yaml")
    d = cfg.fleet.datum
    rec = read_rrd(out / "run.rrd")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["convergence_time_s"] is not None
    for k, aid in enumerate(cfg.ids):
        ent = rec[f"/world/drone/{aid}"]
        stamps = np.array(ent["time"]) * 1e-9
        pos = np.array([r[0] for r in ent["Points3D:positions"]])
        assert len(stamps) > 200 and np.all(np.diff(stamps) > 0)
        tlog = mavutil.mavlink_connection(str(out / "tlogs" / f"vehicle-{k + 1}.tlog"))
        tt, tp = [], []
        while (m := tlog.recv_match(type="GLOBAL_POSITION_INT")) is not None:
            tt.append(m._timestamp)
            tp.append(geodetic_to_enu(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3,
                                      d.lat_deg, d.lon_deg, d.alt_m))
        tt, tp = np.array(tt), np.array(tp)
        inside = (stamps > tt[0] + 1) & (stamps < tt[-1] - 1)
        assert inside.sum() > 200
        ref = np.stack([np.interp(stamps[inside], tt, tp[:, a]) for a in range(3)], axis=1)
        gap = np.linalg.norm(pos[inside] - ref, axis=1)
        # the agent's position is the same GLOBAL_POSITION_INT, received ≤ one period apart
        # (≤ 3 m/s × 50 ms); the median is a few centimetres
        assert np.median(gap) < 0.05 and gap.max() < 0.25, (aid, np.median(gap), gap.max())
    for p in ("/plots/neighbour_age_ms", "/plots/missed_deadlines", "/world/graph"):
        assert p in rec
    texts = [t for row in rec["/log"]["TextLog:text"] for t in row]
    assert any(t.startswith("command start_formation to all at t0") for t in texts), texts
    for aid in cfg.ids:
        for what in ("CONNECTING → HEALTHY", "READY → FORMATION", "FORMATION → LANDING",
                     "start_formation ok"):
            assert f"agent {aid}: {what}" in " | ".join(texts), (aid, what, texts)


def test_a_big_fleets_drones_are_logged_once_a_second_each_and_none_lost(tmp_path) -> None:
    """30 drones (over DRONES_EACH_TICK): each drone's positions go out in one call about once
    a second on its own phase, not one call per drone and tick (Rerun's cost per call was 37 %
    of a 100-drone dashboard); every beacon stamp is logged once, a silent drone's last ones
    too, and what is left goes out at close."""
    from types import SimpleNamespace

    from gcs.dashboard import DRONE_LOG_S, DRONES_EACH_TICK
    from gcs.newfleet import generate

    n, STALL_S, END_S = 30, 3.0, 20.0
    args = SimpleNamespace(count=n, formation="grid", shape=None, spacing=None, graph="random:6",
                           starts="grid", start_spacing=None, altitude=3.0, law="predefined",
                           tf=None, tolerance=0.1, name="big", out=tmp_path / "big.yaml")
    args.out.write_text(generate(args, ["--count", str(n)]).text)
    cfg = load(args.out)
    cfg = cfg.model_copy(update={"bus": cfg.bus.model_copy(update={"insecure": True})})
    assert n > DRONES_EACH_TICK
    zs = session(mode="peer", listen=[], connect=[])
    fl, _ = open_fleet_log(cfg, tmp_path / "run.rrd", live=True)
    dash = Dashboard(cfg, zs, fl)
    calls: list[tuple[int, float, np.ndarray]] = []
    log_drone = fl.drone_samples
    fl.drone_samples = lambda aid, t, pos: (calls.append((aid, tick_now, np.array(t))),
                                            log_drone(aid, t, pos))
    t0, sent = time.time(), {aid: [] for aid in cfg.ids}
    silent = cfg.ids[0]  # goes quiet after 1 s
    try:
        for k in range(20):  # 8 s at the dashboard's 2.5 Hz, stalled 3 s after the 10th tick
            tick_now = t0 + 0.4 * (k + 1) + (STALL_S if k >= 10 else 0.0)
            for j in range(20):  # 50 Hz beacons since the last tick
                stamp = t0 + 0.4 * k + 0.02 * j
                for aid in cfg.ids:
                    if aid == silent and stamp > t0 + 1.0:
                        continue
                    sent[aid].append(stamp)
                    dash._pending.append((aid, encode_state(StateBeacon(
                        aid, len(sent[aid]), stamp, Lifecycle.FORMATION, np.array([aid, 0, 2.0]),
                        np.zeros(3), np.array([aid, 0, 2.0])))))
            dash.tick(now=tick_now)
        tick_now = t0 + END_S
        dash.close()
    finally:
        zs.close()
    per_tick = defaultdict(int)
    for _, when, _ in calls:
        per_tick[when] += 1
    first, after_stall = t0 + 0.4, t0 + 4.4 + STALL_S  # every drone is due at these two
    later = [c for when, c in per_tick.items() if when not in (first, after_stall) and
             when < t0 + END_S]
    # about n · 0.4 s / 1 s = 12 a tick, never n; after the stall too (each drone's phase kept)
    assert len(later) == 18 and max(later) <= 16, per_tick
    for aid in cfg.ids:
        mine = [(when, t) for a, when, t in calls if a == aid]
        logged = np.concatenate([t for _, t in mine])
        np.testing.assert_allclose(np.sort(logged), sent[aid])  # each stamp once, none lost
        gaps = np.diff([when for when, _ in mine if when < t0 + 4.1])
        # ~once a second (a tick is 0.4 s), after the first gap that sets the drone's phase
        assert (gaps[1:] >= DRONE_LOG_S - 0.4 - 1e-6).all(), (aid, gaps)
    before_close = [t for a, when, t in calls if a == silent and when < t0 + END_S]
    np.testing.assert_allclose(np.sort(np.concatenate(before_close)), sent[silent])
