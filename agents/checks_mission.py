"""The checks of a fleet file's `mission:` that need the whole fleet (agents.checks calls
them): what the mission law flies (the predefined law), the order of steps, the agents the
offsets name, and every step's slots — apart (the agents' safety distance) and clear of the
obstacles where the formation holds them (a move's slots pass obstacles by avoidance; where
it stops, they must be clear)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from agents.config import FleetConfig


def mission_problems(cfg: FleetConfig, amended: bool = False) -> list[tuple[str, str]]:
    """`amended`: a mission amended in flight (`agents.mission_amend`), where steps may leave
    lost agents out (`without`, the ground's `reassign_slots`)."""
    out: list[tuple[str, str]] = _reserve_problems(cfg)
    if cfg.reassign_slots and cfg.on_agent_loss != "continue":
        out.append(("reassign_slots", "reassigns the slots of the agents lost in a mission "
                    "flown on: it needs on_agent_loss: continue (and a mission:)"))
    if cfg.mission is None:
        if cfg.on_agent_loss == "continue":
            out.append(("on_agent_loss", "continue needs a mission: (without one the fleet "
                        "forms once and lands; a loss lands it)"))
        return out
    if cfg.control.law != "predefined":
        out.append(("control.law", f"a mission flies the predefined law's time base: law "
                    f"{cfg.control.law} has no mission (use law: predefined)"))
    if cfg.control.clear_slots:
        out.append(("control.clear_slots", "a mission pins the formation to its own points: "
                    "turn clear_slots off and give the form step's at_enu_m"))
    if any(a.static for a in cfg.agents):
        out.append(("agents", "a mission moves every agent: no `static: true` agents"))
    kinds = [next(iter(type(s).model_fields)) for s in cfg.mission]
    if kinds[0] != "form":
        out.append(("mission[0]", f"the first step must be form: (this is {kinds[0]}:)"))
    for k, kind in enumerate(kinds):
        if kind == "land" and k != len(kinds) - 1:
            out.append((f"mission[{k}]", "land: must be the last step"))
    ids, gone = set(cfg.ids), set()
    for k, (kind, step) in enumerate(zip(kinds, cfg.mission, strict=True)):
        spec = getattr(step, kind)
        without = set(getattr(spec, "without", ()))
        if without and not amended:
            out.append((f"mission[{k}].{kind}.without", "leaves out agents lost in flight "
                        "(the ground's reassign_slots): a fleet file's mission flies them all"))
        elif without - ids:
            out.append((f"mission[{k}].{kind}.without", f"not in agents "
                        f"{sorted(without - ids)}"))
        gone |= without & ids
        if gone and gone == ids:
            out.append((f"mission[{k}].{kind}.without", "leaves out every agent"))
        offsets = getattr(spec, "offsets", None)
        if offsets is not None and (ids - gone - set(offsets) or set(offsets) - ids):
            missing, extra = sorted(ids - gone - set(offsets)), sorted(set(offsets) - ids)
            out.append((f"mission[{k}].{kind}.offsets", "needs one offset per agent" +
                        (f"; missing {missing}" if missing else "") +
                        (f"; not in agents {extra}" if extra else "")))
    if out:
        return out
    return _slot_problems(cfg, kinds)


def _reserve_problems(cfg: FleetConfig) -> list[tuple[str, str]]:
    """A reserve (`agents[i].reserve`) joins a flying mission: its neighbours fly without
    it until it has, as they fly without a lost agent."""
    out = []
    for i, a in enumerate(cfg.agents):
        if not a.reserve:
            continue
        if cfg.mission is None or cfg.on_agent_loss != "continue":
            out.append((f"agents[{i}].reserve", "a reserve joins a flying mission: it needs "
                        "a mission: and on_agent_loss: continue (its neighbours fly without "
                        "it until it joins)"))
        if a.static:
            out.append((f"agents[{i}].reserve", "a reserve joins the formation: not static"))
    if cfg.agents and all(a.reserve for a in cfg.agents):
        out.append(("agents", "every agent is a reserve: none would fly the mission"))
    elif any(a.reserve for a in cfg.agents):
        from agents.assemble import graph_by_id
        from agents.control.mission import repaired_weights

        # each agent that flies from the start hears someone on the graph repaired around
        # the reserves (as its live agent repairs it), or it would pause until a join
        reserves = {a.id for a in cfg.agents if a.reserve}
        graph = graph_by_id(cfg)
        alone = [a.id for a in cfg.agents if not a.reserve and graph.get(a.id) and not
                 [j for j, _ in repaired_weights(graph, a.id, reserves) if j not in reserves]]
        if alone:
            out.append(("graph", f"agents {alone} have no neighbour but reserves: they would "
                        "not fly the mission until one joins"))
    return out


def _slot_problems(cfg: FleetConfig, kinds: list[str]) -> list[tuple[str, str]]:
    from agents.assemble import mission_plan, obstacle_shapes

    try:
        plan = mission_plan(cfg)
    except ValueError as exc:  # a shape that cannot be made
        return [("mission", str(exc))]
    ell = cfg.control.agent_ellipsoid
    radii = np.array([a.body_radius_m for a in cfg.agents])
    shapes = obstacle_shapes(cfg)
    ids, out = cfg.ids, []
    out += _speed_problems(cfg, plan, kinds)
    stops = []  # (where, slots): where the formation stops (every waypoint, every step's end)
    for st in plan.steps:
        if st.kind == "land":
            continue
        where = f"mission[{st.index}].{kinds[st.index]}"
        for leg in st.legs[:-1]:
            stops.append((where, leg.end[None] - st.offsets, False, st.out))
        stops.append((where, st.end_point[None] - st.offsets, True, st.out))
    for where, slots, pairs, gone in stops:
        if gone:  # agents left out (lost): their slots are no one's
            slots = slots.copy()
            slots[list(gone)] = np.nan
        d = slots[:, None] - slots[None]
        rho = np.nan_to_num(_rho(cfg, d), nan=1e9) + np.eye(len(ids)) * 1e9
        i, j = np.unravel_index(int(np.argmin(rho)), rho.shape)
        if pairs and rho[i, j] < 1.0 + ell.security**2:
            out.append((where, f"slots of agents {ids[i]} and {ids[j]} are "
                        f"{np.linalg.norm(d[i, j]):.2f} m apart, inside the agents' safety "
                        "distance"))
        for ob, shape in zip(cfg.obstacles, shapes, strict=True):
            sd = shape.nearest(np.nan_to_num(slots)).signed - radii
            sd[list(gone)] = np.inf
            bad = np.nonzero(sd < cfg.control.security_distance_m)[0]
            if bad.size:
                a = int(bad[np.argmin(sd[bad])])
                out.append((where, f"agent {ids[a]}'s slot is {sd[a] + radii[a]:.2f} m from "
                            f"obstacle {ob.name or type(ob).__name__}'s surface, within "
                            f"control.security_distance_m {cfg.control.security_distance_m:g} "
                            f"m (move the step's point)"))
        if cfg.runtime.geofence is not None:
            lo = np.asarray(cfg.runtime.geofence.min_enu_m)
            hi = np.asarray(cfg.runtime.geofence.max_enu_m)
            outside = np.nonzero(((slots < lo) | (slots > hi)).any(axis=1))[0]  # (NaN: no)
            if outside.size:
                out.append((where, f"slots of agents {[ids[a] for a in outside.tolist()]} "
                            "are outside runtime.geofence"))
    return list(dict.fromkeys(out))


def _rho(cfg: FleetConfig, d: np.ndarray) -> np.ndarray:
    """The agents' ellipsoid metric of displacements d (..., 3): < 1 + security² is inside
    their safety distance."""
    e = cfg.control.agent_ellipsoid
    return np.einsum("...k,k,...k->...", d, np.array([1 / e.a_m**2, 1 / e.b_m**2,
                                                      1 / e.c_m**2]), d)


def _speed_problems(cfg: FleetConfig, plan, kinds: list[str]) -> list[tuple[str, str]]:
    """A step faster than the velocity limits allow: its predefined time (a form or reshape:
    each slot's path under the cubic TBG, peak 1.5·d/t_f) or its legs (peak speed_m_s, or
    2.1875·L/leg_s) would be a promise the saturated command cannot keep."""
    from agents.assemble import velocity_limits
    from agents.control.limits import tf_feasibility
    from agents.control.mission import SEPTIC_PEAK

    limits = velocity_limits(cfg.control)
    out, where_from = [], cfg.starts_enu_m()
    for k, st in enumerate(plan.steps):
        if st.kind == "land":
            continue
        where = f"mission[{st.index}].{kinds[st.index]}"
        slots = st.end_point[None] - st.offsets
        if st.tf_s > 0.0:
            start = where_from if k == 0 else \
                plan.steps[k - 1].end_point[None] - plan.steps[k - 1].offsets
            move = slots - start
            move[list(st.out)] = 0.0  # (left out: not flown)
            f = tf_feasibility(move, st.tf_s, limits)
            if not f.ok:
                out.append((f"{where}.tf_s", f"{st.tf_s:g} s asks agent "
                            f"{cfg.ids[f.worst_agent]} for {f.peak_speed_m_s:.2f} m/s; the "
                            f"velocity limits allow {f.allowed_speed_m_s:.2f}: tf_s ≥ "
                            f"{f.min_tf_s:.2f} s"))
        for leg in st.legs:
            d = (leg.end - leg.start)[None]
            # the septic leg's peak, as the cubic TBG's of an equivalent displacement
            f = tf_feasibility(d * SEPTIC_PEAK / 1.5, leg.t1_s - leg.t0_s, limits)
            if not f.ok:
                out.append((where, f"a leg asks for {f.peak_speed_m_s:.2f} m/s; the velocity "
                            f"limits allow {f.allowed_speed_m_s:.2f} along it"))
                break
    return out


def keep_out_problems(cfg: FleetConfig, plan, first: int, points: np.ndarray
                      ) -> list[tuple[str, str]]:
    """Where a stop of step `first` or a later one (every waypoint, every step's end) has the
    slot of an agent not left out within the agents' safety distance of one of `points`
    (M,3): the last known positions of agents lost (`gcs.mission_watch.SlotReassignment`)."""
    ell = cfg.control.agent_ellipsoid
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    out = []
    for st in plan.steps[first:]:
        if st.kind == "land":
            continue
        keep = [k for k in range(len(cfg.ids)) if k not in st.out]
        for end in [leg.end for leg in st.legs[:-1]] + [st.end_point]:
            slots = end[None] - st.offsets[keep]
            d = slots[:, None] - pts[None]
            rho = _rho(cfg, d)
            i, j = np.unravel_index(int(np.argmin(rho)), rho.shape)
            if rho[i, j] < 1.0 + ell.security**2:
                out.append((f"mission[{st.index}]", f"agent {cfg.ids[keep[i]]}'s new slot is "
                            f"{np.linalg.norm(d[i, j]):.2f} m from where a lost agent was last "
                            "reported, inside the agents' safety distance"))
                break
    return out
