"""Agreeing on the formation's start before it moves (`law: tracking`, agents/control/tracking.py).

When an agent enters FORMATION it latches its *anchor*, its virtual position q_v = q + v at
that moment, and holds there. The anchors are flooded over the graph: every agent publishes
the table of anchors it knows (`fleet/<fleet>/agent/<id>/anchor`, JSON) and merges the tables
of its graph neighbours, and only theirs. After as many rounds as the graph's diameter every
agent holds every anchor, in the config's agent order, to the bit (JSON floats round-trip
exactly). From that table each computes the same consensus point and plan
(`agents.assemble.tracking_reference`) and flies its own row of it.

What can go wrong, and what happens:
- a table for another formation start (another t0) is ignored;
- a malformed table (not a mapping of ids to three numbers, unknown ids, non-finite numbers,
  an anchor further than the start tolerance + 0.5 m from that agent's configured start) is
  dropped and counted; an anchor for our own id is never taken from anyone (ours is the truth);
- two neighbours that disagree about an agent's anchor (a liar, or a restarted agent): the
  first value heard is kept, the conflict counted and reported, and the agent does not plan:
  it holds (agents holding different tables would fly different plans);
- an agent that never answers: the table stays incomplete, and the agents hold where they
  latched (`AgentRuntime` says so after `control.tracking.agree_timeout_s`).

The same table gives the same plan on one build of numpy and scipy; across machines a last
bit could differ. So once its plan is ready each agent floods a digest of what it will fly
(`plan_digest`: the config, the table, the point and every detour, to the bit) the same way.
An agent confirms itself once it holds every agent's digest, all the same as its own, a
margin before t0 (`agents.tracking_start.CONFIRM_LEAD_S`); the confirmations are flooded too,
and nobody moves unless it knows every agent confirmed by t0. Agents that would fly different
plans, or that could not be sure in time, hold where they latched and say why. (Two rounds:
an agent that confirmed late is known to all, or to none, unless the flooding itself takes
longer than the margin.)

The plan takes a fraction of a second of numpy (`agents.control.plan`); it runs on a worker
thread, once per agent host for one agreed table (`plan_for`), so that no control period waits
for it.
"""

from __future__ import annotations

import hashlib
import math
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

MAX_ABS_M = 1e5  # an anchor further than this from the datum is garbage
DIGEST_HEX = 16  # a plan digest: the first 64 bits of a SHA-256, in hex


def plan_digest(config_key: str, table: np.ndarray, c: np.ndarray, b: np.ndarray) -> str:
    """What an agent will fly, to the bit: the config it planned with (`config_key`, a hash of
    it: t_f, the law's parameters), the agreed table, the point and the detours (little-endian
    float64), hashed."""
    h = hashlib.sha256(config_key.encode())
    for x in (table, c, b):
        h.update(np.ascontiguousarray(x, dtype="<f8").tobytes())
    return h.hexdigest()[:DIGEST_HEX]


