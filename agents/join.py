"""A reserve joins a flying mission (`gcs join`): the agent's side, for `AgentRuntime`.

A fleet file's `agents[i].reserve: true` agent waits on the ground under its start, its
vehicle healthy and disarmed, with the fleet's t0 (the `start_formation` every agent gets) and
its mission, amended as the others amend it. Its neighbours take it for lost from the start
(`agents.mission_inputs._neighbours`: the graph repaired around it, as around a lost
agent). The fleet command `join` (to it alone):

1. is refused while another agent's last beacon is over its take-off column (horizontally
   closer than two bodies and the agents' safety distance, and lower than its take-off
   height plus COLUMN_ABOVE_M), before t0 or once the mission is flown, or when it is not a
   reserve on the ground;
2. arms and takes off (PX4's own take-off, straight up to its start's height); the others
   avoid it on the way up (every agent ever heard is an obstacle);
3. in the hover, enters FORMATION with FLAG_JOINING in its beacons and streams a zero
   velocity until the vehicle is in OFFBOARD; then
4. flies from where it is onto its moving reference on a TBG of its own
   (`agents.control.mission.join_blend`: the command begins at 0 and ends on the mission's
   law, continuous), pinned to the reference alone — it reads no neighbour, and none reads
   it, so a far joiner never pulls the formation towards it; avoidance as always on top;
5. once the join's time is over and it is within `runtime.start_tolerance_m` of its
   reference, clears FLAG_JOINING: its neighbours hear it in the formation again and their
   graph goes back to the file's around it, the change latched as any graph change
   (`agents.mission_inputs._graph_changed`).
"""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING

import numpy as np

from agents.control.mission import join_duration, join_row, step_reference
from agents.wire import FLAG_JOINING, Lifecycle

if TYPE_CHECKING:
    from agents.runtime import AgentRuntime

log = logging.getLogger(__name__)
COLUMN_ABOVE_M = 1.0  # an agent this far above the take-off height still blocks the column


JOIN_OFFBOARD_S = 10.0  # a joiner up whose vehicle is not in OFFBOARD this long faults


def join_refusal(a: AgentRuntime, now_w: float) -> str | None:
    """Why the fleet command `join` cannot be acted on now, or None."""
    plan = a.params.mission
    if not a.reserve:
        return "not a reserve (agents[i].reserve in the fleet file)"
    if a.joining is not None:
        return "already joining"
    if a.last_stop_sent_s > -math.inf or a.exiting:
        return "the fleet was told to stop (hold, land or abort): no join after it"
    if a.state is not Lifecycle.HEALTHY:
        return f"a reserve joins from the ground (state {a.state.name})"
    if plan is None or a.t0 is None:
        return "the fleet's mission has not started (no start_formation yet)"
    t = now_w - a.t0
    if t < 0.0:
        return f"the fleet's mission begins in {-t:.1f} s: join once it has"
    if t >= plan.end_s:
        return "the fleet's mission is flown"
    return _column_blocked(a, t)


def _column_blocked(a: AgentRuntime, t_now: float) -> str | None:
    """Another agent over this one's take-off column, said, or None."""
    ids, pos, _, _ = a.bus.snapshot()
    here = np.asarray(a._tel.pos_enu_m, float)
    if not np.isfinite(here).all():
        return "its own position is not known"
    if not len(ids):
        return None
    ell = a.cfg.control.agent_ellipsoid
    clear = 2.0 * a.max_body_radius + max(ell.a_m, ell.b_m) * math.sqrt(1.0 + ell.security ** 2)
    top = max(1.0, float(a.start[2])) + COLUMN_ABOVE_M
    mine = ids != a.agent_id
    d = np.linalg.norm(pos[mine, :2] - here[:2], axis=1)
    over = np.flatnonzero((d < clear) & (pos[mine, 2] < top))
    if over.size:
        k = int(over[np.argmin(d[over])])
        return f"agent {int(ids[mine][k])} is over the take-off column ({d[k]:.1f} m off " \
               f"it, {pos[mine][k, 2]:.1f} m up; clear: {clear:.1f} m): join again later"
    # and where the mission takes the others while it climbs (PX4's take-off does not avoid;
    # the others avoid it only as far as their barriers can)
    climb_s = CLIMB_MARGIN_S + top / CLIMB_M_S
    plan = a.params.mission
    rows = [k for k in range(len(a.cfg.ids)) if k != a.index]
    for t in np.arange(t_now, min(t_now + climb_s, plan.end_s) + 1e-9, 0.25):
        p = planned_positions(a.cfg, plan, float(t))[rows]
        d = np.linalg.norm(p[:, :2] - here[:2], axis=1)
        hit = np.flatnonzero(d < clear)
        if hit.size:
            k = rows[int(hit[np.argmin(d[hit])])]
            return f"the mission takes agent {a.cfg.ids[k]} over the take-off column " \
                   f"{t - t_now:.0f} s from now (climb ~{climb_s:.0f} s): join again later"
    return None


