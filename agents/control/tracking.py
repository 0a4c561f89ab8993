"""The tracking law (`control.law: tracking`, beyond the seed): the formation at t_f on a vehicle
whose velocity response is known.

The seed's laws (27) and (32) close the consensus loop through the vehicle: on PX4's response
(~0.5 s of lag) a gain fast enough for t_f = 4 s is unstable, and a stable one arrives late
(docs/px4-response.md). This law takes the two apart:

1. **Agree first** (a computation, not a motion). The fleet agrees on the consensus point c,
   the mean of the virtual positions q_v(t0) (what (27) and (32) converge to on a connected
   graph with symmetric weights). Live, the agents flood their latched q_v(t0) over the graph
   (`agents.anchor`); offline, `gcs sim` takes the mean. Every agent then holds the same c,
   to the bit.
2. **Track.** Each agent's virtual position follows r(t) = q_v0 + (c − q_v0) φ(s), a smooth
   time base s from its start to t_f with φ the septic step 35s⁴ − 84s⁵ + 70s⁶ − 20s⁷ (zero
   velocity, acceleration and jerk at both ends). The command is the feedforward that makes
   the *assumed* vehicle model fly exactly r (its inverse along r), plus local feedback
   k_p (r − q_v) on the agent's own position, with k_p inside the model's stability margin
   at the loop rate.

The feedforward is linear in the displacement D = c − q_v0: u_ff(t) = D ⊙ g(t), where g is one
scalar profile per axis group (horizontal, vertical) for the model and the duration. A
`Profile` tabulates it once (a few thousand points) and interpolates.

The models (`Response`):
- ``ideal``: the vehicle flies its command; g = ṙ.
- ``first-order``: v' = (u − v)/τ on every axis; g = ṙ + τ r̈.
- ``px4``: PX4's offboard response as fitted (docs/px4-response.md). Horizontal, per axis,
  a_sp = k_p,v e + k_i ∫e − k_d v̇, ȧ = (a_sp − a)/τ_a, v̇ = a − d v. Along r, v = ṙ and
  a = r̈ + d ṙ are given; with w = u − v the loop's equation is k_p,v w + k_i I = F,
  F = τ_a ȧ + a + k_d v̇, İ = w, so the integrator's state I follows a first-order filter of
  F, and u = ṙ + (F − k_i I)/k_p,v. After t_f, F = 0 and the command unwinds the integrator:
  u = −(k_i/k_p,v) I, decaying at k_i/k_p,v. Vertical: first order τ_z with a dead time T_z;
  the reference is shaped to start T_z late and end at t_f, and the command is read T_z
  ahead (a preview of the known reference): u_z(t) = ṙ_z(t + T_z) + τ_z r̈_z(t + T_z), which
  is zero at t = 0.

So the command at t = 0 is exactly zero, and it is continuous (φ is C³).

Pure numpy; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

GRID_POINTS = 4001  # the profile's table over the motion (1 ms apart for 4 s)
MIN_DURATION_S = 0.05  # a motion shorter than this is not tabulated (the agent holds)


def septic(s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """φ(s) and its first three derivatives in s, s clipped to [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    s2, s3 = s * s, s * s * s
    p = s2 * s2 * (35.0 - 84.0 * s + 70.0 * s2 - 20.0 * s3)
    d1 = s3 * (140.0 - 420.0 * s + 420.0 * s2 - 140.0 * s3)
    d2 = s2 * (420.0 - 1680.0 * s + 2100.0 * s2 - 840.0 * s3)
    d3 = s * (840.0 - 5040.0 * s + 8400.0 * s2 - 4200.0 * s3)
    return p, d1, d2, d3


@dataclass(frozen=True)
class Response:
    """The vehicle's velocity response the law inverts (`vehicles.response` of the config)."""

    model: str = "px4"  # "px4" | "first-order" | "ideal"
    kp_xy_1_s: float = 1.8
    ki_xy_1_s2: float = 0.4
    kd_xy: float = 0.2
    tau_accel_s: float = 0.246
    drag_1_s: float = 1.054
    tau_z_s: float = 0.20
    dead_time_z_s: float = 0.055
    tau_s: float = 0.3  # first-order only

    def __post_init__(self) -> None:
        if self.model not in ("px4", "first-order", "ideal"):
            raise ValueError(f"unknown response model {self.model!r}")


@dataclass(frozen=True)
class Profile:
    """The feedforward and reference of a unit displacement over `duration_s`: per axis group
    (0: horizontal, 1: vertical) the tables g (m/s per m of D) and φ (m per m), on a grid from
    0 to `duration_s`; after it, g decays as `tail_g · exp(−tail_rate (t − duration))` (the
    PX4 integrator unwinding; 0 for the other models) and φ = 1."""

    duration_s: float
    t: FloatArray
    g: FloatArray  # (2, K)
    phi: FloatArray  # (2, K)
    tail_g: tuple[float, float]
    tail_rate: float
    accel_sp: FloatArray  # (K,) PX4's horizontal acceleration setpoint along r (0: other models)
    end: float = 1.0  # the shape's value after the motion (1 for the step, 0 for a bump)

    def at(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(g, φ) at times t_s (N,) since the motion's start: each (N, 3), axes e, n, u."""
        t_s = np.asarray(t_s, np.float64)
        g = np.empty((*t_s.shape, 2))
        phi = np.empty_like(g)
        for k in range(2):
            g[..., k] = np.interp(t_s, self.t, self.g[k], left=0.0, right=0.0)
            phi[..., k] = np.interp(t_s, self.t, self.phi[k], left=0.0, right=self.end)
        late = t_s > self.duration_s
        if np.any(late) and self.tail_rate > 0.0:
            decay = np.exp(-self.tail_rate * np.maximum(t_s - self.duration_s, 0.0))
            for k in range(2):
                g[..., k] = np.where(late, self.tail_g[k] * decay, g[..., k])
        return g[..., [0, 0, 1]], phi[..., [0, 0, 1]]


def bump(s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """ψ(s) = 256 (s(1 − s))⁴ and its first three derivatives, s clipped to [0, 1]: 0 at both
    ends with its first three derivatives, 1 at s = ½ (the shape of a planned detour)."""
    s = np.clip(s, 0.0, 1.0)
    w, w1 = s - s * s, 1.0 - 2.0 * s
    w2, w3 = w * w, w * w * w
    return (256.0 * w2 * w2, 1024.0 * w3 * w1, 1024.0 * (3.0 * w2 * w1 * w1 - 2.0 * w3),
            1024.0 * (6.0 * w * w1 ** 3 - 18.0 * w2 * w1))


SHAPES = {"septic": septic, "bump": bump}

# A planned detour is Σ_k ψ((s − a_k)/(b_k − a_k)) b_k over windows [a_k, b_k] of s = t/t_f:
# one bump over the whole motion (law tracking), or three overlapping ones (the pinned law of
# `control.clear_slots`), so that a path can leave a column on one side early and come back
# late on another, which one bump (its largest excursion always at s = ½) cannot. No window's
# peak lies on another's edge: windows [0, ½], [¼, ¾], [½, 1] stopped the detour at s = ¼, ½
# and ¾ (every weight there at a peak or an edge), and on the live config's 30 random starts
# formed at p50 20.9 s with command accelerations to 24 m/s²; these at 19.1 s and 7 m/s²
ONE_WINDOW = ((0.0, 1.0),)
PIN_WINDOWS = ((0.0, 0.6), (0.2, 0.8), (0.4, 1.0))


def detour_weights(s: FloatArray, windows=PIN_WINDOWS) -> tuple[FloatArray, FloatArray]:
    """(the weights ψ_k (..., K) of a detour's windows at s, their derivatives in s): each
    is 0 with its first three derivatives outside its window, so the detour is too at both
    ends of the motion."""
    s = np.asarray(s, np.float64)[..., None]
    a = np.array([w[0] for w in windows])
    width = np.array([w[1] - w[0] for w in windows])
    w, dw = bump((s - a) / width)[:2]
    return w, dw / width


def build_profile(resp: Response, duration_s: float, points: int = GRID_POINTS,
                  shape: str = "septic") -> Profile:
    """The `Profile` of `resp` for a motion of `duration_s` (s) along `shape` (the step
    "septic" of the displacement, or the "bump" of a detour)."""
    fn = SHAPES[shape]
    T = float(duration_s)
    t = np.linspace(0.0, T, points)
    p, d1, d2, d3 = fn(t / T)
    rd, rdd, rddd = d1 / T, d2 / T**2, d3 / T**3
    tail_g, rate = (0.0, 0.0), 0.0
    acc = np.zeros_like(t)
    if resp.model == "ideal":
        g_xy, g_z, phi_z = rd, rd, p
    elif resp.model == "first-order":
        g_xy = g_z = rd + resp.tau_s * rdd
        phi_z = p
    else:
        d, tau = resp.drag_1_s, resp.tau_accel_s
        kp, ki, kd = resp.kp_xy_1_s, resp.ki_xy_1_s2, resp.kd_xy
        a, adot = rdd + d * rd, rddd + d * rdd
        acc = tau * adot + a  # a_sp, what the tilt limit bounds
        f = acc + kd * rdd  # k_d acts on v̇, as PX4's velocity loop does
        # kp İ + ki I = F, I(0) = 0: the exact decay with F by the trapezoid between grid
        # points (a first-order recurrence, in plain floats: a few ms for the table)
        h = t[1] - t[0]
        rate = ki / kp
        e = math.exp(-rate * h)
        w = h / (2.0 * kp)
        fl = f.tolist()
        out = [0.0] * len(fl)
        acc_i = 0.0
        for k in range(1, len(fl)):
            acc_i = e * acc_i + w * (e * fl[k - 1] + fl[k])
            out[k] = acc_i
        integ = np.array(out)
        g_xy = rd + (f - ki * integ) / kp
        tail_g = (float(-rate * integ[-1]), 0.0)
        # vertical: shaped to start T_z late and end at T, read T_z ahead
        dz = min(resp.dead_time_z_s, 0.5 * T)
        tz = T - dz
        phi_z = fn((t - dz) / tz)[0]
        _, q1, q2, _ = fn(t / tz)  # the same shape, T_z ahead
        g_z = q1 / tz + resp.tau_z_s * q2 / tz**2
    # the shapes end at rest: exactly there at the end (and φ exactly 1 or 0)
    return Profile(T, t, np.stack([g_xy, g_z]), np.stack([p, phi_z]), tail_g, rate, acc,
                   float(p[-1]))


_PROFILES: dict[tuple, Profile] = {}  # one process's profiles (its agents share them)


def profile_of(resp: Response, duration_s: float, shape: str = "septic") -> Profile:
    """`build_profile`, cached per process."""
    key = (resp, round(float(duration_s), 6), shape)
    got = _PROFILES.get(key)
    if got is None:
        if len(_PROFILES) > 256:
            _PROFILES.clear()
        got = _PROFILES[key] = build_profile(resp, key[1], shape=shape)
    return got


@dataclass(frozen=True)
class _Stack:
    """Several responses' profiles of one motion, on their common grid: read at one time for
    every row at once (the per-row responses of one batched call)."""

    duration_s: float
    t: FloatArray  # (K,)
    g: FloatArray  # (R, 2, K)
    phi: FloatArray  # (R, 2, K)
    tail_g: FloatArray  # (R, 2)
    tail_rate: FloatArray  # (R,)
    end: float

    def at(self, t_s: float) -> tuple[FloatArray, FloatArray]:
        """(g, φ) (R, 3) at t_s since the motion's start, as `Profile.at` for each row."""
        if t_s <= 0.0:
            g, phi = self.g[:, :, 0] * 0.0, self.phi[:, :, 0] * 0.0
        elif t_s >= self.duration_s:
            late = max(t_s - self.duration_s, 0.0)
            g = self.tail_g * np.exp(-self.tail_rate * late)[:, None]
            phi = np.full(self.phi.shape[:2], self.end)
        else:
            k = min(int(np.searchsorted(self.t, t_s, side="right")) - 1, self.t.size - 2)
            w = (t_s - self.t[k]) / (self.t[k + 1] - self.t[k])
            g = self.g[:, :, k] * (1.0 - w) + self.g[:, :, k + 1] * w
            phi = self.phi[:, :, k] * (1.0 - w) + self.phi[:, :, k + 1] * w
        return g[:, [0, 0, 1]], phi[:, [0, 0, 1]]


_STACKS: dict[tuple, _Stack] = {}


def _stacked(responses: tuple[Response, ...], duration_s: float, shape: str) -> _Stack:
    """The `_Stack` of `responses` (cached per process)."""
    key = (responses, round(float(duration_s), 6), shape)
    got = _STACKS.get(key)
    if got is None:
        profs = [profile_of(r, duration_s, shape) for r in responses]
        if len(_STACKS) > 64:
            _STACKS.clear()
        got = _STACKS[key] = _Stack(
            profs[0].duration_s, profs[0].t, np.stack([p.g for p in profs]),
            np.stack([p.phi for p in profs]), np.array([p.tail_g for p in profs]),
            np.array([p.tail_rate for p in profs]), profs[0].end)
    return got


@dataclass(frozen=True)
class TrackingLaw:
    """The law's constants; its profiles come from the process's cache (`profile_of`)."""

    response: Response
    tf_s: float
    k_p: float  # local position feedback, 1/s
    lead_s: float = 0.0  # the feedforward is read this far ahead: half a control period
    # per row of a batched call, that agent's own response (identified at take-off:
    # agents/identify.py), in place of `response`; () for all rows alike
    row_responses: tuple[Response, ...] = ()

    def profile(self, duration_s: float, shape: str = "septic") -> Profile:
        return profile_of(self.response, duration_s, shape)

    def velocity(self, qv: FloatArray, q0: FloatArray, c: FloatArray, b: FloatArray,
                 t_start: FloatArray, t_s: float, lead_s: float | None = None) -> FloatArray:
        """u_c (N,3) at t_s (since t0) of agents at virtual positions qv (N,3) whose motion
        from q0 (N,3) to c (N,3), with the planned detour b (N,3) (`agents.control.plan`),
        began at t_start (N,) (s since t0; NaN: not agreed yet, the agent holds where it
        latched) and ends at t_f. The feedforward is read `lead_s` ahead (default: the law's,
        half a control period: a command held over the period acts, on average, that much
        late); the feedback compares with the reference at t_s."""
        lead_s = self.lead_s if lead_s is None else lead_s
        u = np.zeros_like(qv)
        ok = np.isfinite(t_start) & np.isfinite(c).all(axis=1)
        if self.row_responses and len(self.row_responses) != qv.shape[0]:
            raise ValueError(f"{len(self.row_responses)} row responses for {qv.shape[0]} rows")
        for ts in np.unique(t_start[ok]):
            dur = self.tf_s - ts
            rows = ok & (t_start == ts)
            if dur < MIN_DURATION_S:  # agreed too late to move smoothly: no feedforward
                r, g = c[rows], np.zeros((np.count_nonzero(rows), 3))
            elif self.row_responses:
                r, g = self._along_rows(rows, q0, c, b, dur, t_s - ts, lead_s)
            else:
                r, g = self._along(rows, q0, c, b, dur, t_s - ts, lead_s)
            u[rows] = g + self.k_p * (r - qv[rows])
        hold = ~ok & np.isfinite(q0).all(axis=1)
        u[hold] = self.k_p * (q0[hold] - qv[hold])
        return u

    def _along_rows(self, rows, q0, c, b, dur, t, lead_s):
        """`_along` where each row flies its own response (`row_responses`): every row's
        profiles share one grid, so all rows are read at once from their stacked tables."""
        picked = tuple(r for r, k in zip(self.row_responses, rows.tolist(), strict=True) if k)
        lead_s = min(lead_s, max(t, 0.0))
        d = c[rows] - q0[rows]
        g, _ = _stacked(picked, dur, "septic").at(t + lead_s)
        _, phi = _stacked(picked, dur, "septic").at(t)
        r, g = q0[rows] + d * phi, d * g
        br = b[rows]
        if np.any(br != 0.0):
            gb, _ = _stacked(picked, dur, "bump").at(t + lead_s)
            _, psi = _stacked(picked, dur, "bump").at(t)
            r, g = r + br * psi, g + br * gb
        return r, g

    def _along(self, rows, q0, c, b, dur, t, lead_s):
        """(r, u_ff) of `rows` at t into a motion of `dur` s."""
        m = np.count_nonzero(rows)
        d = c[rows] - q0[rows]
        step = self.profile(dur)
        lead_s = min(lead_s, max(t, 0.0))  # from 0 at the start: the command starts at 0
        g, _ = step.at(np.full(m, t + lead_s))
        _, phi = step.at(np.full(m, t))
        r, g = q0[rows] + d * phi, d * g
        br = b[rows]
        if np.any(br != 0.0):
            det = self.profile(dur, "bump")
            gb, _ = det.at(np.full(m, t + lead_s))
            _, psi = det.at(np.full(m, t))
            r, g = r + br * psi, g + br * gb
        return r, g

    def reference(self, q0: FloatArray, c: FloatArray, b: FloatArray, t_start: float,
                  t_s: FloatArray) -> FloatArray:
        """r(t) (T, N, 3) at times t_s (T,) for a motion begun at t_start: for plots and tests."""
        dur = self.tf_s - t_start
        t_s = np.asarray(t_s, np.float64) - t_start
        _, phi = self.profile(dur).at(t_s)
        _, psi = self.profile(dur, "bump").at(t_s)
        return q0[None] + (c - q0)[None] * phi[:, None, :] + b[None] * psi[:, None, :]


def agreed_point(qv0: FloatArray) -> FloatArray:
    """The consensus point c of virtual positions (N,3): their mean, each axis summed exactly
    (math.fsum), so that every agent that holds the same values gets the same c to the bit,
    whatever order it holds them in."""
    qv0 = np.asarray(qv0, np.float64).reshape(-1, 3)
    n = qv0.shape[0]
    return np.array([math.fsum(qv0[:, k].tolist()) / n for k in range(3)])
