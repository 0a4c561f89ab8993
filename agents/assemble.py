"""From the validated fleet file to the controller's objects (one place for each mapping)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from agents.config import (
    BoxObstacle,
    ColumnObstacle,
    ControlConfig,
    FleetConfig,
    PrismObstacle,
    SphereObstacle,
)
from agents.control import obstacles as geo
from agents.control.controller import ControlParams
from agents.control.graph import Csr, adjacency, csr
from agents.control.limits import VelocityLimits
from agents.control.mission import MissionPlan
from agents.control.tracking import Response, TrackingLaw

if TYPE_CHECKING:
    import scipy.sparse as sp


def velocity_limits(control: ControlConfig) -> VelocityLimits:
    v = control.velocity_limits
    return VelocityLimits(
        max_speed_m_s=v.max_speed_m_s,
        max_horizontal_m_s=v.max_horizontal_m_s,
        max_axis_m_s=v.max_axis_m_s,
        max_up_m_s=v.max_up_m_s,
        max_down_m_s=v.max_down_m_s,
    )


def control_params(cfg: FleetConfig) -> ControlParams:
    c = cfg.control
    e = c.agent_ellipsoid
    return ControlParams(
        law=c.law,
        k=c.finite.k,
        k_f=c.predefined.k_f,
        tf_s=c.tf_s if c.tf_s is not None else c.predefined.tf_s,
        lam=c.lambda_,
        security_m=c.security_distance_m,
        agent_security=e.security,
        semi_axes_m=(e.a_m, e.b_m, e.c_m),
        t_d_s=c.transition_s,
        handover_s=c.handover_s,
        sensing_range_m=c.sensing_range_m,
        limits=velocity_limits(c),
        one_sided=c.avoidance == "one_sided",
        # the seed's scheme judges obstacles ahead; the barriers' own bound grows with the
        # closing speed, and a shifted position would break the argument (docs/barrier.md)
        lookahead_s=0.0 if c.scheme == "barrier" else c.lookahead_s,
        avoidance=c.scheme,
        # the barriers meet the lag by judging each barrier nearer by lag × its closing speed
        lag_s=c.lookahead_s if c.scheme == "barrier" else 0.0,
        tracking=tracking_law(cfg) if c.law == "tracking" else None,
        pin_m=shift_and_target(cfg)[1],
        mission=mission_plan(cfg),
    )


def response(cfg: FleetConfig) -> Response:
    """The vehicles' velocity response as the config gives it (`vehicles.response`)."""
    return Response(**cfg.vehicles.response.model_dump(
        exclude={"identify", "identify_amplitude_m_s"}))


PLAN_PAIR_MARGIN = 0.25  # on √(dᵀEd), beyond the avoidance boundary √(1 + R_a²)
PLAN_OBSTACLE_MARGIN_M = 0.2  # beyond the security distance R
PLAN_Z_FLOOR_M = 0.5  # planned detours stay above this height