CLIMB_M_S, CLIMB_MARGIN_S = 0.5, 5.0  # the take-off's time, as `_column_blocked` allows for it


def planned_positions(cfg, plan, t_s: float) -> np.ndarray:
    """Where the mission has every agent at t (N,3): its slot on the step's path (the first
    form: from its start, on the step's TBG; a move: the moving slot), the agents left out
    (`without`) included where they were."""
    from agents.control.consensus import tbg_scalar

    k = plan.index_at(t_s)
    st = plan.steps[k]
    c, _ = plan.reference(t_s, k)
    slots = c[None] - st.offsets
    if st.tf_s <= 0.0:
        return slots
    h, _ = tbg_scalar(t_s - st.t0_s, st.tf_s)
    before = cfg.starts_enu_m() if k == 0 else \
        plan.steps[k - 1].end_point[None] - plan.steps[k - 1].offsets
    return h * before + (1.0 - h) * slots


def end_join(a: AgentRuntime, why: str) -> None:
    """A join over (joined, or a stop): the agent is no longer on its way in."""
    log.warning("agent %d: join ended: %s (in %s)", a.agent_id, why, a.state.name)
    a.joining = None
    a.flags &= ~FLAG_JOINING


def start_join(a: AgentRuntime) -> None:
    """Arm and take off (the lifecycle's ARMED → TAKEOFF → HOLD, then `enter_approach`)."""
    a.joining, a.join_asked_m = "takeoff", time.monotonic()
    a._enter(Lifecycle.ARMED)
    a.link.arm()
    log.warning("agent %d: joining the flying mission: taking off", a.agent_id)


def enter_approach(a: AgentRuntime) -> None:
    """Up and hovering: into FORMATION, not yet the neighbours' peer (FLAG_JOINING)."""
    from agents.control.controller import ControllerState

    a.joining = "approach"
    a.flags |= FLAG_JOINING
    a.was_offboard, a.prestream_since = False, None
    a.ctrl = ControllerState.initial(1)
    a.mission_graph_used, a.mission_e_v = (), None
    a._enter(Lifecycle.FORMATION)


def join_progress(a: AgentRuntime, plan, step: int, t_s: float, qv: np.ndarray) -> None:
    """Each period of the approach, once its step is latched: begin the join's TBG (from
    where the agent is, its duration from the distance to its reference), and end the join
    once that is over and the agent is within the start tolerance of its reference."""
    ctrl = a.ctrl
    r, _, _, _ = step_reference(plan, step, t_s, ctrl.ref_q0)
    off = float(np.linalg.norm(qv.reshape(3) - np.asarray(r).reshape(3)))
    row = ctrl.join[0]
    if not math.isfinite(float(row[0])):
        dur = join_duration(off, a.cfg.runtime.goto_speed_m_s)
        a.ctrl = ctrl._replace(join=join_row(t_s, dur, qv)[None])
        log.info("agent %d: joining: %.1f m from its slot, onto it in %.1f s", a.agent_id,
                 off, dur)
        return
    if t_s >= float(row[0] + row[1]) and off <= a.cfg.runtime.start_tolerance_m:
        end_join(a, f"joined the formation, {off:.2f} m from its slot, "
                    f"{time.monotonic() - a.join_asked_m:.1f} s after the command")
