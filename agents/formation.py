"""The formation controller of one agent host's period, batched, and its safe degradation.

`AgentRuntime` gathers each agent's inputs (`FormationInputs`: its virtual position, its usable
neighbours, every other agent as an obstacle, its gain factor); `solve_formation` runs the
seed's controller for all of them in one `control_step` call — the cost of 7 rows is about
that of 1 — and hands each agent its command. `degrade_scale` is the gain factor that keeps
the loop's delay margin when data or the loop run late.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from agents.control.controller import control_step, split_state, stack_states

if TYPE_CHECKING:
    from agents.runtime import AgentRuntime

# The delay margin of the formation loop (see `degrade_scale`): the vehicle's own lag on a
# velocity command (PX4's fitted response reaches 80 % in about 0.3 s, DESIGN.md) plus two
# control periods is the delay the gains were chosen for.
VEHICLE_LAG_S = 0.3


def degrade_scale(data_age_s: float, loop_dt_s: float, period_s: float) -> float:
    """The factor on the formation gain that keeps the loop's delay margin.

    The consensus loop k_f·L closes through the vehicle's lag, the age of the data it uses
    and the time between control periods; its margin is set by the gain times that total
    delay (k_f·λ_max·τ). The gains were chosen for τ_nom = VEHICLE_LAG_S + 2 periods; when
    data age and loop lateness make the delay τ larger, the gain is scaled by τ_nom/τ, so
    k·τ — the margin — stays what it was. 1 at nominal timing, less when late, never more."""
    nominal = VEHICLE_LAG_S + 2.0 * period_s
    delay = VEHICLE_LAG_S + max(data_age_s, 0.0) + max(loop_dt_s, period_s)
    return min(1.0, nominal / delay)


class FormationInputs(NamedTuple):
    """One agent's controller inputs for one period (fleet ENU, m, m/s)."""

    t0: float  # the formation start, wall clock s
    t_s: float  # seconds since t0
    qv: np.ndarray  # (3,) own virtual position q + v
    nbrs: np.ndarray  # (K,3) the usable neighbours' virtual positions
    weights: np.ndarray  # (K,)
    seen: np.ndarray  # (3,) own position as avoidance judges it
    others: np.ndarray  # (M,3) every other agent, as obstacles
    other_keys: np.ndarray  # (M,)
    self_key: int
    gate: float  # formation gain factor: 0 paused, else `degrade_scale`


def solve_formation(agents: list[AgentRuntime]) -> None:
    """The formation command of every agent with `pending` inputs, in one batched
    `control_step` per common t0 (an agent host steps all its agents at once: the controller
    costs about as much for 7 rows as for 1). Each agent's `complete` sends its command."""
    groups: dict[float, list[AgentRuntime]] = {}
    for a in agents:
        if a.pending is not None:
            groups.setdefault(a.pending.t0, []).append(a)
    for group in groups.values():
        ins = [a.pending for a in group]
        n = len(group)
        k = max(1, max(len(i.weights) for i in ins))
        m = max(len(i.others) for i in ins)
        nb, wt = np.zeros((n, k, 3)), np.zeros((n, k))
        op, ok = np.zeros((n, m, 3)), np.zeros((n, m), bool)
        keys = np.full((n, m), -2, np.int64)
        for r, i in enumerate(ins):
            nb[r, :len(i.weights)], wt[r, :len(i.weights)] = i.nbrs, i.weights
            op[r, :len(i.others)], ok[r, :len(i.others)] = i.others, True
            keys[r, :len(i.others)] = i.other_keys
        qv = np.array([i.qv for i in ins])
        seen = np.array([i.seen for i in ins])
        lead = group[0]
        chosen = lead.attention.attend(seen, op, ok, keys,
                                       np.array([i.self_key for i in ins], np.int64))
        gate = np.array([i.gate for i in ins])
        t = ins[0].t_s  # the period's time (the group's agents read it within a period)
        state, out = control_step(lead.params, stack_states([a.ctrl for a in group]), t, qv,
                                  nb, wt, chosen, gate)
        for a, st, u, h in zip(group, split_state(state, n), out.u, out.h, strict=True):
            a.ctrl = st
            a.complete(u, float(h))
