"""Checks of a fleet file beyond its types: the graph, the formation, the world.

`semantic_problems` is what makes a file invalid (each problem with its YAML path);
`feasibility_report` says what will not work as configured without making the file invalid
(the t_f the velocity limits allow, gains against the control period).
"""

from __future__ import annotations

import numpy as np

from agents.checks_tracking import (  # noqa: F401  (re-exported: the checks' one home)
    _unsteered_notes,
    tracking_min_tf,
    tracking_refusal,
    tracking_summary,
)
from agents.config import FleetConfig
from agents.control import graph as g
from agents.control.consensus import virtual_positions
from agents.control.limits import tf_feasibility

# k_f·λ_max above which the predefined-time loop oscillates on PX4's measured velocity
# response (the `px4` model; bench/px4_gain_scan.py: on the paper graph, λ_max = 5.2, k_f = 1
# settles and k_f = 2 does not)
PX4_STABLE_RATE_1_S = 6.0
# the fastest a PX4 multirotor flies in offboard velocity control, its defaults (MPC_XY_VEL_MAX,
# MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN; the mock's `px4` model clips at the same numbers):
# a limit above these is a speed the controller would plan with and the vehicle never fly
PX4_VEL_LIMITS_M_S = {"max_horizontal_m_s": (12.0, "MPC_XY_VEL_MAX"),
                      "max_speed_m_s": (12.0, "MPC_XY_VEL_MAX"),
                      "max_up_m_s": (3.0, "MPC_Z_VEL_MAX_UP"),
                      "max_down_m_s": (1.5, "MPC_Z_VEL_MAX_DN")}


