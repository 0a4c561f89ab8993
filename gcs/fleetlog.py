"""The fleet in Rerun: one set of entity paths and one blueprint, for live and simulated runs.

Entity paths (ENU metres, the fleet frame; `world` is right-handed, Z up):

* ``world/obstacles/<name>`` (static): columns as cylinders, spheres as ellipsoids, boxes as
  boxes, prisms as their walls (a mesh) and their outlines (top and bottom polygon);
* ``world/drone/<id>``: the drone's position (Points3D, its label and body radius static), every
  sample at its own stamp — the one entity per drone;
* ``world/safety``: every drone's safety ellipsoid (16)–(17), semi-axes R_a·(a, b, c), red while
  its avoidance task is active (h > 0), with the drone's label;
* ``world/trails``: the last `TRAIL_S` seconds of each drone's path (logged once a second
  live, every half second in a simulation);
* ``world/graph``: the graph's edges between the drones;
* ``world/formation/slots`` and ``world/formation/consensus``: the formation target, slot
  c − v_i about the current consensus point c (the virtual agents' mean);
* ``plots/formation_error/fleet`` and ``plots/formation_error/agents``: max_i |q_vi − c|, and each
  |q_vi − c|; ``plots/cmd/{east,north,up}``: the velocity setpoints per drone; ``plots/h``: h(t)
  per drone; ``plots/h_p``: the time base generator (predefined law); ``plots/neighbour_age_ms``
  and ``plots/missed_deadlines`` per drone (live runs); one series per drone, named by its id;
* ``log``: lifecycle events, commands and their acknowledgements (TextLog).

Timeline ``time``: the data's own wall-clock stamps in a live run, seconds from the formation
start in a simulated one. Fleet-wide entities are batched into one row per sample with
`send_columns`, so a 100-drone fleet costs a few calls per logging tick, not hundreds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from agents.assemble import graph_csr
from agents.config import FleetConfig
from agents.control.consensus import time_base_generator

TIMELINE = "time"
TRAIL_S = 10.0
APP_ID = "fleetgcs"

_AVOID = (230, 60, 50, 110)
_CALM = (60, 160, 230, 50)
_DRONE = (250, 250, 250)
_SLOT = (80, 220, 120)


def _centre(qv: np.ndarray) -> np.ndarray:
    """The consensus point: the mean of the virtual agents known at each row, (K,N,3) → (K,3)."""
    known = np.isfinite(qv).all(axis=2)
    cnt = known.sum(axis=1)
    tot = np.where(known[..., None], qv, 0.0).sum(axis=1)
    return np.where(cnt[:, None] > 0, tot / np.maximum(cnt, 1)[:, None], np.nan)


def drone_path(agent_id: int) -> str:
    return f"world/drone/{agent_id}"


def blueprint(cfg: FleetConfig, live: bool) -> rrb.Blueprint:
    """The 3D world large on the left, the time series stacked on its right, the log below."""
    plots = [
        rrb.TimeSeriesView(origin="plots/formation_error", name="formation error (m)"),
        rrb.TimeSeriesView(origin="plots/cmd", name="velocity setpoints (m/s)"),
        rrb.TimeSeriesView(contents=["plots/h", "plots/h_p"], name="h(t) and h_p(t)"),
    ]
    if live:
        plots.append(rrb.TimeSeriesView(contents=["plots/neighbour_age_ms"],
                                        name="neighbour data age (ms)"))
        plots.append(rrb.TimeSeriesView(contents=["plots/missed_deadlines"],
                                        name="missed control deadlines"))
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name=f"fleet {cfg.fleet.name}"),
                rrb.Vertical(*plots),
                column_shares=[3, 2],
            ),
            rrb.TextLogView(origin="log", name="events"),
            row_shares=[4, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed" if live else "expanded"),
    )


class FleetLog:
    """Writes a fleet's run to a RecordingStream in the layout above."""

    def __init__(self, rec: rr.RecordingStream, cfg: FleetConfig, *, live: bool):
        self.rec, self.cfg, self.live = rec, cfg, live
        self.ids = cfg.ids
        self.n = len(self.ids)
        self.offsets = cfg.offsets_enu_m()
        a = graph_csr(cfg)
        rows = np.repeat(np.arange(a.n), np.diff(a.indptr))
        self.edges = np.array([(i, j) for i, j in zip(rows.tolist(), a.indices.tolist(),
                                                       strict=True) if i < j],
                              np.int64).reshape(-1, 2)
        e = cfg.control.agent_ellipsoid
        self.half = np.array([e.a_m, e.b_m, e.c_m]) * e.security
        self.tf = cfg.control.tf_s
        self.labels = [str(i) for i in self.ids]

    # ---- once -----------------------------------------------------------------------------------
    def log_static(self) -> None:
        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        top = self._display_top()
        for k, ob in enumerate(self.cfg.obstacles):
            name = ob.name or f"{ob.type}{k + 1}"
            path = f"world/obstacles/{rr.escape_entity_path_part(name)}"
            grey = (150, 150, 160, 200)
            if ob.type == "column":
                z0, z1 = ob.z_min_m, min(ob.z_max_m, top)
                rec.log(path, rr.Cylinders3D(lengths=[z1 - z0], radii=[ob.radius_m],
                                             centers=[[*ob.center_xy_m, 0.5 * (z0 + z1)]],
                                             colors=[grey], fill_mode="solid", labels=[name]),
                        static=True)
            elif ob.type == "sphere":
                rec.log(path, rr.Ellipsoids3D(centers=[ob.center_enu_m], radii=[ob.radius_m],
                                              colors=[grey], fill_mode="solid", labels=[name]),
                        static=True)
            elif ob.type == "box":
                lo, hi = np.array(ob.min_enu_m), np.minimum(np.array(ob.max_enu_m), top)
                rec.log(path, rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=[grey],
                                         fill_mode="solid", labels=[name]), static=True)
            else:  # prism: walls as a mesh, outlines on top and bottom
                xy = np.array(ob.vertices_xy_m, float)
                z0, z1 = ob.z_min_m, min(ob.z_max_m, top)
                m = len(xy)
                verts = np.vstack([np.c_[xy, np.full(m, z0)], np.c_[xy, np.full(m, z1)]])
                tri = []
                for i in range(m):
                    j = (i + 1) % m
                    tri += [(i, j, m + j), (i, m + j, m + i)]
                rec.log(path, rr.Mesh3D(vertex_positions=verts, triangle_indices=tri,
                                        albedo_factor=grey), static=True)
                ring = np.vstack([xy, xy[:1]])
                rec.log(f"{path}/outline", rr.LineStrips3D(
                    [np.c_[ring, np.full(m + 1, z0)], np.c_[ring, np.full(m + 1, z1)]],
                    colors=[grey], labels=[name, ""]), static=True)
        for aid, ag in zip(self.ids, self.cfg.agents, strict=True):
            rec.log(drone_path(aid), rr.Points3D.from_fields(
                labels=[str(aid)], radii=[ag.body_radius_m], colors=[_DRONE], show_labels=True),
                static=True)
        names = rr.SeriesLines(names=self.labels)
        per_drone = ["plots/formation_error/agents", "plots/cmd/east", "plots/cmd/north",
                     "plots/cmd/up", "plots/h"]
        if self.live:
            per_drone += ["plots/neighbour_age_ms", "plots/missed_deadlines"]
        for p in per_drone:
            rec.log(p, names, static=True)
        rec.log("plots/formation_error/fleet",
                rr.SeriesLines(names=["fleet"], widths=[3.0], colors=[(255, 255, 255)]),
                static=True)
        rec.log("plots/h_p", rr.SeriesLines(names=["h_p"], widths=[2.5]), static=True)

    def _display_top(self) -> float:
        z = [a.start_enu_m[2] for a in self.cfg.agents]
        g = self.cfg.runtime.geofence
        if g is not None:
            z.append(g.max_enu_m[2])
        return float(max(z)) + 2.0

    # ---- samples --------------------------------------------------------------------------------
    def _time(self, t: np.ndarray) -> rr.TimeColumn:
        if self.live:
            return rr.TimeColumn(TIMELINE, timestamp=t)
        return rr.TimeColumn(TIMELINE, duration=t)

    def drone_samples(self, agent_id: int, t: np.ndarray, pos: np.ndarray) -> None:
        """One drone's positions (K,3) at their own stamps t (K,)."""
        if len(t):
            self.rec.send_columns(drone_path(agent_id), indexes=[self._time(t)],
                                  columns=rr.Points3D.columns(positions=pos))

    def plot_rows(self, t: np.ndarray, qv: np.ndarray, cmd: np.ndarray, h: np.ndarray,
                  t_formation: np.ndarray | None = None, age_ms: np.ndarray | None = None,
                  missed: np.ndarray | None = None) -> None:
        """K rows of the time series: t (K,), qv/cmd (K,N,3), h (K,N); NaN where a drone has no
        data yet. `t_formation` (K,) is t − t0 for the time base generator."""
        if len(t) == 0:
            return
        idx = [self._time(t)]
        c = _centre(qv)
        dev = np.linalg.norm(qv - c[:, None, :], axis=2)
        rec = self.rec
        rec.send_columns("plots/formation_error/agents", indexes=idx,
                         columns=rr.Scalars.columns(scalars=dev))
        fleet = np.where(np.isfinite(dev).any(axis=1),
                         np.nanmax(np.where(np.isfinite(dev), dev, -np.inf), axis=1), np.nan)
        rec.send_columns("plots/formation_error/fleet", indexes=idx,
                         columns=rr.Scalars.columns(scalars=fleet))
        for a, name in enumerate(("east", "north", "up")):
            rec.send_columns(f"plots/cmd/{name}", indexes=idx,
                             columns=rr.Scalars.columns(scalars=cmd[:, :, a]))
        rec.send_columns("plots/h", indexes=idx, columns=rr.Scalars.columns(scalars=h))
        if self.tf is not None and t_formation is not None:
            hp, _ = time_base_generator(t_formation, self.tf)
            rec.send_columns("plots/h_p", indexes=idx, columns=rr.Scalars.columns(
                scalars=np.where(t_formation >= 0, hp, np.nan)))
        if age_ms is not None:
            rec.send_columns("plots/neighbour_age_ms", indexes=idx,
                             columns=rr.Scalars.columns(scalars=age_ms))
        if missed is not None:
            rec.send_columns("plots/missed_deadlines", indexes=idx,
                             columns=rr.Scalars.columns(scalars=missed))

    def scene_rows(self, t: np.ndarray, pos: np.ndarray, qv: np.ndarray, h: np.ndarray) -> None:
        """K rows of the 3-D scene: the safety ellipsoids (red while avoiding), the graph's
        edges, the formation slots about the consensus point."""
        k, n = len(t), self.n
        if k == 0:
            return
        idx = [self._time(t)]
        rec = self.rec
        known = np.isfinite(pos).all(axis=2)
        p = np.where(known[..., None], pos, 0.0)
        colours = np.where((h > 0)[..., None], np.array(_AVOID), np.array(_CALM))
        rec.send_columns("world/safety", indexes=idx, columns=rr.Ellipsoids3D.columns(
            centers=p.reshape(-1, 3), half_sizes=np.tile(self.half, (k * n, 1)),
            colors=colours.reshape(-1, 4).astype(np.uint8)).partition([n] * k))
        if len(self.edges):
            strips = np.stack([p[:, self.edges[:, 0]], p[:, self.edges[:, 1]]], axis=2)
            # one (K·E, 2, 3) array, not a list of K·E arrays: Rerun converts the list strip by
            # strip (100 drones' 298 edges: 36 s of a 40 s `gcs sim`), the array at once
            rec.send_columns("world/graph", indexes=idx, columns=rr.LineStrips3D.columns(
                strips=strips.reshape(-1, 2, 3)).partition([len(self.edges)] * k))
        c = _centre(qv)
        slots = c[:, None, :] - self.offsets[None]
        rec.send_columns("world/formation/slots", indexes=idx, columns=rr.Points3D.columns(
            positions=slots.reshape(-1, 3)).partition([n] * k))
        rec.send_columns("world/formation/consensus", indexes=idx,
                         columns=rr.Points3D.columns(positions=c))

    def trails(self, t: float, paths: list[np.ndarray]) -> None:
        """Each drone's recent path, (L,3) per drone, at time t."""
        self.rec.set_time(TIMELINE, **({"timestamp": t} if self.live else {"duration": t}))
        self.rec.log("world/trails", rr.LineStrips3D(
            [p if len(p) >= 2 else np.zeros((0, 3)) for p in paths], radii=[0.02],
            colors=[(200, 200, 255, 120)]))

    def log_static_styles(self) -> None:
        """Per-entity looks that do not change: the slots and consensus markers."""
        self.rec.log("world/formation/slots", rr.Points3D.from_fields(
            radii=[0.08], colors=[_SLOT]), static=True)
        self.rec.log("world/formation/consensus", rr.Points3D.from_fields(
            radii=[0.12], colors=[(255, 210, 60)], labels=["consensus"]), static=True)

    def reference(self, t: float, point: np.ndarray) -> None:
        """A mission's reference point c(t) (docs/missions.md)."""
        self.rec.set_time(TIMELINE, **({"timestamp": t} if self.live else {"duration": t}))
        self.rec.log("world/mission/reference", rr.Points3D(
            [point], radii=[0.15], colors=[(80, 220, 120)], labels=["reference"]))

    def event(self, stamp: float, text: str, level: str = "INFO") -> None:
        self.rec.set_time(TIMELINE, **({"timestamp": stamp} if self.live
                                       else {"duration": stamp}))
        self.rec.log("log", rr.TextLog(text, level=level))


