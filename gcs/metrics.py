"""The one definition of every number a run reports, simulated or flown.

Inputs are sampled trajectories in the fleet ENU frame: times t (T,) in seconds from the
formation start t0, true positions q (T,N,3), commanded velocities u (T,N,3), the offsets v_i
(N,3). The formation error at a sample is the largest ‖q_vi − mean(q_v)‖ over agents (m).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
REST_SPEED_M_S = 0.02  # "at rest": every vehicle slower than this ...
REST_WINDOW_S = 1.0  # ... over the last second of the run


def formation_error(q_v: FloatArray) -> FloatArray:
    """Largest distance of a virtual agent from the virtual agents' mean. (T,N,3) → (T,)."""
    centre = q_v.mean(axis=1, keepdims=True)
    return np.linalg.norm(q_v - centre, axis=2).max(axis=1)


def convergence_time(t: FloatArray, err: FloatArray, tol: float) -> float | None:
    """First time after which err stays ≤ tol; None if it never settles."""
    above = np.nonzero(err > tol)[0]
    if above.size == 0:
        return float(t[0])
    last = above[-1]
    return None if last + 1 >= t.size else float(t[last + 1])


def value_at(t: FloatArray, x: FloatArray, when: float) -> float | None:
    if when < t[0] or when > t[-1]:
        return None
    return float(x[int(np.argmin(np.abs(t - when)))])


