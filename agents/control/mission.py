"""A mission flown by the consensus of virtual agents: formation tracking of a moving reference
(the seed's future work), step by step, each step in predefined time (beyond the seed).

Every agent knows the mission (the fleet file) and the common clock (t since t0), so it knows
the formation's reference point c(t) and its velocity ċ(t) without anyone sending positions.
The plan is a list of steps on that clock (`MissionPlan`); each fixes the offsets v_i flown
(so q_vi = q_i + v_i) and the reference:

- ``form`` / ``reshape`` (duration t_f): c constant. With s the step's own time base and q_vi(T)
  the virtual position latched at the step's start T, each virtual agent flies
  r_i(t) = h_p q_vi(T) + (1 − h_p) c (h_p the cubic TBG of Section 4.2 over t_f). The law is
  (32) on the step's time, its feed-forward −ḣ_p e_vi(T) swapped for the path's
  ṙ_i = ḣ_p (q_vi(T) − c), and a pin PIN_WEIGHT·k_f (r_i − q_vi): the reference is one more
  neighbour, of every agent, with that weight:

      u_i = ṙ_i + k_f (e_vi − h_p e_vi(T)) + w_p k_f (r_i − q_vi).

  On r every feedback term is 0, at T the command is ṙ_i(T) = 0 (ḣ_p(0) = 0 and e_v − h_p e_v(T)
  = 0), and at t_f h_p = ḣ_p = 0: every agent is at its slot c − v_i in the predefined time
  (for the ideal vehicle, exactly; (32)'s proof with the pin added, each mode's decay rate
  k_f (λ + w_p)).
- ``move``: c(t) through the waypoints, each leg from rest to rest on the septic step φ (zero
  velocity, acceleration and jerk at both ends, `agents.control.tracking.septic`), h_p = 0:

      u_i = ċ + k_f e_vi + w_p k_f (c − q_vi).

- ``hold``: c constant, h_p = 0.

Between steps the command is continuous up to what is left of the last step's error: at a
step's end h_p = ḣ_p = ċ = 0, at the next one's start the terms that change (the offsets in
e_v, the pin's reference) are latched so that each is 0 there. A reshape's new offsets make e_v
jump; (32)'s k_f (e_v − h_p e_v(T)) is 0 at T whatever the jump.

Because every agent is pinned to c(t), the formation reaches the reference on any graph, even
one an agent's loss has cut in two (each mode decays at least at w_p k_f): the graph's
consensus keeps the agents together on the way (the seed's role for it), the pin brings the
whole formation to the reference. Pure numpy; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.control.consensus import tbg_scalar
from agents.control.tracking import septic

FloatArray = NDArray[np.float64]
SEPTIC_PEAK = 2.1875  # the septic step's largest slope, φ'(½) = 35/16: a leg's peak speed is
# SEPTIC_PEAK · length / duration
# the reference's weight beside the graph's: every mode of the loop decays at least at
# k_f × this, the formation's offset from its reference (what avoidance's detours around a
# column leave) among them. In `gcs sim --dynamics px4` of configs/mission_ring_line.yaml the
# slot error at the end of its move is 0.52 m at ½ (the clear_slots pin's weight), 0.23 m at 1,
# 0.14 m at 1.5; the checks hold k_f (λ_max + this) below PX4's stable rate (agents.checks)
PIN_WEIGHT = 1.0


@dataclass(frozen=True)
class Leg:
    """c(t) from `start` to `end` on the septic step, t in [t0_s, t1_s] (since t0)."""

    t0_s: float
    t1_s: float
    start: FloatArray  # (3,)
    end: FloatArray  # (3,)


@dataclass(frozen=True)
class Step:
    """One step on the mission's clock (seconds since t0)."""

    kind: str  # form | move | hold | reshape | land
    index: int  # its place in the fleet file's `mission:` list
    t0_s: float
    t1_s: float
    offsets: FloatArray  # (N,3) v_i of every agent (fleet file order) during the step
    point: FloatArray  # (3,) c at the step's start (and all through it but a move)
    legs: tuple[Leg, ...] = ()
    out: tuple[int, ...] = ()  # rows (fleet file order) left out by now (`without`)

    @property
    def tf_s(self) -> float:
        """The predefined time of a form or reshape (its duration); 0 for the others."""
        return self.t1_s - self.t0_s if self.kind in ("form", "reshape") else 0.0

    @property
    def end_point(self) -> FloatArray:
        return self.legs[-1].end if self.legs else self.point


