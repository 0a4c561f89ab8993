"""An agent's status: what it tells the ground of itself a few times a second (JSON on
`fleet/<name>/agent/<id>/status`, read by `gcs launch`, `gcs status` and the dashboard)."""

from __future__ import annotations

import math
import sys
from typing import TYPE_CHECKING, Any

from agents.wire import FLAG_FORMATION_PAUSED, FLAG_RECLAIMING, FLAG_VEHICLE_LOST

if TYPE_CHECKING:
    from agents.runtime import AgentRuntime


def agent_status(a: AgentRuntime, tel, now_m: float, now_w: float) -> dict[str, Any]:
    """What an agent tells the ground of itself (its status JSON, `bus.status_hz`): lifecycle,
    vehicle, command, neighbours' ages, degradation, loop timing, and the agreement, response
    and mission where it has them. `now_m`, `now_w`: the runtime's monotonic and wall clocks."""
    latest = a.bus.latest()
    ages = {str(j): (round(now_m - latest[j][1], 3) if j in latest else None)
            for j in a.neighbours}
    return {
        "agent": a.agent_id, "state": a.state.name, "mode": tel.mode,
        "armed": tel.armed, "pos_enu_m": json_floats(tel.pos_enu_m),
        "vel_enu_m_s": json_floats(tel.vel_enu_m_s),
        "cmd_enu_m_s": [float(x) for x in a.last_u], "h": a.h,
        "neighbour_age_s": ages, "paused": bool(a.flags & FLAG_FORMATION_PAUSED),
        "vehicle_lost": bool(a.flags & FLAG_VEHICLE_LOST), "reason": a.reason,
        "paused_by": a.paused_by, "formation_scale": round(a.scale, 3),
        "speed_cap_m_s": round(a.speed_cap, 3) if math.isfinite(a.speed_cap) else None,
        "degraded": a.degraded_count,
        "reclaiming": bool(a.flags & FLAG_RECLAIMING),
        **({"reserve": True, "joining": a.joining} if a.reserve else {}),
        "t_s": (now_w - a.t0) if a.t0 else None,
        "missed_deadlines": a.stats.missed_deadlines, "periods": a.stats.periods,
        "compute_ms": a.stats.compute_s.quantiles_ms(),
        "neighbour_age_ms": a.stats.neighbour_age_s.quantiles_ms(),
        "bus": vars(a.bus.stats),
        **({"agreement": a.tracking.status()} if a.tracking is not None else {}),
        **({"response": a.identify.status()} if a.identify is not None else {}),
        **({"mission": _mission_status(a, now_w)} if a.params.mission is not None else {}),
    }


def _mission_status(a: AgentRuntime, now_w: float) -> dict[str, Any]:
    """Under a mission: its digest, the step being flown, the agents it has lost."""
    plan = a.params.mission
    t = (now_w - a.t0) if a.t0 else None
    k = plan.index_at(t) if t is not None else 0
    return {"digest": a.mission_digest, "step": plan.steps[k].index,
            "kind": plan.steps[k].kind, "steps": len(plan.steps),
            "end_s": round(plan.end_s, 3), "lost": sorted(a.lost)}


def json_floats(v) -> list[float]:
    """A vector as JSON can carry it: NaN as 0, ±inf as ±the largest float (`numpy.nan_to_num`'s
    rule, at a tenth of its cost: a 100-agent host sends 400 statuses a second)."""
    out = []
    for x in v.tolist():
        if x != x:
            x = 0.0
        elif x in (math.inf, -math.inf):
            x = math.copysign(sys.float_info.max, x)
        out.append(float(x))
    return out