def semantic_problems(cfg: FleetConfig) -> list[tuple[str, str]]:
    from agents.assemble import obstacle_shapes

    out: list[tuple[str, str]] = []
    ids = cfg.ids
    seen: dict[int, int] = {}
    for i, a in enumerate(cfg.agents):
        if a.id in seen:
            out.append((f"agents[{i}].id",
                        f"agent id {a.id} is already used by agents[{seen[a.id]}]"))
        else:
            seen[a.id] = i
    known = set(ids)
    pairs_seen: dict[tuple[int, int], int] = {}
    for k, e in enumerate(cfg.graph.edges):
        a, b = e[0], e[1]
        for end in (a, b):
            if end not in known:
                out.append((f"graph.edges[{k}]", f"agent {end} is not in agents"))
        if a == b:
            out.append((f"graph.edges[{k}]", f"self-loop on agent {a}"))
        key = (min(a, b), max(a, b))
        if key in pairs_seen:
            out.append((f"graph.edges[{k}]",
                        f"edge {a}–{b} repeats graph.edges[{pairs_seen[key]}]"))
        pairs_seen.setdefault(key, k)
    if not out and len(ids) > 1:  # connectivity only means something for a well-formed graph
        adj = g.csr(len(ids), *cfg.edge_indices())
        labels = g.components(adj)
        if labels.max(initial=0) > 0:  # more than one component
            groups: dict[int, list[int]] = {}
            for aid, lab in zip(ids, labels, strict=True):
                groups.setdefault(int(lab), []).append(aid)
            desc = " | ".join(",".join(map(str, v)) for v in groups.values())
            out.append(("graph.edges", f"the graph is not connected: components {desc}"))

    if cfg.vehicles.mavlink_signing == "on" and cfg.vehicles.link == "mavsdk":
        out.append(("vehicles.mavlink_signing", "MAVSDK cannot sign MAVLink: use link "
                    "pymavlink, or mavlink_signing off"))
    if cfg.control.clear_slots and cfg.control.law != "predefined":
        out.append(("control.clear_slots", "moves the formation along the predefined law's "
                    "time base: it needs law predefined (law tracking clears its own point: "
                    "control.tracking.plan_detours)"))
    elif cfg.control.clear_slots and any(a.static for a in cfg.agents):
        out.append(("control.clear_slots", "static agents do not move with the formation's "
                    "shift: remove `static: true` or turn control.clear_slots off"))
    if cfg.control.law == "tracking":
        for i, a in enumerate(cfg.agents):
            if a.static:
                out.append((f"agents[{i}].static", "law tracking has no static agents (its "
                            "consensus point is the mean of every agent's start; use the "
                            "predefined or finite law for the seed's Section 5)"))
                break

    # formation slots: pairs closer than the agents' safety ellipsoid (or touching bodies)
    off = cfg.offsets_enu_m()
    ell = cfg.control.agent_ellipsoid
    emat = np.array([1 / ell.a_m**2, 1 / ell.b_m**2, 1 / ell.c_m**2])
    radii = np.array([a.body_radius_m for a in cfg.agents])
    reach = max(max(ell.a_m, ell.b_m, ell.c_m) * np.sqrt(1 + ell.security**2), 2 * radii.max())
    for i, j in _close_pairs(off, reach):
        d = off[i] - off[j]  # slot_i − slot_j = −(v_i − v_j)
        inside = float(d @ (emat * d)) < 1.0 + ell.security**2
        touch = float(np.linalg.norm(d)) < radii[i] + radii[j]
        if inside or touch:
            out.append((f"agents[{j}].offset_enu_m",
                        f"formation slots of agents {ids[i]} and {ids[j]} are "
                        f"{np.linalg.norm(d):.2f} m apart, inside the agents' safety distance"))

    # start positions: inside an obstacle, or two agents on top of each other
    starts = cfg.starts_enu_m()
    for k, shape in enumerate(obstacle_shapes(cfg)):
        sd = shape.nearest(starts).signed
        for i in np.nonzero(sd < radii)[0]:
            where = "inside" if sd[i] < 0 else "touching"
            out.append((f"agents[{i}].start_enu_m",
                        f"agent {ids[i]} starts {where} obstacles[{k}] "
                        f"({sd[i]:.2f} m from its surface, body radius {radii[i]:.2f} m)"))
    for i, j in _close_pairs(starts, 2 * radii.max()):
        if np.linalg.norm(starts[i] - starts[j]) < radii[i] + radii[j]:
            out.append((f"agents[{j}].start_enu_m",
                        f"agents {ids[i]} and {ids[j]} start in contact"))

    out += _plan_problems(cfg, starts, radii)
    from agents.checks_mission import mission_problems

    out += mission_problems(cfg)

    from agents.control.obstacles import simple_polygon_problem

    for k, ob in enumerate(cfg.obstacles):
        if ob.type == "prism":
            why = simple_polygon_problem(list(ob.vertices_xy_m))
            if why:
                out.append((f"obstacles[{k}].vertices_xy_m", why))
            elif cfg.runtime.freeze_safe_s > 0.0 and not _convex(ob.vertices_xy_m):
                out.append((f"obstacles[{k}].vertices_xy_m", "runtime.freeze_safe_s needs "
                            "convex obstacles (its bound follows the nearest face); split this "
                            "prism into convex ones"))
        if ob.type in ("prism", "column") and ob.z_max_m <= ob.z_min_m:
            out.append((f"obstacles[{k}].z_max_m", "must be above z_min_m"))
        if ob.type == "box" and any(hi <= lo for lo, hi in zip(ob.min_enu_m, ob.max_enu_m,
                                                               strict=True)):
            out.append((f"obstacles[{k}].max_enu_m", "must exceed min_enu_m on every axis"))
    sb = cfg.simulation.start_box
    if sb and any(hi < lo for lo, hi in zip(sb.min_enu_m, sb.max_enu_m, strict=True)):
        out.append(("simulation.start_box.max_enu_m", "must not be below min_enu_m"))
    m, n = cfg.simulation.random_graph_edges, len(cfg.agents)
    if m is not None and not (n - 1 <= m <= n * (n - 1) // 2):
        out.append(("simulation.random_graph_edges", f"a connected graph of {n} agents has "
                    f"{n - 1} to {n * (n - 1) // 2} edges, not {m}"))
    return out


def _plan_problems(cfg: FleetConfig, starts: np.ndarray, radii: np.ndarray
                   ) -> list[tuple[str, str]]:
    """What cannot be flown as planned: starts under the ground or outside the geofence,
    speed limits beyond the vehicle's, a goto speed beyond the limits; each with a number
    that would work."""
    out: list[tuple[str, str]] = []
    ids = cfg.ids
    v = cfg.vehicles
    urls = [v.url_for(i) for i in range(len(ids))]
    # PX4 SITL: instances from 9 on send to base_port + 9 (real vehicles, `mavlink`, may all
    # use one URL: each agent runs on its own companion computer)
    if v.backend == "px4_sitl" and len(set(urls)) < len(urls):
        last = v.instance_of(len(ids) - 1)
        out.append(("vehicles.first_instance",
                    f"instances {v.first_instance}..{last} would share agent ports "
                    f"({len(urls) - len(set(urls))} of {len(urls)} taken twice): PX4 SITL sends "
                    f"the onboard link of every instance from 9 on to base_port + 9, so at "
                    f"most 10 vehicles (instances 0..9) on one machine"))
    for i, (z, r) in enumerate(zip(starts[:, 2], radii, strict=True)):
        if z < r:
            out.append((f"agents[{i}].start_enu_m",
                        f"agent {ids[i]} starts at z = {z:.2f} m, "
                        f"{'below' if z < 0 else 'on'} the ground (z = 0 at the datum): "
                        f"start it at z ≥ {r:.2f} m (its body radius)"))
    fence = cfg.runtime.geofence
    if fence is not None:
        lo, hi = np.array(fence.min_enu_m, float), np.array(fence.max_enu_m, float)
        for i, p in enumerate(starts):
            if ((p < lo) | (p > hi)).any():
                inside = np.clip(p, lo, hi)
                out.append((f"agents[{i}].start_enu_m",
                            f"agent {ids[i]} starts at {_xyz(p)}, "
                            f"{np.linalg.norm(p - inside):.2f} m outside runtime.geofence "
                            f"({_xyz(lo)} to {_xyz(hi)}): the nearest start inside is "
                            f"{_xyz(inside)}"))
    lim = cfg.control.velocity_limits
    for name, (most, param) in PX4_VEL_LIMITS_M_S.items():
        v = getattr(lim, name)
        if v is not None and v > most:
            out.append((f"control.velocity_limits.{name}",
                        f"{v:g} m/s is faster than a PX4 multirotor flies ({param} "
                        f"{most:g} m/s): at most {most:g}"))
    if lim.max_axis_m_s is not None:
        axis_most = (PX4_VEL_LIMITS_M_S["max_horizontal_m_s"][0],) * 2 + \
            (PX4_VEL_LIMITS_M_S["max_down_m_s"][0],)  # up and down alike on |z|
        for k, (v, most) in enumerate(zip(lim.max_axis_m_s, axis_most, strict=True)):
            if v > most:
                out.append((f"control.velocity_limits.max_axis_m_s[{k}]",
                            f"{v:g} m/s is faster than a PX4 multirotor flies on that axis: "
                            f"at most {most:g}"))
    caps = [(n, getattr(lim, n)) for n in ("max_speed_m_s", "max_horizontal_m_s")
            if getattr(lim, n) is not None]
    goto = cfg.runtime.goto_speed_m_s
    for name, cap in caps:
        if goto > cap:
            out.append(("runtime.goto_speed_m_s",
                        f"{goto:g} m/s to the start positions is beyond "
                        f"control.velocity_limits.{name} = {cap:g} m/s: at most {cap:g}"))
    return out


def _xyz(p) -> str:
    return "(" + ", ".join(f"{float(x):.2f}" for x in p) + ")"


def _close_pairs(points: np.ndarray, radius: float) -> list[tuple[int, int]]:
    """Index pairs (i < j) of points within `radius` of each other, in order: all pairs for a
    small fleet, a k-d tree for a large one (scipy.spatial is imported only then: it costs
    half a second of CPU, and every process of a launch checks its config)."""
    n = len(points)
    if n < 2:
        return []
    if n <= 500:
        p = np.asarray(points, float)
        d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(axis=2)
        i, j = np.nonzero(np.triu(d2 <= radius * radius, k=1))
        return list(zip(i.tolist(), j.tolist(), strict=True))
    from scipy.spatial import cKDTree

    return sorted(map(tuple, cKDTree(points).query_pairs(radius, output_type="ndarray")))


def _convex(vertices) -> bool:
    """A simple polygon is convex when every turn along it goes the same way."""
    v = np.asarray(vertices, float)
    e = np.roll(v, -1, axis=0) - v
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    return bool(np.all(cross >= -1e-12) or np.all(cross <= 1e-12))


def feasibility_report(cfg: FleetConfig) -> list[str]:
    """Warnings about a valid file: what the configured limits and rate allow."""
    from agents.assemble import graph_csr, velocity_limits

    notes: list[str] = []
    c = cfg.control
    n = len(cfg.agents)
    if n > 1:
        lam_max = float(g.laplacian_spectrum(graph_csr(cfg))[-1]) if n <= 2000 else None
    else:
        lam_max = None
    period = 1.0 / c.rate_hz
    if c.law == "predefined":
        qv = virtual_positions(cfg.starts_enu_m(), cfg.offsets_enu_m())
        disp = qv.mean(axis=0) + _shift(cfg) - qv  # along the same time base
        f = tf_feasibility(disp, c.predefined.tf_s, velocity_limits(c))
        if not f.ok:
            notes.append(
                f"control.predefined.tf_s: {c.predefined.tf_s:g} s asks agent "
                f"{cfg.ids[f.worst_agent]} for {f.peak_speed_m_s:.2f} m/s but the velocity limits "
                f"allow {f.allowed_speed_m_s:.2f} m/s along its path; t_f ≥ {f.min_tf_s:.2f} s "
                "keeps the predefined-time guarantee from these starts")
        if lam_max is not None:
            # 1/s, the fastest consensus mode; clear_slots' pin adds k_f to every mode
            from agents.control.controller import PIN_WEIGHT
            from agents.control.mission import PIN_WEIGHT as MISSION_PIN

            pin = MISSION_PIN if cfg.mission is not None else \
                PIN_WEIGHT if _config_shift(cfg) is not None else 0.0
            modes = lam_max + pin
            name = f"k_f·(λ_max(L) + {pin:g}), the pin with it," if pin else "k_f·λ_max(L)"
            rate = c.predefined.k_f * modes
            if rate * period >= 2.0:
                notes.append(
                    f"control.predefined.k_f: {name} × T = {rate * period:.2f} ≥ 2 at "
                    f"{c.rate_hz:g} Hz: the discrete loop is unstable; keep k_f < "
                    f"{2.0 / (modes * period):.1f}")
            if rate > PX4_STABLE_RATE_1_S:
                notes.append(
                    f"control.predefined.k_f: {name} = {rate:.1f} 1/s is faster than a "
                    f"PX4 multirotor's velocity loop follows (it oscillates above about "
                    f"{PX4_STABLE_RATE_1_S:g} 1/s): fine for ideal integrators, but for live "
                    f"vehicles keep k_f ≲ {PX4_STABLE_RATE_1_S / modes:.2f} and check with "
                    "`gcs sim --dynamics px4`")
        m = cfg.simulation.random_graph_edges
        if m is not None and n > 1 and c.predefined.k_f * n * period >= 2.0:
            # a graph of unit weights on n nodes has λ_max ≤ n, reached by the densest draws
            notes.append(
                f"simulation.random_graph_edges: the random graphs of {m} edges that random "
                f"starts fly can reach λ_max(L) = {n}, and k_f·{n}·T = "
                f"{c.predefined.k_f * n * period:.2f} ≥ 2 at {c.rate_hz:g} Hz: such a draw is "
                f"unstable; keep k_f < {2.0 / (n * period):.1f}")
    if c.avoidance == "barrier":
        notes += _barrier_reach_notes(c) + _blocked_slot_notes(cfg)
    if c.law == "tracking":
        notes += _unsteered_notes(cfg)
    return notes


def blocked_slots(cfg: FleetConfig, qv: np.ndarray, shapes: list | None = None
                  ) -> list[tuple[int, int, float]]:
    """The slots of the formation around the consensus point of virtual positions qv (N,3)
    (its mean; the law keeps it) that lie within an obstacle's security distance R, as
    (agent index, nearest obstacle index, distance from its surface): an agent can reach such
    a slot only by crossing R, which the barriers never do. `shapes`: the obstacles' shapes
    (`agents.assemble.obstacle_shapes`), when the caller has them."""
    from agents.assemble import obstacle_shapes
    from agents.control.obstacles import ObstacleSet

    shapes = obstacle_shapes(cfg) if shapes is None else shapes
    if not shapes:
        return []
    offsets = cfg.offsets_enu_m()
    signed, _ = ObstacleSet(shapes).query(qv.mean(axis=0) - offsets)
    nearest, dist = signed.argmin(axis=1), signed.min(axis=1)
    r = cfg.control.security_distance_m
    return [(i, int(nearest[i]), float(dist[i])) for i in range(len(offsets)) if dist[i] < r]


def _shift(cfg: FleetConfig) -> np.ndarray:
    """`control.clear_slots`' δ from the config's starts (zeros when none)."""
    d = _config_shift(cfg)
    return np.zeros(3) if d is None else np.array(d)


def _config_shift(cfg: FleetConfig) -> tuple[float, float, float] | None:
    """`agents.assemble.consensus_shift` of the config's own starts (computed once per process:
    `gcs check` asks three times, and each may search a grid)."""
    from agents.assemble import consensus_shift

    return consensus_shift(cfg)


def _blocked_slot_notes(cfg: FleetConfig) -> list[str]:
    """With the barriers, the slots the config's own starts block (`blocked_slots`; after the
    shift of `control.clear_slots`): the barrier holds R strictly, so the formation can rest
    short of its shape there."""
    qv = virtual_positions(cfg.starts_enu_m(), cfg.offsets_enu_m()) + _shift(cfg)
    inside = blocked_slots(cfg, qv)
    if not inside:
        return []
    r = cfg.control.security_distance_m
    said = ", ".join(f"agent {cfg.ids[i]} {dist:.2f} m from "
                     f"{cfg.obstacles[k].name or f'obstacle {k + 1}'}" for i, k, dist in inside)
    return [f"control.security_distance_m: around the consensus point of the config's starts, "
            f"slots lie inside R = {r:g} m ({said}); the barrier holds R strictly, so the "
            "formation may rest short of its shape (docs/barrier.md)" +
            ("" if cfg.control.clear_slots or cfg.control.law != "predefined" else
             "; control.clear_slots moves the formation's point off them (docs/barrier.md)")]


def _barrier_reach_notes(c) -> list[str]:
    """`control.avoidance: barrier` fades a barrier in from the edge of sensing
    (docs/barrier.md): that edge must lie beyond the barrier, for obstacles and, along the
    ellipsoid's longest axis, for agents; otherwise a barrier appears with a jump."""
    e = c.agent_ellipsoid
    edge_agent = (1.0 + e.security**2) ** 0.5 * max(e.a_m, e.b_m, e.c_m)  # m, worst direction
    out = []
    if c.sensing_range_m <= c.security_distance_m:
        out.append(f"control.sensing_range_m: {c.sensing_range_m:g} m is within the obstacles' "
                   f"barrier (security_distance_m {c.security_distance_m:g} m): with avoidance "
                   "barrier an obstacle comes into sensing with a jump of the command")
    if c.sensing_range_m <= edge_agent:
        out.append(f"control.sensing_range_m: {c.sensing_range_m:g} m is within the agents' "
                   f"barrier ({edge_agent:.2f} m along the ellipsoid's longest axis): with "
                   "avoidance barrier another agent comes into sensing with a jump of the command")
    return out


def shift_summary(cfg: FleetConfig) -> str | None:
    """`control.clear_slots`: how far the formation's consensus point moves, or None when the
    key does nothing (off, or no obstacles)."""
    from agents.assemble import PLAN_OBSTACLE_MARGIN_M

    c = cfg.control
    if not c.clear_slots or c.law != "predefined" or not cfg.obstacles:
        return None
    shift = _config_shift(cfg)
    if shift is None:
        return ("control.clear_slots: no obstacle lies within sensing range of the straight "
                "paths to the slots: nothing moved or pinned (the seed's law)")
    if not any(shift):
        said = ("control.clear_slots: no slot lies within R + "
                f"{PLAN_OBSTACLE_MARGIN_M:g} m of an obstacle around the starts' consensus "
                "point: it stays there, and each agent is held to its planned path to it")
    else:
        xyz = ", ".join(f"{x:.2f}" for x in shift)
        said = (f"control.clear_slots: the formation's consensus point moves by ({xyz}) m by "
                f"t_f, so that no slot lies within R + {PLAN_OBSTACLE_MARGIN_M:g} m of an "
                "obstacle, and each agent is held to its share of that motion")
    from agents.assemble import obstacle_shapes, planned_obstacle_clearance
    from agents.control.obstacles import ObstacleSet

    starts = float(ObstacleSet(obstacle_shapes(cfg)).query(cfg.starts_enu_m())[0].min())
    return (said + f"; its planned paths keep {planned_obstacle_clearance(cfg):.2f} m from "
            f"the obstacles' surfaces, its starts {starts:.2f} m (a path keeps R, or as much "
            "as its start and slot allow; the less, the likelier the formation rests short of "
            "its shape: docs/barrier.md)")
