"""The smooth task transition h(t) (Section 4).

h rises as ½(1 − cos(π (t − t_a)/t_d)) from 0 to 1 after an obstacle enters the security
distance, stays 1 while it is inside, and falls back the same way after it leaves. When the
state flips mid-ramp the new ramp starts from the current value of h (no jump) and takes
t_d·|target − h|, so the slope |ḣ| never exceeds π/(2 t_d) however often the state flips.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class TransitionState(NamedTuple):
    target: FloatArray  # (N,) 0.0 or 1.0
    h_start: FloatArray  # (N,) value of h when the current ramp began
    t_start_s: FloatArray  # (N,) when it began
    duration_s: FloatArray  # (N,) how long it lasts
    settled_after_s: float = -np.inf  # every ramp has ended by then (h == target)
    any_target: bool = False  # some agent's target is 1 (else, once settled, h is all 0)

    @staticmethod
    def initial(n: int) -> TransitionState:
        z = np.zeros(n)
        return TransitionState(_frozen(z.copy()), z.copy(), np.full(n, -np.inf), np.zeros(n))

    def idle_at(self, t_s: float) -> bool:
        """h is 0 for every agent at t_s (no ramp running, none wanted)."""
        return not self.any_target and t_s >= self.settled_after_s


def _frozen(a: FloatArray) -> FloatArray:
    a.flags.writeable = False
    return a


def transition_value(state: TransitionState, t_s: float) -> FloatArray:
    """h at time t_s for each agent (N,). Once every ramp has ended this is the state's own
    (read-only) target array."""
    if t_s >= state.settled_after_s:
        return state.target
    dur = np.maximum(state.duration_s, 1e-12)
    frac = np.clip((t_s - state.t_start_s) / dur, 0.0, 1.0)
    frac = np.where(state.duration_s <= 0.0, 1.0, frac)
    return state.h_start + (state.target - state.h_start) * 0.5 * (1.0 - np.cos(np.pi * frac))


def transition_update(
    state: TransitionState, active: NDArray[np.bool_], t_s: float, t_d_s: float
) -> tuple[TransitionState, FloatArray]:
    """Advance to time t_s with the avoidance task wanted (`active`) or not; returns (state, h)."""
    h_now = transition_value(state, t_s)
    if not state.any_target and not np.count_nonzero(active):
        return state, h_now  # none wanted, none wanted before: nothing flips
    flip = active != state.target  # bool against 0.0 / 1.0
    if not np.count_nonzero(flip):
        return state, h_now
    new_target = active.astype(np.float64)
    duration = t_d_s * np.abs(new_target - h_now)
    t_start = np.where(flip, t_s, state.t_start_s)
    dur = np.where(flip, duration, state.duration_s)
    state = TransitionState(
        target=_frozen(new_target),  # handed out as h once settled: read-only
        h_start=np.where(flip, h_now, state.h_start),
        t_start_s=t_start,
        duration_s=dur,
        settled_after_s=max(state.settled_after_s, t_s + float(duration[flip].max())),
        any_target=bool(np.count_nonzero(active)),
    )
    return state, h_now