def min_pair_distances(q: FloatArray) -> tuple[FloatArray, NDArray[np.int64]]:
    """Per sample, each agent's nearest other agent: (distance (T,N) m, its index (T,N))."""
    t_n, n, _ = q.shape
    dist = np.full((t_n, n), np.inf)
    idx = np.zeros((t_n, n), np.int64)
    if n < 2:
        return dist, idx
    if n <= 64:  # all pairs, in chunks of samples
        eye = np.eye(n, dtype=bool)
        step = max(1, 2_000_000 // (n * n))
        for k0 in range(0, t_n, step):
            blk = q[k0 : k0 + step]
            d = np.sqrt(((blk[:, :, None, :] - blk[:, None, :, :]) ** 2).sum(axis=3))
            d[:, eye] = np.inf
            idx[k0 : k0 + step] = d.argmin(axis=2)
            dist[k0 : k0 + step] = d.min(axis=2)
        return dist, idx
    from scipy.spatial import cKDTree  # only for large fleets: its import costs 0.5 s CPU

    for k in range(t_n):
        d, i = cKDTree(q[k]).query(q[k], k=2)
        dist[k], idx[k] = d[:, 1], i[:, 1]
    return dist, idx


def collisions(t: FloatArray, q: FloatArray, radii: FloatArray, shapes: list,
               ids: list[int]) -> tuple[list[dict[str, Any]], float, float]:
    """Contacts closer than the body radii, and (min agent distance, min obstacle clearance)."""
    out: list[dict[str, Any]] = []
    dist, idx = min_pair_distances(q)
    min_agent = float(dist.min()) if np.isfinite(dist).any() else None
    # agent–agent: the nearest neighbour suffices for contact with equal radii; check pairs
    contact_pairs: dict[tuple[int, int], tuple[float, float]] = {}
    hits = np.nonzero(dist < (radii[None, :] + radii[idx]))
    for k, i in zip(*hits, strict=True):
        j = int(idx[k, i])
        key = (min(i, j), max(i, j))
        if key not in contact_pairs or dist[k, i] < contact_pairs[key][1]:
            contact_pairs[key] = (float(t[k]), float(dist[k, i]))
    for (i, j), (tk, dk) in sorted(contact_pairs.items()):
        out.append({"kind": "agents", "agents": [ids[i], ids[j]], "t_s": tk,
                    "distance_m": dk})
    min_clear = None
    flat = q.reshape(-1, 3)
    for k, s in enumerate(shapes):
        sd = s.nearest(flat).signed.reshape(q.shape[:2])
        m = float(sd.min())
        min_clear = m if min_clear is None else min(min_clear, m)
        for i in np.nonzero((sd < radii[None, :]).any(axis=0))[0]:
            kk = int(np.argmin(sd[:, i]))
            out.append({"kind": "obstacle", "agent": ids[int(i)], "obstacle": k,
                        "t_s": float(t[kk]), "clearance_m": float(sd[kk, i])})
    return out, min_agent, min_clear


def activations(h: FloatArray) -> int:
    """How many times an agent's avoidance switched on (h leaving 0). h (T,N)."""
    on = h > 0.0
    return int(np.count_nonzero(on[1:] & ~on[:-1]) + np.count_nonzero(on[0]))


ENCOUNTER_GAP_S = 0.5  # avoidance off for less than this and on again: the same encounter


def switching(t: FloatArray, on: NDArray[np.bool_], gap_s: float = ENCOUNTER_GAP_S
              ) -> tuple[int, int]:
    """(switch-ons, encounters) of avoidance over a run: `on` (T,N) avoidance acting. An
    encounter is a stretch of acting whose gaps are all shorter than `gap_s`; avoidance that
    does not chatter switches on once per encounter, and the ratio says how much it does."""
    ons = encounters = 0
    for k in range(on.shape[1]):
        a = on[:, k]
        starts = np.flatnonzero(a & ~np.concatenate(([False], a[:-1])))
        ends = np.flatnonzero(a & ~np.concatenate((a[1:], [False])))  # last acting sample
        ons += starts.size
        if starts.size:  # how long it was off: from its first sample off to the next on
            gaps = t[starts[1:]] - t[ends[:-1] + 1]
            encounters += 1 + int(np.count_nonzero(gaps >= gap_s))
    return ons, encounters


def run_metrics(
    *, law: str, tf_s: float | None, t: FloatArray, q: FloatArray, u: FloatArray,
    v: FloatArray | None, offsets: FloatArray, h: FloatArray | None, radii: FloatArray,
    shapes: list, ids: list[int], tolerance_m: float, acting: NDArray[np.bool_] | None = None,
) -> dict[str, Any]:
    """Every figure of a run's metrics.json (the keys are listed in the README, "What a simulated
    run writes")."""
    q_v = q + offsets[None]
    err = formation_error(q_v)
    conv = convergence_time(t, err, tolerance_m)
    cols, min_agent, min_clear = collisions(t, q, radii, shapes, ids)
    speed = np.linalg.norm(u, axis=2)
    if t.size > 1:
        du = np.diff(u, axis=0) / np.diff(t)[:, None, None]
        max_acc = float(np.linalg.norm(du, axis=2).max())
    else:
        max_acc = 0.0
    vel = v if v is not None else u
    tail = t >= t[-1] - REST_WINDOW_S
    at_rest = bool(np.linalg.norm(vel[tail], axis=2).max() < REST_SPEED_M_S)
    finished = bool(err[-1] <= tolerance_m)
    ons, enc = switching(t, acting) if acting is not None else (None, None)
    return {
        "law": law,
        "agents": len(ids),
        "tf_s": tf_s,
        "duration_s": float(t[-1] - t[0]),
        "tolerance_m": tolerance_m,
        "formation_error_initial_m": float(err[0]),
        "formation_error_at_tf_m": value_at(t, err, tf_s) if tf_s is not None else None,
        "formation_error_final_m": float(err[-1]),
        "convergence_time_s": conv,
        "consensus_point_m": [float(x) for x in q_v[-1].mean(axis=0)],
        "min_agent_distance_m": min_agent,
        "min_obstacle_clearance_m": min_clear,
        "collisions": cols,
        "max_speed_m_s": float(speed.max()),
        "max_accel_m_s2": max_acc,
        "avoidance_activations": activations(h) if h is not None else None,
        "avoidance_encounters": enc,
        "avoidance_switches_per_encounter": (ons / enc) if enc else None,
        "deadlocked": (not finished) and at_rest,
    }


def loop_figures(rec: np.ndarray, t0: float, t1: float, rate_hz: float,
                 formation: int) -> dict[str, Any]:
    """The live loop's figures over the formation (wall-clock stamps t0..t1), from the beacons
    the ground kept (records of `agents.wire.STATE_DTYPE`): the age of the oldest neighbour
    datum each period used (ms: p50, p99, max; what the agent's own beacon says it used), and
    the share of control periods that missed their deadline (per agent, from the count its
    beacons carry: the largest share, and the fleet's mean). `formation`: the lifecycle value
    of FORMATION (only those periods count)."""
    window = rec[(rec["stamp_s"] >= t0) & (rec["stamp_s"] <= t1) & (rec["lifecycle"] == formation)]
    ages = window["neighbour_age_s"].astype(np.float64)
    ages = ages[np.isfinite(ages) & (ages >= 0.0)] * 1e3
    shares = []
    for aid in np.unique(window["agent_id"]):
        mine = window[window["agent_id"] == aid]
        span = float(mine["stamp_s"].max() - mine["stamp_s"].min())
        if span <= 0.0:
            continue
        missed = int(mine["missed_deadlines"].max()) - int(mine["missed_deadlines"].min())
        shares.append(missed / max(1.0, span * rate_hz))
    q = (lambda p: round(float(np.percentile(ages, p)), 1)) if ages.size else (lambda p: None)
    return {"neighbour_age_ms": {"p50": q(50), "p99": q(99),
                                 "max": round(float(ages.max()), 1) if ages.size else None},
            "missed_deadline_share": {
                "max": round(max(shares), 4) if shares else None,
                "mean": round(float(np.mean(shares)), 4) if shares else None}}


def without_lost(m: dict[str, Any], t: FloatArray, q: FloatArray, offsets: FloatArray,
                 ids: list[int], lost, tolerance_m: float,
                 tf_s: float | None, u: FloatArray | None = None,
                 v: FloatArray | None = None) -> dict[str, Any]:
    """A run's formation figures (`run_metrics`' formation_error_*, convergence_time_s,
    consensus_point_m, and with the commands `u` and velocities `v` max_speed_m_s,
    max_accel_m_s2, deadlocked) over the agents never lost (`lost`: their ids): a lost agent's
    vehicle landed off its slot is no formation error of the others, its stop no command of
    theirs. Its contacts stay counted."""
    keep = np.array([i not in lost for i in ids])
    if not keep.any():
        return m
    q_v = q[:, keep] + offsets[keep][None]
    err = formation_error(q_v)
    m = dict(m)
    m.update({"formation_error_initial_m": float(err[0]),
              "formation_error_at_tf_m": value_at(t, err, tf_s) if tf_s is not None else None,
              "formation_error_final_m": float(err[-1]),
              "convergence_time_s": convergence_time(t, err, tolerance_m),
              "consensus_point_m": [float(x) for x in q_v[-1].mean(axis=0)]})
    if u is not None and t.size > 1:  # what the agents sent (not a lost vehicle's stop)
        uk = u[:, keep]
        m["max_speed_m_s"] = float(np.linalg.norm(uk, axis=2).max())
        m["max_accel_m_s2"] = float(np.linalg.norm(np.diff(uk, axis=0) / np.diff(t)[:, None, None],
                                                   axis=2).max())
    if v is not None and m.get("deadlocked") is not None:
        tail = t >= t[-1] - REST_WINDOW_S
        at_rest = bool(np.linalg.norm(v[tail][:, keep], axis=2).max() < REST_SPEED_M_S)
        m["deadlocked"] = bool(err[-1] > tolerance_m) and at_rest
    return m


FAR_M = 1e6  # `mission_steps`: where a lost agent's samples are put (no contact, no nearest)
JUMP_WINDOW_S = 0.1  # a step's start: the largest command change between samples this near it


def mission_steps(plan, t: FloatArray, q: FloatArray, u: FloatArray, radii: FloatArray,
                  shapes: list, ids: list[int], lost_at_s: dict[int, float] | None = None,
                  truth: bool = False, joined_at_s: dict[int, float] | None = None
                  ) -> list[dict[str, Any]]:
    """The figures of each step of a mission (`agents.control.mission.MissionPlan`): at the
    step's end (its t_f for a form or reshape) the formation error of the step's offsets
    (`formation_error`) and the slot error (the largest ‖q_vi − c‖, how far the formation is
    from its reference), over the step the contacts, the closest agents and obstacle, the
    largest commanded acceleration, and the command's jump across the step's start (how
    continuous the velocity is from one step to the next: its largest change from one sample
    to the next within JUMP_WINDOW_S of the start, m/s). An agent lost (`lost_at_s`, agent
    id -> time since t0) counts in the formation figures of no step that ends after that, and
    in the contacts until then (a flight: its last beacons are not where its vehicle lands) or
    all along (`truth`: the simulator's positions are its vehicle's). A reserve (`joined_at_s`:
    id -> when it joined the formation, inf: never) counts in the formation figures of the
    steps that end after it joined, in the contacts all along."""
    lost_at_s, joined_at_s = lost_at_s or {}, joined_at_s or {}
    out: list[dict[str, Any]] = []
    for k, st in enumerate(plan.steps):
        if st.kind == "land":
            continue
        win = (t >= st.t0_s) & (t <= st.t1_s)
        row: dict[str, Any] = {"step": st.index, "kind": st.kind, "t0_s": round(st.t0_s, 3),
                               "t1_s": round(st.t1_s, 3)}
        if st.tf_s > 0.0:
            row["tf_s"] = round(st.tf_s, 3)
        here = np.array([lost_at_s.get(i, np.inf) > st.t1_s >= joined_at_s.get(i, -np.inf)
                         for i in ids])
        if not win.any() or not here.any():
            row["flown"] = False
            out.append(row)
            continue
        end = int(np.nonzero(t <= st.t1_s)[0][-1])
        c, _ = plan.reference(st.t1_s, k)
        qv = q[end, here] + st.offsets[here]
        row["formation_error_at_end_m"] = round(float(formation_error(qv[None])[0]), 4)
        row["slot_error_at_end_m"] = round(float(np.linalg.norm(qv - c, axis=1).max()), 4)
        # every agent counts until it was lost (a contact may be why it was): after, its
        # samples are put far apart (its last beacons are not where its vehicle landed)
        qw = q[win].copy()
        for k, i in enumerate(ids):
            after = t[win] > lost_at_s.get(i, np.inf)
            if not truth:
                qw[after, k] = FAR_M * (k + 1)
        cols, min_agent, min_clear = collisions(t[win], qw, radii, shapes, ids)
        row["contacts"] = cols
        row["min_agent_distance_m"] = None if min_agent is None else round(min_agent, 3)
        row["min_obstacle_clearance_m"] = None if min_clear is None else round(min_clear, 3)
        uw, tw = u[win][:, here], t[win]
        acc = 0.0
        if tw.size > 1:
            acc = float((np.linalg.norm(np.diff(uw, axis=0), axis=2) /
                         np.diff(tw)[:, None]).max())
        row["max_accel_m_s2"] = round(acc, 3)
        near = np.nonzero(np.abs(t - st.t0_s) <= JUMP_WINDOW_S)[0]
        if st.t0_s > t[0] and near.size > 1:
            du = np.linalg.norm(np.diff(u[near][:, here], axis=0), axis=2)
            row["command_jump_at_start_m_s"] = round(float(du.max()), 4)
        out.append(row)
    return out