def tracking_reference(cfg: FleetConfig, qv0: np.ndarray, shapes: list | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Law tracking: (the consensus point c (3,), the planned detours b (N,3)) of the fleet
    whose virtual positions at t0 are qv0 (N,3), in the config's agent order. Every agent
    computes the same from the same agreed qv0."""
    from agents.control.plan import clear_point, plan_detours
    from agents.control.tracking import agreed_point

    c = agreed_point(qv0)
    off = cfg.offsets_enu_m()
    if not cfg.control.tracking.plan_detours:
        return c, np.zeros_like(off)
    shapes = obstacle_shapes(cfg) if shapes is None else shapes
    level = cfg.control.security_distance_m + PLAN_OBSTACLE_MARGIN_M
    c = clear_point(c, off, shapes, level, PLAN_Z_FLOOR_M)
    e = cfg.control.agent_ellipsoid
    b = plan_detours(np.asarray(qv0) - off, c[None] - off, (e.a_m, e.b_m, e.c_m),
                     float(np.sqrt(1.0 + e.security**2)) + PLAN_PAIR_MARGIN, shapes, level,
                     PLAN_Z_FLOOR_M)[:, 0]  # one window: the tracking law's single bump
    return c, b


def consensus_shift(cfg: FleetConfig, starts_enu_m: np.ndarray | None = None,
                    shapes: list | None = None) -> tuple[float, float, float] | None:
    """`control.clear_slots`: the shift δ (m) that moves the formation's consensus point, the
    mean of the virtual positions at the starts (the fleet file's, or `starts_enu_m` (N,3)),
    to the nearest place where every slot is R + 0.2 m clear of the obstacles and above the
    floor (`agents.control.plan.clear_point`): (0, 0, 0) where none is blocked but a straight
    path to a slot comes within sensing range of an obstacle, since avoidance may then move
    the point, and the law pins it where it is. None where no obstacle is that near (the
    seed's law, to the bit) or the key is off. Every agent computes the same from the same
    fleet file."""
    return shift_and_target(cfg, starts_enu_m, shapes)[0]


Vec = tuple[float, float, float]


_CLEARED: dict[tuple, Any] = {}  # per process: a grid search and a plan cost ~0.5 s


def _memo(kind: str, cfg: FleetConfig, starts_enu_m, compute):
    """`compute()` once per config, starts and kind in this process (an agent host's agents,
    and a Monte-Carlo run's simulator, metrics and start draw, all ask for the same)."""
    key = (kind, cfg.model_dump_json(),
           None if starts_enu_m is None else np.asarray(starts_enu_m, np.float64).tobytes())
    if key not in _CLEARED:
        if len(_CLEARED) > 32:
            _CLEARED.clear()
        _CLEARED[key] = compute()
    return _CLEARED[key]


def shift_and_target(cfg: FleetConfig, starts_enu_m: np.ndarray | None = None,
                     shapes: list | None = None) -> tuple[Vec, Vec] | tuple[None, None]:
    """`consensus_shift` δ and the point c + δ the formation is pinned to, or (None, None)
    where nothing is pinned."""
    if not cfg.control.clear_slots or cfg.control.law != "predefined":
        return None, None
    return _memo("target", cfg, starts_enu_m, lambda: _shift_and_target(cfg, starts_enu_m,
                                                                        shapes))


def _shift_and_target(cfg: FleetConfig, starts_enu_m: np.ndarray | None,
                      shapes: list | None) -> tuple[Vec, Vec] | tuple[None, None]:
    shapes = obstacle_shapes(cfg) if shapes is None else shapes
    if not shapes:
        return None, None
    from agents.control.plan import clear_point
    from agents.control.tracking import agreed_point

    off = cfg.offsets_enu_m()
    q0 = cfg.starts_enu_m() if starts_enu_m is None else np.asarray(starts_enu_m, np.float64)
    c = agreed_point(q0 + off)
    moved = clear_point(c, off, shapes, cfg.control.security_distance_m +
                        PLAN_OBSTACLE_MARGIN_M, PLAN_Z_FLOOR_M)
    d = moved - c
    if not np.any(d) and not _within_reach(q0, c[None] - off, shapes,
                                           cfg.control.sensing_range_m):
        return None, None
    if not np.all(np.isfinite(d)):
        raise ValueError(f"control.clear_slots: the shift came out non-finite ({d})")
    return (float(d[0]), float(d[1]), float(d[2])), (float(moved[0]), float(moved[1]),
                                                    float(moved[2]))


def _within_reach(q0: np.ndarray, slots: np.ndarray, shapes: list, reach_m: float) -> bool:
    """Whether any straight path from a start (N,3) to its slot (N,3) comes within `reach_m`
    of an obstacle's surface (sampled every 5 cm at most)."""
    from agents.control.obstacles import ObstacleSet

    obs = ObstacleSet(shapes)
    for k in range(0, len(q0), 64):  # a block of agents at a time: bounded memory at any N
        a, b = q0[k:k + 64], slots[k:k + 64]
        steps = max(2, int(np.ceil(float(np.linalg.norm(b - a, axis=1).max()) / 0.05)) + 1)
        s = np.linspace(0.0, 1.0, steps)[:, None, None]
        if obs.query((a[None] + s * (b - a)[None]).reshape(-1, 3))[0].min() < reach_m:
            return True
    return False


def shifted_detours(cfg: FleetConfig, target: Vec, starts_enu_m: np.ndarray | None = None,
                    shapes: list | None = None) -> np.ndarray:
    """`control.clear_slots`: the detours b (N,K,3) on the windows
    `agents.control.tracking.PIN_WINDOWS` that keep the shifted law's straight paths (each
    agent from its start to its slot around the point `target`, along `pinned_progress`)
    clear of the obstacles and of each other (`agents.control.plan.plan_detours`), in the
    config's agent order. Every agent computes the same from the same fleet file."""
    return _memo(("detours", tuple(target)), cfg, starts_enu_m,
                 lambda: _shifted_detours(cfg, target, starts_enu_m, shapes)).copy()


def pinned_progress(s: np.ndarray) -> np.ndarray:
    """The share 1 − h_p(s) of its straight path that an agent of the pinned law has flown at
    s = t/t_f (the time base generator of the law (32))."""
    from agents.control.consensus import time_base_generator

    return 1.0 - time_base_generator(s, 1.0)[0]


def _shifted_detours(cfg: FleetConfig, target: Vec, starts_enu_m: np.ndarray | None,
                     shapes: list | None) -> np.ndarray:
    from agents.control.plan import plan_detours
    from agents.control.tracking import PIN_WINDOWS

    shapes = obstacle_shapes(cfg) if shapes is None else shapes
    off = cfg.offsets_enu_m()
    q0 = cfg.starts_enu_m() if starts_enu_m is None else np.asarray(starts_enu_m, np.float64)
    e = cfg.control.agent_ellipsoid
    return plan_detours(q0, np.asarray(target)[None] - off, (e.a_m, e.b_m, e.c_m),
                        float(np.sqrt(1.0 + e.security**2)) + PLAN_PAIR_MARGIN, shapes,
                        cfg.control.security_distance_m + PLAN_OBSTACLE_MARGIN_M,
                        PLAN_Z_FLOOR_M, pinned_progress, plan_box(cfg), PIN_WINDOWS,
                        (PLAN_PAIR_MARGIN, PLAN_OBSTACLE_MARGIN_M))


PLAN_FENCE_MARGIN_M = 1.0  # planned detours keep this far inside runtime.geofence


def plan_box(cfg: FleetConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """The box planned detours stay in: `runtime.geofence` less PLAN_FENCE_MARGIN_M (the fence
    itself clips every command, so a plan beyond it would only be flown short)."""
    g = cfg.runtime.geofence
    if g is None:
        return None
    return (np.asarray(g.min_enu_m, np.float64) + PLAN_FENCE_MARGIN_M,
            np.asarray(g.max_enu_m, np.float64) - PLAN_FENCE_MARGIN_M)


def pinned_detours(cfg: FleetConfig, params: ControlParams) -> dict[int, np.ndarray] | None:
    """A live agent's table of every agent's `shifted_detours` by id, for the law pinned to
    `params.pin_m` (None: no pin)."""
    if params.pin_m is None:
        return None
    return dict(zip(cfg.ids, shifted_detours(cfg, params.pin_m), strict=True))


def planned_obstacle_clearance(cfg: FleetConfig) -> float:
    """`control.clear_slots`: the nearest the planned paths from the config's starts come to
    an obstacle's surface (m; inf with nothing shifted)."""
    from agents.control.plan import planned_clearance
    from agents.control.tracking import PIN_WINDOWS

    target = shift_and_target(cfg)[1]
    if target is None:
        return float("inf")
    e = cfg.control.agent_ellipsoid
    return planned_clearance(cfg.starts_enu_m(), np.asarray(target)[None] - cfg.offsets_enu_m(),
                             shifted_detours(cfg, target), (e.a_m, e.b_m, e.c_m),
                             obstacle_shapes(cfg), profile=pinned_progress,
                             windows=PIN_WINDOWS)[1]


def tracking_law(cfg: FleetConfig) -> TrackingLaw:
    t = cfg.control.tracking
    return TrackingLaw(response(cfg), t.tf_s, t.k_p, 0.5 / cfg.control.rate_hz)


def obstacle_shape(ob) -> geo.Sphere | geo.Extrusion:
    if isinstance(ob, ColumnObstacle):
        return geo.column(ob.center_xy_m, ob.radius_m, ob.z_min_m, ob.z_max_m)
    if isinstance(ob, SphereObstacle):
        return geo.Sphere(tuple(ob.center_enu_m), ob.radius_m)
    if isinstance(ob, BoxObstacle):
        return geo.box(ob.min_enu_m, ob.max_enu_m)
    if isinstance(ob, PrismObstacle):
        return geo.prism(tuple(ob.vertices_xy_m), ob.z_min_m, ob.z_max_m)
    raise TypeError(f"unknown obstacle {ob!r}")


def obstacle_shapes(cfg: FleetConfig) -> list:
    return [obstacle_shape(ob) for ob in cfg.obstacles]


def graph_adjacency(cfg: FleetConfig) -> sp.csr_matrix:
    """The fleet's graph as a scipy sparse matrix (the simulator's, for large fleets)."""
    pairs, weights = cfg.edge_indices()
    return adjacency(len(cfg.agents), pairs, weights)


def graph_csr(cfg: FleetConfig) -> Csr:
    """The fleet's graph, numpy only (what the live processes use)."""
    pairs, weights = cfg.edge_indices()
    return csr(len(cfg.agents), pairs, weights)


def neighbour_table(a: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Padded neighbour table for vectorised consensus: (idx (N,M) int, weight (N,M)).

    Padded slots point at the agent itself with weight 0.
    """
    import scipy.sparse as sp

    a = sp.csr_matrix(a)
    n = a.shape[0]
    deg = np.diff(a.indptr)
    m = int(deg.max()) if n else 0
    idx = np.tile(np.arange(n)[:, None], (1, max(m, 1)))
    w = np.zeros((n, max(m, 1)))
    for i in range(n):
        s, e = a.indptr[i], a.indptr[i + 1]
        idx[i, : e - s] = a.indices[s:e]
        w[i, : e - s] = a.data[s:e]
    return idx, w


def mission_plan(cfg: FleetConfig, steps: list | None = None) -> MissionPlan | None:
    """The fleet file's `mission:` as a plan on the mission's clock (`agents.control.mission`);
    None without one (the law alone: one formation). Every agent builds the same plan from the
    same file. A generated shape's slots go to the agents in the order of least total squared
    travel from the slots of the step before (scipy's assignment: deterministic). `steps`:
    the mission's steps as amended in flight (`agents.mission_amend`), the file's by default."""
    steps_in = cfg.mission if steps is None else steps
    if steps_in is None:
        return None
    from scipy.optimize import linear_sum_assignment

    from agents.control.mission import build_plan
    from agents.control.shapes import slots

    ids, n = cfg.ids, len(cfg.agents)
    off = cfg.offsets_enu_m()
    tf = cfg.control.tf_s if cfg.control.tf_s is not None else cfg.control.predefined.tf_s
    steps, first_offsets, first_at = [], None, None
    gone: set[int] = set()  # rows left out by now (`without`): they keep their offsets
    for item in steps_in:
        kind = next(iter(type(item).model_fields))
        spec = getattr(item, kind)
        if kind in ("form", "reshape"):
            gone |= {ids.index(i) for i in spec.without if i in ids}
            keep = np.array([k for k in range(n) if k not in gone], np.int64)
            new = None
            if spec.offsets is not None:
                new = off.copy()
                for k, i in enumerate(ids):
                    if i in spec.offsets:
                        new[k] = spec.offsets[i]
            elif spec.shape is not None and keep.size:
                sl = slots(spec.shape.kind, keep.size, spec.shape.spacing_m,
                           spec.shape.axis_enu)
                prev = -off[keep]  # each agent's slot relative to the point, the step before
                cost = ((prev[:, None, :] - sl[None, :, :]) ** 2).sum(axis=2)
                rows, cols = linear_sum_assignment(cost)
                new = off.copy()
                new[keep[rows]] = -sl[cols]
            if new is not None:
                off = new
            if first_offsets is None:
                first_offsets, first_at = off, getattr(spec, "at_enu_m", None)
            steps.append((kind, {"tf_s": spec.tf_s, "offsets": new,
                                 "at": getattr(spec, "at_enu_m", None),
                                 "out": tuple(sorted(gone))}))
        elif kind == "move":
            steps.append((kind, {"through": spec.through_enu_m, "speed": spec.speed_m_s,
                                 "leg_s": spec.leg_s}))
        elif kind == "hold":
            steps.append((kind, {"s": spec.s}))
        else:
            steps.append((kind, {}))
    if first_offsets is None:
        first_offsets = off
    point0 = np.asarray(first_at, np.float64) if first_at is not None else \
        (cfg.starts_enu_m() + first_offsets).mean(axis=0)  # what (32) converges to
    return build_plan(cfg.offsets_enu_m(), point0, steps, tf)


def graph_by_id(cfg: FleetConfig) -> dict[int, list[tuple[int, float]]]:
    """The fleet file's graph as id -> [(neighbour id, weight)] (what
    `agents.control.mission.repaired_weights` repairs)."""
    adj, ids = graph_csr(cfg), cfg.ids
    return {j: [(ids[m], float(x)) for m, x in zip(adj.indices[adj.indptr[k]:adj.indptr[k + 1]],
                                                   adj.data[adj.indptr[k]:adj.indptr[k + 1]],
                                                   strict=True)]
            for k, j in enumerate(ids)}