class Agreement:
    """One agent's side of the flooding for one formation start t0."""

    def __init__(self, fleet_ids: list[int], self_id: int, neighbours: list[int], t0: float,
                 qv: np.ndarray, expected: np.ndarray | None = None,
                 tolerance_m: float = math.inf):
        self.ids, self.self_id, self.t0 = list(fleet_ids), self_id, float(t0)
        # where each agent's anchor can be (its configured start + offset) and how far off:
        # an anchor further is a lie or garbage
        self.expected = None if expected is None else {
            a: np.asarray(e, float) for a, e in zip(self.ids, expected, strict=True)}
        self.tolerance_m = tolerance_m
        self.neighbours = set(neighbours)
        self.known: dict[int, tuple[float, float, float]] = {
            self_id: tuple(float(x) for x in np.asarray(qv, float).reshape(3))}
        self.rejected = 0
        self.conflicts = 0
        self._seen: dict[int, int] = {}  # neighbour → size of its last table merged
        self.digests: dict[int, str] = {}  # agent → the digest of the plan it will fly
        self.digest_conflicts = 0  # neighbours that told two digests for one agent
        self.confirmed: set[int] = set()  # agents known to have confirmed the plan

    @property
    def complete(self) -> bool:
        return len(self.known) == len(self.ids)

    @property
    def missing(self) -> list[int]:
        return [a for a in self.ids if a not in self.known]

    @property
    def digests_complete(self) -> bool:
        return len(self.digests) == len(self.ids)

    @property
    def disagreeing(self) -> list[int]:
        """The agents whose plan digest differs from ours (all, if we have none yet)."""
        own = self.digests.get(self.self_id)
        return sorted(a for a, d in self.digests.items() if d != own)

    def set_digest(self, digest: str) -> None:
        self.digests[self.self_id] = digest

    @property
    def all_confirmed(self) -> bool:
        return len(self.confirmed) == len(self.ids)

    def message(self) -> dict[str, Any]:
        return {"agent": self.self_id, "t0": self.t0,
                "known": {str(a): list(v) for a, v in sorted(self.known.items())},
                "digests": {str(a): d for a, d in sorted(self.digests.items())},
                "confirmed": sorted(self.confirmed)}

    def _merge_confirmed(self, got: Any) -> None:
        if got is None:
            return
        fleet = set(self.ids)
        if not isinstance(got, list) or len(got) > len(self.ids) or not all(
                isinstance(a, int) and not isinstance(a, bool) and a in fleet for a in got):
            self.rejected += 1
            return
        self.confirmed.update(a for a in got if a != self.self_id)  # ours is ours to say

    def _merge_digests(self, table: Any) -> None:
        if table is None:
            return  # none known yet
        if not isinstance(table, dict) or len(table) > len(self.ids):
            self.rejected += 1
            return
        parsed: dict[int, str] = {}
        fleet = set(self.ids)
        for key, val in table.items():
            try:
                aid = int(key) if isinstance(key, str) else -1
            except ValueError:
                aid = -1
            if aid not in fleet or not (isinstance(val, str) and len(val) == DIGEST_HEX and
                                        all(ch in "0123456789abcdef" for ch in val)):
                self.rejected += 1
                return
            parsed[aid] = val
        for aid, val in parsed.items():
            if aid == self.self_id:
                continue  # ours is what we computed
            have = self.digests.get(aid)
            if have is None:
                self.digests[aid] = val
            elif have != val:
                self.digest_conflicts += 1  # the first heard stays

    def merge(self, sender: int, msg: Any) -> None:
        """Take a neighbour's table (as it arrived: checked here)."""
        if sender not in self.neighbours or not isinstance(msg, dict):
            return
        if msg.get("agent") != sender or msg.get("t0") != self.t0:
            return  # another agent's, or another start's
        self._merge_digests(msg.get("digests"))
        self._merge_confirmed(msg.get("confirmed"))
        table = msg.get("known")
        if not isinstance(table, dict) or len(table) > len(self.ids):
            self.rejected += 1
            return
        if self._seen.get(sender) == len(table) and self.complete:
            return
        parsed: dict[int, tuple[float, float, float]] = {}
        fleet = set(self.ids)
        for key, val in table.items():
            if not (isinstance(key, str) and isinstance(val, list) and len(val) == 3 and
                    all(isinstance(x, int | float) and not isinstance(x, bool) for x in val)):
                self.rejected += 1
                return
            try:
                aid = int(key)
            except ValueError:
                self.rejected += 1
                return
            vec = (float(val[0]), float(val[1]), float(val[2]))
            if aid not in fleet or \
                    not all(math.isfinite(x) and abs(x) < MAX_ABS_M for x in vec):
                self.rejected += 1
                return
            if self.expected is not None and \
                    float(np.linalg.norm(np.array(vec) - self.expected[aid])) > self.tolerance_m:
                self.rejected += 1  # nowhere near where that agent can be
                return
            parsed[aid] = vec
        self._seen[sender] = len(table)
        for aid, vec in parsed.items():
            have = self.known.get(aid)
            if have is None:
                self.known[aid] = vec
            elif have != vec:
                self.conflicts += 1  # the first heard stays (our own is never replaced)

    def table(self) -> np.ndarray:
        """The anchors (N,3) in the fleet's agent order (complete tables only)."""
        return np.array([self.known[a] for a in self.ids], np.float64)


_POOL: ThreadPoolExecutor | None = None
_PLANS: dict[tuple, Future] = {}
_LOCK = threading.Lock()


def plan_for(cfg, table: np.ndarray) -> Future:
    """The future (c (3,), b (N,3)) of `agents.assemble.tracking_reference` for an agreed
    table, computed once per process for one table (the agents of a host share it)."""
    global _POOL
    key = (hashlib.sha256(cfg.model_dump_json().encode()).hexdigest(), table.tobytes())
    with _LOCK:
        got = _PLANS.get(key)
        if got is None:
            if _POOL is None:
                _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="plan")
            if len(_PLANS) > 8:
                _PLANS.clear()
            got = _PLANS[key] = _POOL.submit(_plan, cfg, table)
        return got


def _plan(cfg, table: np.ndarray):
    """The plan, and the profiles a start at t0 flies (built here, not in a control period)."""
    from agents.assemble import response, tracking_reference
    from agents.control.tracking import profile_of

    c, b = tracking_reference(cfg, table)
    if not (np.isfinite(c).all() and np.isfinite(b).all()):
        raise ValueError("the plan is not finite")
    for shape in ("septic", "bump"):
        profile_of(response(cfg), cfg.control.tracking.tf_s, shape)
    return c, b