@dataclass(frozen=True)
class MissionPlan:
    """The steps in order; the last ends at `end_s` (a final `land` takes no time: the fleet
    lands once the mission's last motion is over)."""

    steps: tuple[Step, ...]

    @property
    def end_s(self) -> float:
        return self.steps[-1].t1_s

    def index_at(self, t_s: float) -> int:
        """The step flying at t (the first before its start, the last motion after the end)."""
        k = 0
        for i, st in enumerate(self.steps):
            if st.kind == "land":
                break
            if t_s >= st.t0_s:
                k = i
        return k

    def reference(self, t_s: float, k: int | None = None) -> tuple[FloatArray, FloatArray]:
        """(c(t), ċ(t)), both (3,), of step k (the one at t by default)."""
        st = self.steps[self.index_at(t_s) if k is None else k]
        for leg in st.legs:
            if t_s < leg.t1_s:
                if t_s <= leg.t0_s:
                    return leg.start, np.zeros(3)
                dur = leg.t1_s - leg.t0_s
                p, d1, _, _ = septic(np.array([(t_s - leg.t0_s) / dur]))
                d = leg.end - leg.start
                return leg.start + float(p[0]) * d, (float(d1[0]) / dur) * d
        return st.end_point, np.zeros(3)


def build_plan(offsets0: FloatArray, point0: FloatArray, steps: list[tuple[str, dict]],
               tf_default_s: float) -> MissionPlan:
    """The plan of a mission: `steps` as (kind, spec) with specs already resolved to numbers —
    form/reshape: {"tf_s", "offsets" (N,3) or None (keep), "at" (3,) or None (keep), "out"
    (rows left out from it on, added to those before)};
    move: {"through" (K,3), "speed" or "leg_s" (K,)}; hold: {"s"}; land: {}. `offsets0` the
    fleet file's offsets (N,3), `point0` the first form's point unless it names one."""
    out: list[Step] = []
    t, off, c = 0.0, np.asarray(offsets0, np.float64), np.asarray(point0, np.float64)
    gone: tuple[int, ...] = ()
    for i, (kind, spec) in enumerate(steps):
        if kind in ("form", "reshape"):
            off = off if spec.get("offsets") is None else np.asarray(spec["offsets"], np.float64)
            c = c if spec.get("at") is None else np.asarray(spec["at"], np.float64)
            tf = float(spec.get("tf_s") or tf_default_s)
            gone = tuple(sorted(set(gone) | set(spec.get("out", ()))))
            out.append(Step(kind, i, t, t + tf, off, c, (), gone))
            t += tf
        elif kind == "move":
            legs, t_leg, here = [], t, c
            through = np.asarray(spec["through"], np.float64).reshape(-1, 3)
            for j, p in enumerate(through):
                length = float(np.linalg.norm(p - here))
                if spec.get("leg_s") is not None:
                    dur = float(spec["leg_s"][j])
                else:
                    dur = max(SEPTIC_PEAK * length / float(spec["speed"]), 1e-3)
                legs.append(Leg(t_leg, t_leg + dur, here, p))
                t_leg, here = t_leg + dur, p
            out.append(Step(kind, i, t, t_leg, off, c, tuple(legs), gone))
            t, c = t_leg, here
        elif kind == "hold":
            out.append(Step(kind, i, t, t + float(spec["s"]), off, c, (), gone))
            t += float(spec["s"])
        elif kind == "land":
            out.append(Step(kind, i, t, t, off, c, (), gone))
        else:
            raise ValueError(f"unknown mission step {kind!r}")
    return MissionPlan(tuple(out))


def offset_change(plan: MissionPlan, k: int) -> FloatArray:
    """Δv (N,3): how step k changes the offsets from the step before (0 for the first)."""
    return plan.steps[k].offsets - plan.steps[k - 1].offsets if k > 0 else \
        np.zeros_like(plan.steps[k].offsets)