def open_fleet_log(cfg: FleetConfig, rrd: Path | None, *, live: bool,
                   web_port: int | None = None, grpc_port: int | None = None,
                   viewer: bool = False) -> tuple[FleetLog, str | None]:
    """A FleetLog on a new RecordingStream with its sinks: a file (`rrd`), a gRPC server with the
    web viewer served on localhost (`web_port`, `grpc_port`; the viewer's URL is returned), the
    native viewer (`viewer`, spawned). Every sink gets the blueprint and the static scene."""
    rec = rr.RecordingStream(APP_ID)
    bp = blueprint(cfg, live)
    sinks: list = []
    url = None
    if rrd is not None:
        rrd.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(rrd)))
    grpc_url = None
    if web_port is not None:
        gp = grpc_port or 9876
        sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=gp))
        grpc_url = f"rerun+http://127.0.0.1:{gp}/proxy"
    if viewer:
        rec.spawn(connect=False)
        sinks.append(rr.GrpcSink())
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=bp)
    if web_port is not None:
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc_url)
        url = f"http://127.0.0.1:{web_port}/?url={grpc_url}"
    fl = FleetLog(rec, cfg, live=live)
    fl.log_static()
    fl.log_static_styles()
    return fl, url


def write_sim_recording(cfg: FleetConfig, r, path: Path, rate_hz: float = 50.0) -> Path:
    """A simulated run (`gcs.sim.SimResult`) in the dashboard's layout, at `rate_hz` rows a
    second (every step when the run is sampled more coarsely)."""
    fl, _ = open_fleet_log(cfg, path, live=False)
    dt = float(np.median(np.diff(r.t))) if len(r.t) > 1 else 1.0
    step = max(1, round(1.0 / (rate_hz * dt)))
    sel = np.arange(0, len(r.t), step)
    if sel[-1] != len(r.t) - 1:
        sel = np.append(sel, len(r.t) - 1)
    t = r.t[sel]
    for k, aid in enumerate(fl.ids):
        fl.drone_samples(aid, t, r.q[sel, k])
    fl.plot_rows(t, r.q_v[sel], r.u[sel], r.h[sel], t_formation=t)
    fl.scene_rows(t, r.q[sel], r.q_v[sel], r.h[sel])
    # trails: every half second the path of the last TRAIL_S seconds, a point every 0.1 s
    every = max(1, round(0.1 / (dt * step)))
    for when in np.arange(0.0, t[-1] + 1e-9, 0.5):
        lo, hi = np.searchsorted(t, when - TRAIL_S), np.searchsorted(t, when, side="right")
        fl.trails(float(when), [r.q[sel[lo:hi:every], k] for k in range(fl.n)])
    fl.event(0.0, f"simulated: {cfg.control.law} law, {fl.n} agents, {r.dynamics} dynamics")
    fl.rec.flush()
    fl.rec.disconnect()
    return path
