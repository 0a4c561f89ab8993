"""One control period of the seed's distributed controller, for one agent or many at once.

The offline simulator calls `control_step` with every agent (N rows); the live agent calls it
with N = 1 and its neighbours' beacons. Composition per period:

1. formation: e_v (23), then u_c by the finite-time (27) or predefined-time (32) law;
2. avoidance: the most urgent sensed obstacle (fixed or agent), its e_o and J (13)–(17);
3. transition h(t) (Section 4), active while e_o < 0 (inside the security distance);
4. hierarchy (40): u = u_c + h J⁺(ė_o − J u_c);
5. bumpless hand-over: when the attended obstacle changes identity (its J jumps), the jump in
   the command is measured and faded out over `handover_s` with the same cosine
   profile as h, so the commanded velocity stays continuous (the jump per step shrinks with
   the period); handover_s = 0 is the seed as written (the command jumps);
6. saturation to the configured limits, and rows with non-finite inputs are commanded 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from agents.control.barrier import Constraints, barrier_velocity
from agents.control.consensus import (
    consensus_error,
    finite_time_velocity,
    predefined_time_velocity,
    tbg_scalar,
)
from agents.control.hierarchy import hierarchical_velocity
from agents.control.limits import VelocityLimits, sanitize
from agents.control.mission import MissionPlan, mission_velocity
from agents.control.tasks import Chosen
from agents.control.tracking import PIN_WINDOWS, TrackingLaw, detour_weights
from agents.control.transition import TransitionState, transition_update

FloatArray = NDArray[np.float64]
Law = Literal["finite", "predefined", "tracking"]


@dataclass(frozen=True)
class ControlParams:
    """The controller's parameters. No defaults here: they live in the fleet file's schema
    (agents/config.py) alone, and `agents.assemble.control_params` maps one onto the other."""

    law: Law
    k: float  # finite-time gain (27)
    k_f: float  # predefined-time feedback gain (32)
    tf_s: float  # predefined convergence time
    lam: float  # λ of ė_o = −λ e_o (14)
    security_m: float  # R, fixed obstacles (m)
    agent_security: float  # R_a on the ellipsoid pseudo-distance (16), dimensionless
    semi_axes_m: tuple[float, float, float]  # a, b, c of (16)
    t_d_s: float  # transition duration
    handover_s: float  # fade of the command jump when the attended obstacle changes (0: none)
    sensing_range_m: float
    limits: VelocityLimits
    one_sided: bool  # avoidance only ever adds separation (not the seed's)
    lookahead_s: float  # obstacles judged at the positions this far ahead (0: the seed)
    avoidance: str = "seed"  # "seed" | "one_sided" | "barrier" (agents.control.barrier)
    lag_s: float = 0.0  # the barriers' lag margin: τ of the vehicle's velocity response
    tracking: TrackingLaw | None = None  # law "tracking" (agents.control.tracking)
    # law "predefined", `control.clear_slots`: the point c* (m) the formation is moved to, off
    # the obstacles that block a slot around the consensus point c of the starts (None: the
    # seed's law). Each virtual agent then flies the straight path of the shifted problem,
    # r_i(t) = h_p(t) q_vi(0) + (1 − h_p(t)) c*: the law's feed-forward −ḣ_p e_vi(0) becomes
    # that path's ṙ_i = ḣ_p (q_vi(0) − c*), and a pin ½ k_f (r_i − q_vi) (c* one more neighbour
    # of weight `PIN_WEIGHT`) holds the mean, which the law keeps only while every agent flies it
    # (avoidance, the limits and late periods move it). The feedback k_f (e_v − h_p e_v(0))
    # stays; on r every feedback term is 0. With it, the planned detours Σ_k ψ_k(t/t_f) b_ik
    # of those paths (`ControllerState.pin_b`, on the windows `tracking.PIN_WINDOWS`): the
    # callers give every virtual position less its agent's detour, and the command gets the
    # detour's velocity Σ_k ψ̇_k b_ik
    pin_m: tuple[float, float, float] | None = None
    # the fleet file's `mission:` (agents.control.mission): the formation velocity is the
    # mission's, on the step each row has latched (`latch_step`); None: the law alone
    mission: MissionPlan | None = None

    @property
    def barrier_lag_s(self) -> float:
        """The lag margin the sensing takes velocities for: only the barriers have one."""
        return self.lag_s if self.avoidance == "barrier" else 0.0


class ControllerState(NamedTuple):
    e_v0: FloatArray  # (N,3) latched at t0 (predefined law)
    transition: TransitionState
    active_key: NDArray[np.int64]  # (N,) attended obstacle, −1 none
    last_u_raw: FloatArray  # (N,3) previous command before saturation
    offset: FloatArray  # (N,3) hand-over jump being faded out
    offset_t_s: FloatArray  # (N,) when that fade began
    stepped: NDArray[np.bool_]  # (N,) has run at least one period
    # law "tracking": each agent's motion, from its latched virtual position ref_q0 to the
    # agreed consensus point ref_c, begun at ref_t0 (s since t0; NaN: not agreed yet, hold)
    ref_q0: FloatArray
    ref_c: FloatArray
    ref_b: FloatArray  # the planned detour (agents.control.plan)
    ref_t0: FloatArray
    # `ControlParams.pin_m`: each agent's planned detour (N,K,3) on `tracking.PIN_WINDOWS`
    pin_b: FloatArray
    fade_until_s: float = -np.inf  # every fade has ended by then
    all_stepped: bool = False  # every row has run at least one period
    # `ControlParams.mission`: the step each row latched (−1: none yet); None without one
    step_k: NDArray[np.int64] | None = None
    # and a reserve's join (`agents.control.mission.join_row`): (N,5) [start s since t0,
    # duration s, the virtual position it began at (3)]; start NaN: not joining
    join: FloatArray | None = None
    # and a graph change faded out (`agents.control.mission.regraph_latch`): (N,4) [its time
    # s since t0 (NaN: none), the consensus error's change it took up (3)]
    regraph: FloatArray | None = None

    @staticmethod
    def initial(n: int) -> ControllerState:
        return ControllerState(
            e_v0=np.zeros((n, 3)),
            transition=TransitionState.initial(n),
            active_key=np.full(n, -1, np.int64),
            last_u_raw=np.zeros((n, 3)),
            offset=np.zeros((n, 3)),
            offset_t_s=np.full(n, -np.inf),
            stepped=np.zeros(n, bool),
            ref_q0=np.full((n, 3), np.nan),
            ref_c=np.full((n, 3), np.nan),
            ref_b=np.zeros((n, 3)),
            ref_t0=np.full(n, np.nan),
            pin_b=np.zeros((n, len(PIN_WINDOWS), 3)),
            step_k=np.full(n, -1, np.int64),
            join=np.full((n, 5), np.nan),
            regraph=np.column_stack([np.full(n, np.nan), np.zeros((n, 3))]),
        )


def latch_start(state: ControllerState, e_v0: FloatArray, qv0: FloatArray,
                detours: FloatArray | None = None) -> ControllerState:
    """Latch e_v(0) at the common start t0 (32), the virtual positions qv0 (N,3) there (what
    `ControlParams.pin_m` pins each agent's motion from) and its planned detours b (N,K,3)
    (`agents.assemble.shifted_detours`; none: straight)."""
    e_v0 = np.array(e_v0, dtype=np.float64)
    b = np.zeros_like(state.pin_b) if detours is None else \
        np.array(detours, np.float64).reshape(state.pin_b.shape)
    return state._replace(e_v0=e_v0, ref_q0=np.array(qv0, np.float64).reshape(e_v0.shape),
                          pin_b=b)


def latch_step(state: ControllerState, rows: NDArray[np.bool_], k: int, e_v0: FloatArray,
               qv0: FloatArray) -> ControllerState:
    """`ControlParams.mission`: the rows `rows` (N,) begin mission step k: their e_v(T) and
    q_v(T) (N,3, only those rows read) latched, with the step's offsets in both."""
    rows = np.asarray(rows, bool)
    step_k = np.where(rows, k, state.step_k)
    e0 = np.where(rows[:, None], np.asarray(e_v0, np.float64), state.e_v0)
    q0 = np.where(rows[:, None], np.asarray(qv0, np.float64), state.ref_q0)
    return state._replace(step_k=step_k, e_v0=e0, ref_q0=q0)


def latch_reference(state: ControllerState, qv0: FloatArray, c: FloatArray | None = None,
                    t_start_s: float | FloatArray = np.nan,
                    b: FloatArray | None = None) -> ControllerState:
    """Law "tracking": latch the virtual positions qv0 (N,3) the motion starts from (the agent
    holds there) and, once agreed, the consensus point c (3,) or (N,3), the motion's start
    t_start_s (s since t0) and the planned detours b (N,3)."""
    n = state.ref_q0.shape[0]
    c_rows = np.full((n, 3), np.nan) if c is None else np.broadcast_to(
        np.asarray(c, np.float64), (n, 3)).copy()
    t_rows = np.broadcast_to(np.asarray(t_start_s, np.float64), (n,)).copy()
    if c is None:
        t_rows[:] = np.nan
    b_rows = np.zeros((n, 3)) if b is None else np.array(b, np.float64).reshape(n, 3)
    return state._replace(ref_q0=np.array(qv0, np.float64).reshape(n, 3), ref_c=c_rows,
                          ref_b=b_rows, ref_t0=t_rows)


class StepOutput(NamedTuple):
    u: FloatArray  # (N,3) the velocity command, ENU m/s, saturated
    u_c: FloatArray  # (N,3) the formation velocity alone
    e_v: FloatArray  # (N,3) consensus error (23)
    h: FloatArray  # (N,) transition value
    key: NDArray[np.int64]  # (N,) attended obstacle (−1 none)
    e_o: FloatArray  # (N,) its task error (inf when none)
    invalid: NDArray[np.bool_]  # (N,) inputs were not finite; command forced to 0
    # (N,) avoidance is changing the command: the seed's h > 0, a barrier's filter or escape
    # moving it by more than ACTING_M_S (what chatter is counted on: gcs.metrics.switching)
    acting: NDArray[np.bool_]


ACTING_M_S = 0.01  # a barrier acts when it moves the command by more than this


def formation_velocity(params: ControlParams, e_v: FloatArray, state: ControllerState,
                       t_s: float, qv_self: FloatArray) -> FloatArray:
    if params.law == "finite":
        return finite_time_velocity(e_v, params.k)
    if params.mission is not None:
        return mission_velocity(params.mission, params.k_f, t_s, state.step_k, e_v,
                                state.e_v0, state.ref_q0, qv_self, state.join,
                                state.regraph)
    if params.law == "tracking":
        return params.tracking.velocity(qv_self, state.ref_q0, state.ref_c, state.ref_b,
                                        state.ref_t0, t_s)
    return predefined_time_velocity(e_v, state.e_v0, t_s, params.tf_s, params.k_f)


def control_step(
    params: ControlParams,
    state: ControllerState,
    t_s: float,
    qv_self: FloatArray,
    qv_nbrs: FloatArray,
    weights: FloatArray,
    chosen: Chosen,
    formation_gate: FloatArray | None = None,
    speed_cap: FloatArray | None = None,
) -> tuple[ControllerState, StepOutput]:
    """One period at t_s (seconds since t0). qv_self (N,3), qv_nbrs (N,M,3), weights (N,M);
    `chosen` the obstacle each agent attends to (`tasks.choose` over its sensed candidates).
    `formation_gate` (N,) scales the formation velocity: 0 stops an agent's formation motion
    (a silent neighbour) while its avoidance stays on. `speed_cap` (N,) m/s bounds the norm of
    the whole command after the velocity limits (stale data: `agents.formation.age_speed_cap`)."""
    e_v = consensus_error(qv_self, qv_nbrs, weights)
    u_c = formation_velocity(params, e_v, state, t_s, qv_self)
    if params.pin_m is not None:  # qv_self, qv_nbrs: less their planned detours ψ b
        u_c = u_c + _pinned(params, state, t_s, qv_self)
    if formation_gate is not None:
        if params.law == "tracking":  # its loop closes on the agent's own position alone:
            # no neighbour data's age to slow it for; a pause (0) still stops it
            formation_gate = (formation_gate > 0.0).astype(np.float64)
        u_c = u_c * formation_gate[:, None]
    if isinstance(chosen, Constraints):  # control.avoidance: barrier
        return _barrier_step(params, state, u_c, e_v, chosen, speed_cap)

    has = chosen.key >= 0
    n_has = np.count_nonzero(has)
    tr, h_tr = transition_update(state.transition, has & (chosen.e_o < 0.0), t_s, params.t_d_s)
    offset, offset_t, fade_until = state.offset, state.offset_t_s, state.fade_until_s
    if state.transition.idle_at(t_s):  # h_tr is 0 everywhere: exactly u_c, and no J counts
        u_formula, h = u_c, h_tr
        switched = None
    else:
        h = h_tr if n_has == has.shape[0] else np.where(has, h_tr, 0.0)
        e_o = chosen.e_o if n_has == has.shape[0] else np.where(has, chosen.e_o, 0.0)
        u_formula = hierarchical_velocity(u_c, chosen.jac, e_o, h, params.lam, params.one_sided)
        # a change of identity moves the command only while avoiding (h > 0; h_tr is before
        # the has-mask, so an obstacle lost from sensing mid-avoidance is faded out too)
        switched = (chosen.key != state.active_key) & (h_tr > 0.0)
        if not state.all_stepped:
            switched &= state.stepped
    if switched is not None and np.count_nonzero(switched):
        offset = np.where(switched[:, None], state.last_u_raw - u_formula, offset)
        offset_t = np.where(switched, t_s, offset_t)
        fade_until = t_s + params.handover_s
    if t_s < fade_until:
        frac = np.clip((t_s - offset_t) / params.handover_s, 0.0, 1.0)
        fading = t_s - offset_t < params.handover_s
        fade = np.where(fading, 0.5 * (1.0 + np.cos(np.pi * frac)), 0.0)
        u_raw = u_formula + fade[:, None] * offset
        offset = np.where(fading[:, None], offset, 0.0)
    else:
        u_raw = u_formula
        if state.fade_until_s > -np.inf:  # the last fade has ended: drop its offsets
            offset = np.zeros_like(state.offset)
            fade_until = -np.inf

    u_raw, u, bad = _finish(params, u_raw, speed_cap)
    new_state = state._replace(
        transition=tr, active_key=chosen.key, last_u_raw=u_raw, offset=offset,
        offset_t_s=offset_t,
        stepped=state.stepped if state.all_stepped else np.ones_like(state.stepped),
        fade_until_s=fade_until, all_stepped=True)
    e_o_out = chosen.e_o if n_has == has.shape[0] else np.where(has, chosen.e_o, np.inf)
    out = StepOutput(u, u_c, e_v, h, chosen.key, e_o_out, bad, h > 0.0)
    return new_state, out


# the pin's weight beside the graph's (c* one more neighbour): it adds k_f × this to every mode
# of the loop. 1 put the live config's fastest at 6.2 1/s, above the ~6 1/s PX4's velocity
# loop follows (checks.PX4_STABLE_RATE_1_S), and a live flight hovered 1-7 cm about its shape,
# 0.26 m/s rms; ½ (5.7 1/s) formed (docs/barrier.md)
PIN_WEIGHT = 0.5


def _pinned(params: ControlParams, state: ControllerState, t_s: float, qv_self: FloatArray
            ) -> FloatArray:
    """What `ControlParams.pin_m` adds to the law (32): its feed-forward swapped for the
    shifted straight path's, the pin, the detour's velocity. 0 for a row not latched yet
    (ref_q0 NaN: an agent that holds, paused, before its formation starts)."""
    h_p, dh_p = tbg_scalar(float(t_s), params.tf_s)
    c = np.asarray(params.pin_m)
    ref = h_p * state.ref_q0 + (1.0 - h_p) * c
    add = dh_p * (state.e_v0 + state.ref_q0 - c) + PIN_WEIGHT * params.k_f * (ref - qv_self)
    if state.pin_b.any():
        rate = detour_weights(float(t_s) / params.tf_s)[1] / params.tf_s  # (K,) dψ_k/dt
        add = add + np.einsum("k,nkc->nc", rate, state.pin_b)
    latched = np.isfinite(state.ref_q0).all(axis=1)
    return add if latched.all() else np.where(latched[:, None], add, 0.0)


def _finish(params: ControlParams, u_raw: FloatArray, speed_cap: FloatArray | None
            ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """(u_raw with non-finite rows zeroed, the command after the limits and the speed cap, the
    rows that were not finite)."""
    u_raw, bad = sanitize(u_raw)
    u = params.limits.saturate(u_raw)
    if speed_cap is not None:
        speed = np.linalg.norm(u, axis=1)
        over = speed > speed_cap
        if over.any():
            u = u * np.where(over, speed_cap / np.maximum(speed, 1e-12), 1.0)[:, None]
    return u_raw, u, bad


def _barrier_step(params: ControlParams, state: ControllerState, u_c: FloatArray,
                  e_v: FloatArray, cons: Constraints, speed_cap: FloatArray | None
                  ) -> tuple[ControllerState, StepOutput]:
    """The period of `control.avoidance: barrier` (agents.control.barrier): no transition and
    no hand-over (the filter is continuous by itself); h is the nearness of the nearest
    barrier (0 when nothing is near, 1 on a barrier)."""
    u_raw, h = barrier_velocity(u_c, cons, params.lam)
    d = u_raw - u_c
    acting = np.einsum("ij,ij->i", d, d) > ACTING_M_S**2
    u_raw, u, bad = _finish(params, u_raw, speed_cap)
    n = u.shape[0]
    if cons.h.shape[1]:
        j = np.argmin(cons.h, axis=1)
        e_o = cons.h[np.arange(n), j]
        key = np.where(np.isfinite(e_o), cons.key[np.arange(n), j], -1)
    else:
        e_o, key = np.full(n, np.inf), np.full(n, -1, np.int64)
    new_state = state._replace(
        last_u_raw=u_raw, active_key=key, all_stepped=True,
        stepped=state.stepped if state.all_stepped else np.ones_like(state.stepped))
    return new_state, StepOutput(u, u_c, e_v, h, key, e_o, bad, acting)


def _stack_tuple(parts: list, cls):
    """Rows of several NamedTuple states as one: arrays concatenated along the first axis,
    the summary scalars combined so that the stacked state is never *less* cautious than any
    of its parts (a later `settled_after_s` / `fade_until_s` only sends rows through the
    general path, which gives the same command; `any_target` / `all_stepped` likewise)."""
    out = {}
    for name in cls._fields:
        vals = [getattr(p, name) for p in parts]
        v0 = vals[0]
        if all(v is None for v in vals):  # an optional part no row has
            out[name] = None
        elif isinstance(v0, tuple):  # a nested state (TransitionState)
            out[name] = _stack_tuple(vals, type(v0))
        elif isinstance(v0, np.ndarray):
            out[name] = np.concatenate(vals, axis=0)
        elif isinstance(v0, bool | np.bool_):
            out[name] = (any if name == "any_target" else all)(bool(v) for v in vals)
        else:
            out[name] = max(float(v) for v in vals)
    return cls(**out)


def _split_tuple(state, k: int, cls):
    """Row k of a stacked NamedTuple state: views of its arrays (`control_step` never writes
    into a state, it builds the next one; a read-only array's view is read-only too)."""
    return cls._make(_split_tuple(v, k, type(v)) if isinstance(v, tuple) else
                     v[k:k + 1] if isinstance(v, np.ndarray) else v for v in state)


def stack_states(states: list[ControllerState]) -> ControllerState:
    """Several agents' controller states (N_i rows each) as one, for one batched
    `control_step` (an agent host steps all its agents at once)."""
    return states[0] if len(states) == 1 else _stack_tuple(states, ControllerState)


def state_row(state: ControllerState, k: int) -> ControllerState:
    """Row k of a stacked state (views), as one agent's own."""
    return _split_tuple(state, k, ControllerState)


def split_state(state: ControllerState, n: int) -> list[ControllerState]:
    """The inverse of `stack_states` for n one-row states."""
    return [state] if n == 1 else [_split_tuple(state, k, ControllerState) for k in range(n)]