def step_latch(plan: MissionPlan, k: int, rows: NDArray[np.int64], qv: FloatArray,
               e_v: FloatArray, e_dv: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(e_v(T), q_v(T)) latched for the agents `rows` (their indices in the fleet file) as they
    begin step k: the first step starts from where they are (qv, e_v: the seed's (32)); a
    later form or reshape from where the step before left their references — each slot flies
    from the old slot c − v_old to the new one, r_i(T) = c + v_new,i − v_old,i, and the
    latched error is the part of e_v the new offsets make, e_dv = Σ_j a_ij (Δv_j − Δv_i)
    (`offset_change`; the caller sums it over its graph). So at T the pin and the feedback
    k_f (e_v − h_p e_v(T)) go on from what they were under the old offsets: the command is
    continuous even where the last step left an error."""
    st = plan.steps[k]
    if k == 0 or st.tf_s == 0.0:
        return e_v, qv
    prev = plan.steps[k - 1]
    return e_dv, prev.end_point[None] + (st.offsets - prev.offsets)[rows]


def step_reference(plan: MissionPlan, k: int, t_s: float, q0: FloatArray
                   ) -> tuple[FloatArray, FloatArray, float, float]:
    """(r, ṙ) (N,3) of rows on step k at t, latched at q_v(T) = q0 (N,3), with the step's
    (h_p, ḣ_p): what each virtual agent's reference is, and how it moves."""
    st = plan.steps[k]
    c, c_dot = plan.reference(t_s, k)
    if st.tf_s > 0.0:  # form, reshape: from q_v(T) to c on the step's TBG
        h, dh = tbg_scalar(t_s - st.t0_s, st.tf_s)
        return h * q0 + (1.0 - h) * c, dh * (q0 - c), h, dh
    return np.broadcast_to(c, q0.shape), np.broadcast_to(c_dot, q0.shape), 0.0, 0.0


def mission_velocity(plan: MissionPlan, k_f: float, t_s: float, step_k: NDArray[np.int64],
                     e_v: FloatArray, e_v0: FloatArray, q0: FloatArray, qv: FloatArray,
                     join: FloatArray | None = None, regraph: FloatArray | None = None
                     ) -> FloatArray:
    """The formation velocity u_c (N,3) at t of rows latched on step `step_k` (N,) (−1: not
    latched: 0), with e_v (23) of this period, e_v(T) and q_v(T) (N,3) latched at their step's
    start, q_v now; `join` (N,5) the rows joining (`join_row`), `regraph` (N,4) the graph
    changes being faded out (`regraph_latch`). Rows of one step share its reference (a host's
    agents are on one step but for the period in which they cross a boundary)."""
    u = np.zeros_like(qv)
    if regraph is not None:
        fade = regraph_fade(regraph, t_s)
        if fade.any():
            e_v = e_v - fade[:, None] * regraph[:, 1:]
    for k in np.unique(step_k).tolist():
        if k < 0:
            continue
        rows = step_k == k
        r, r_dot, h, _ = step_reference(plan, k, t_s, q0[rows])
        # form, reshape: (32) on the step's time, pinned to its path; move, hold: the
        # formation kept, its point on c(t) (h = 0)
        fb = k_f * (e_v[rows] - h * e_v0[rows])
        if join is not None:
            r, r_dot = join_blend(join[rows], t_s, r, r_dot)
        u[rows] = r_dot + fb + PIN_WEIGHT * k_f * (r - qv[rows])
    return u


# A graph change (a neighbour lost, or back, or a reserve joined) changes e_v at once. In a
# form or reshape whose h_p is still ≥ REGRAPH_MIN_H it is taken into e_v(T) (e_v(T) += Δ/h_p:
# the step's own TBG fades it, its predefined time kept); otherwise (a move, a hold, the end
# of a form) its change Δ is taken up and faded out over REGRAPH_S on a TBG of its own:
# k_f (e_v − h_g Δ) goes on from last period's value and reaches k_f e_v, continuous.
REGRAPH_MIN_H = 0.05
REGRAPH_S = 2.0


def regraph_fade(regraph: FloatArray, t_s: float) -> FloatArray:
    """h_g (N,) of each row's graph change being faded out at t (0: none)."""
    t0 = regraph[:, 0]
    on = np.isfinite(t0)
    if not on.any():
        return np.zeros(t0.shape)
    s = np.clip((t_s - np.where(on, t0, t_s)) / REGRAPH_S, 0.0, 1.0)
    return np.where(on & (s < 1.0), 2.0 * s**3 - 3.0 * s**2 + 1.0, 0.0)


def regraph_latch(regraph: FloatArray, rows: NDArray[np.bool_], t_s: float,
                  delta: FloatArray) -> FloatArray:
    """`regraph` with the change `delta` (N,3) of the consensus error of rows `rows` (N,)
    taken up at t (a fade still running goes on inside the new one)."""
    h = regraph_fade(regraph, t_s)[:, None]
    new = np.column_stack([np.full(len(regraph), t_s), h * regraph[:, 1:] + delta])
    return np.where(np.asarray(rows, bool)[:, None], new, regraph)


def regraph_step(state, rows: NDArray[np.bool_], plan: MissionPlan, k: int, t_s: float,
                 delta: FloatArray):
    """The controller state `state` of rows `rows` on step k whose graph changed at t, the
    consensus error by `delta` (N,3): in e_v(T) (a form or reshape with h_p ≥ REGRAPH_MIN_H)
    or faded out (`regraph_latch`), so that the command does not jump (the live agents'
    `agents.mission_inputs._graph_changed` and `gcs sim --lose` alike)."""
    st = plan.steps[k]
    rows = np.asarray(rows, bool)
    if st.tf_s > 0.0:
        h, _ = tbg_scalar(t_s - st.t0_s, st.tf_s)
        if h >= REGRAPH_MIN_H:
            return state._replace(e_v0=np.where(rows[:, None], state.e_v0 + delta / h,
                                                state.e_v0))
    return state._replace(regraph=regraph_latch(state.regraph, rows, t_s, delta))


# A reserve joining a flying mission (`gcs join`) flies from where it began, q_j (virtual,
# at rest), onto its moving reference r(t) on a TBG of its own:
#     r_j(t) = h_j q_j + (1 − h_j) r(t),   ṙ_j = ḣ_j (q_j − r) + (1 − h_j) ṙ,
# h_j from 1 to 0 over the join's duration T_j, so its command begins at 0 (h_j = 1, ḣ_j = 0:
# the vehicle's hover) and ends on the mission's own law (h_j = ḣ_j = 0), each continuous.
# Its neighbours take it for lost until it is within the start tolerance of r (FLAG_JOINING):
# a far joiner never pulls the formation towards it.
JOIN_MIN_S = 4.0  # the shortest join
JOIN_SPEED_SHARE = 0.8  # of the runtime's goto speed: the approach's peak 1.5 d / T_j


def join_duration(distance_m: float, speed_m_s: float) -> float:
    """T_j for a join `distance_m` from its reference: the TBG's peak speed 1.5 d / T_j at
    JOIN_SPEED_SHARE of `speed_m_s` (on top of the reference's own motion), JOIN_MIN_S at least."""
    return max(JOIN_MIN_S, 1.5 * distance_m / (JOIN_SPEED_SHARE * speed_m_s))


def join_row(t_s: float, duration_s: float, qv: FloatArray) -> FloatArray:
    """The (5,) join state of a row that begins to join at t from virtual position qv (3,)."""
    return np.array([t_s, duration_s, *np.asarray(qv, np.float64).reshape(3)])


def join_blend(join: FloatArray, t_s: float, r: FloatArray, r_dot: FloatArray
               ) -> tuple[FloatArray, FloatArray]:
    """(r_j, ṙ_j) of rows `join` (N,5) at t (the rows not joining, or done, keep r, ṙ)."""
    t0, dur = join[:, 0], join[:, 1]
    on = np.isfinite(t0) & (t_s < t0 + dur)
    if not on.any():
        return r, r_dot
    r, r_dot = np.array(r, np.float64), np.array(r_dot, np.float64)
    for i in np.flatnonzero(on).tolist():
        h, dh = tbg_scalar(max(0.0, t_s - t0[i]), float(dur[i]))
        qj = join[i, 2:]
        r_dot[i] = dh * (qj - r[i]) + (1.0 - h) * r_dot[i]
        r[i] = h * qj + (1.0 - h) * r[i]
    return r, r_dot


def repaired_weights(neighbours: dict[int, list[tuple[int, float]]], agent: int,
                     lost: set[int]) -> list[tuple[int, float]]:
    """The graph an agent flies once some agents are lost: its edge to each lost neighbour j
    is replaced by edges to j's other neighbours that are not lost (the lost agent's
    neighbours reconnected to each other), each of weight min(a_ij, a_jy) / m, m the number of
    them; summed where an edge already exists. The same rule at y gives y the same weight for
    its edge to this agent (min is symmetric, and both count j's other live neighbours), so
    the repaired graph is symmetric once every agent has seen the loss; and the agent's
    weighted degree never grows (each lost edge's weight is at most shared out). A chain of
    losses is followed on, through lost neighbours of lost neighbours, with the least weight
    along the way (symmetric along a chain only where its weights are equal). `neighbours`:
    the fleet file's graph, id -> [(neighbour, weight)]."""
    if not lost:
        return list(neighbours.get(agent, []))
    out: dict[int, float] = {}
    for j, w in neighbours.get(agent, []):
        if j not in lost:
            out[j] = out.get(j, 0.0) + w
            continue
        seen, frontier, subs = {agent, j}, [(j, w)], []
        while frontier:  # j's live neighbours, through any lost ones next to it
            nxt = []
            for x, wx in frontier:
                for y, wy in neighbours.get(x, []):
                    if y in seen:
                        continue
                    seen.add(y)
                    (nxt if y in lost else subs).append((y, min(wx, wy)))
            frontier = nxt
        for y, wy in subs:
            out[y] = out.get(y, 0.0) + wy / len(subs)
    return sorted(out.items())


def leg_peak_speed(leg: Leg) -> float:
    dur = leg.t1_s - leg.t0_s
    return SEPTIC_PEAK * float(np.linalg.norm(leg.end - leg.start)) / dur if dur > 0 else math.inf
