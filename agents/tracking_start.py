"""One live agent's start of a `law: tracking` formation: agree, plan, then fly the reference.

`AgentRuntime` holds one `TrackingStart` when the law is tracking. From the moment the agent
enters FORMATION (the ground's start_formation, a couple of seconds before t0) it latches its
anchor (where it is, as a virtual position) and holds there, floods the anchors
(`agents.anchor.Agreement`), and once every anchor is known hands the table to the planner
(`agents.anchor.plan_for`, a worker thread); once planned it floods the plan's digest
(`agents.anchor.plan_digest`). From t0 on, the controller flies the reference from the anchor to
the agreed consensus point with the planned detour, from t0 exactly (as `gcs sim` flies it). It
holds the agent at its anchor until then, and for good (saying why in its log and status) if
the plan is not ready by t0, if agents disagree about an anchor, if it has not confirmed every
agent's digest to be ours CONFIRM_LEAD_S before t0 or does not know by t0 that every agent
confirmed, or if the planner fails: the fleet then does not form, and `gcs launch` lands it.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.anchor import Agreement, plan_digest, plan_for
from agents.control.controller import latch_reference

if TYPE_CHECKING:
    from agents.runtime import AgentRuntime

log = logging.getLogger(__name__)
AGREED_PUBLISH_S = 0.5  # once our table is complete, it goes out twice a second
ALL_PUBLISH_S = 1.0  # ... after every period for this long (neighbours still merging)
ANCHOR_SLACK_M = 0.5  # an anchor further than the start tolerance + this from its start: a lie
# an agent confirms the plan (every digest known, all ours) at least this long before t0, and
# flies only if it knows by t0 that every agent confirmed: the margin the confirmations have
# to flood in (the graph's diameter of periods: 0.12 s for the seed's at 25 Hz)
CONFIRM_LEAD_S = 0.5
# the lead a ground gives from start_formation to t0 for law tracking (2 s for the seed's laws):
# the agreement, the plan (0.1-0.3 s on a quiet machine, over 1.2 s with three fleets on two
# cores), the digests and the confirmations must all be done CONFIRM_LEAD_S before t0
START_LEAD_S = 4.0


class TrackingStart:
    def __init__(self, agent: AgentRuntime):
        import hashlib

        import agents.control.plan  # noqa: F401  (scipy.optimize: ~1 s to import, here at
        # start rather than on the planner's thread in flight)

        self.agent = agent
        self.config_key = hashlib.sha256(agent.cfg.model_dump_json().encode()).hexdigest()
        self.agreement: Agreement | None = None
        self.plan = None  # Future of (c, b)
        self.ready_before_t0 = False
        self.confirmed_before_t0 = False  # we confirmed: every digest known and ours, in time
        self.all_before_t0 = False  # every agent known to have confirmed, by t0
        self.all_m: float | None = None
        self.referenced_t0: float | None = None
        self.sent_m = -math.inf
        self.complete_m: float | None = None
        self.warned = False
        self.error = ""
        self.began_w = 0.0

    def step(self, tel, now_m: float, now_w: float) -> None:
        """Every period in FORMATION: latch, merge, publish, plan."""
        a = self.agent
        if self.agreement is None or self.agreement.t0 != a.t0:
            expected = a.cfg.starts_enu_m() + a.cfg.offsets_enu_m()
            self.agreement = Agreement(a.cfg.ids, a.agent_id, a.neighbours, a.t0,
                                       tel.pos_enu_m + a.offset, expected,
                                       a.cfg.runtime.start_tolerance_m + ANCHOR_SLACK_M)
            self.plan, self.ready_before_t0, self.referenced_t0 = None, False, None
            self.confirmed_before_t0, self.all_before_t0, self.all_m = False, False, None
            self.sent_m, self.complete_m, self.warned, self.error = -math.inf, None, False, ""
            self.began_w = now_w
        ag = self.agreement
        if not ag.all_confirmed:
            was = ag.complete
            for j, msg in a.bus.anchors().items():
                if j in ag.neighbours:
                    ag.merge(j, msg)
            if ag.complete and not was:
                self.complete_m = now_m
        if self.plan is not None and self.plan.done() and ag.self_id not in ag.digests:
            try:
                c, b = self.plan.result()
                ag.set_digest(plan_digest(self.config_key, ag.table(), c, b))
            except Exception:  # the plan failed: `latch` says so; nothing to confirm
                pass
        if self.plan is not None and self.plan.done() and now_w < a.t0 - CONFIRM_LEAD_S and \
                ag.digests_complete and not ag.disagreeing and not ag.digest_conflicts:
            self.confirmed_before_t0 = True
            ag.confirmed.add(ag.self_id)
        if ag.all_confirmed and self.all_m is None:
            self.all_m = now_m
            self.all_before_t0 = now_w < a.t0
        # every period until every agent is known to have confirmed and for a while after (our
        # neighbours may still be merging), then twice a second
        if self.all_m is None or now_m - self.all_m < ALL_PUBLISH_S or \
                now_m - self.sent_m >= AGREED_PUBLISH_S:
            a.bus.publish_anchor(ag.message())
            self.sent_m = now_m
        if ag.conflicts and not self.error:
            self.error = (f"agents disagree about {ag.conflicts} anchor(s): not planning, "
                          "holding")
            log.error("agent %d: %s", a.agent_id, self.error)
        if ag.complete and self.plan is None and not ag.conflicts:
            self.plan = plan_for(a.cfg, ag.table())
        if self.plan is not None and self.plan.done() and now_w < a.t0:
            self.ready_before_t0 = True
        t = now_w - a.t0
        waited = now_w - max(a.t0, self.began_w)  # from t0, or from when we began, if later
        if not self.warned and self.referenced_t0 is None and \
                waited > a.cfg.control.tracking.agree_timeout_s:
            self.warned = True
            self.error = (f"formation start not agreed {t:.1f} s after t0 (no anchor from "
                          f"agents {ag.missing}): holding" if not ag.complete else
                          f"formation start agreed but not planned {t:.1f} s after t0: holding")
            log.error("agent %d: %s", a.agent_id, self.error)

    def hold_target(self) -> np.ndarray:
        """Where the agent holds before t0: its anchor (so that it starts there)."""
        a = self.agent
        if self.agreement is None:
            return a.start
        return np.array(self.agreement.known[a.agent_id]) - a.offset

    def latch(self, t_s: float) -> None:
        """At every formation period (t_s since t0): the hold, then the reference once planned."""
        a = self.agent
        ag = self.agreement
        if ag is None:
            return
        anchor = np.array(ag.known[a.agent_id])[None]
        if not a.latched:
            a.ctrl = latch_reference(a.ctrl, anchor)  # hold at the anchor
            a.latched = True
        if self.referenced_t0 == a.t0 or self.plan is None or not self.plan.done():
            return
        try:
            c, b = self.plan.result()
        except Exception as exc:  # a planner failure: hold (safe), and say so
            self.referenced_t0 = a.t0
            self.error = f"planning failed: {exc!r}: holding"
            log.error("agent %d: %s", a.agent_id, self.error)
            return
        if not self.ready_before_t0:  # planned after t0: the agents would start apart in time
            # and on a steeper reference than the limits were checked for; hold instead
            self.referenced_t0 = a.t0
            self.error = f"formation start planned {t_s:.2f} s after t0, too late: holding"
            log.error("agent %d: %s", a.agent_id, self.error)
            return
        if not self.confirmed_before_t0 or not self.all_before_t0:  # not sure all fly ours
            self.referenced_t0 = a.t0
            unheard = [i for i in ag.ids if i not in ag.digests]
            self.error = (
                f"plans differ: agents {ag.disagreeing} would fly another plan than ours: "
                "holding" if ag.disagreeing and not unheard else
                f"plans differ: {ag.digest_conflicts} conflicting digest(s) heard: holding"
                if ag.digest_conflicts else
                f"plans not confirmed {CONFIRM_LEAD_S:g} s before t0 (" + (
                    f"no digest from agents {unheard}" if unheard else
                    "the plan and the digests came later") + "): holding"
                if not self.confirmed_before_t0 else
                f"not every agent confirmed the plan by t0 (none heard from agents "
                f"{[i for i in ag.ids if i not in ag.confirmed]}): holding")
            log.error("agent %d: %s", a.agent_id, self.error)
            return
        start = 0.0
        a.ctrl = latch_reference(a.ctrl, anchor, c, start, b[a.index][None])
        self.referenced_t0 = a.t0
        log.info("agent %d: formation start agreed; flying to %s by t_f (from %.2f s)",
                 a.agent_id, np.round(c - a.offset, 2).tolist(), start)

    def status(self) -> dict[str, Any]:
        ag = self.agreement
        if ag is None:
            return {}
        return {"known": len(ag.known), "missing": ag.missing, "conflicts": ag.conflicts,
                "rejected": ag.rejected,
                "flying": self.referenced_t0 == self.agent.t0 and not self.error,
                "digest": ag.digests.get(ag.self_id), "confirmed": self.confirmed_before_t0,
                "all_confirmed": self.all_before_t0,
                "error": self.error}
