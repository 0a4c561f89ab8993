"""A mission's side of an agent's period (`agents.formation.formation_inputs` calls it): the
neighbours its consensus reads — lost ones repaired around (`on_agent_loss: continue`), ones
that fly another mission (the beacons' mission tag), a reserve's join — and the latches of
each step and of every change of the graph, so that the command stays continuous
(docs/missions.md)."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from agents.control.consensus import carried_beacons, consensus_error
from agents.control.controller import latch_step
from agents.control.mission import (
    offset_change,
    regraph_latch,
    regraph_step,
    repaired_weights,
    step_latch,
)
from agents.join import join_progress
from agents.wire import FLAG_JOINING, Lifecycle

if TYPE_CHECKING:
    from agents.runtime import AgentRuntime

log = logging.getLogger("agents.formation")
# a neighbour whose beacons tag another mission than ours this long is lost to us (with
# `on_agent_loss: continue`, else it pauses us): amendments reach agents a little apart, and
# take over at a step boundary ahead
MISSION_APART_S = 1.0
# a neighbour in these is lost to a mission (`_neighbours`): the ground lands a lost agent's
# vehicle, and one that lands is out of the formation for good
GONE = (Lifecycle.FAULT, Lifecycle.LANDING, Lifecycle.LANDED)


def mission_neighbours(a: AgentRuntime, plan, step: int, latest, now_m: float,
                       timeout: float) -> tuple[np.ndarray, list, list, float, bool]:
    """(the neighbours' virtual positions, their weights, the neighbours held or lost, the
    oldest datum's age, whether the formation pauses) for mission step `step` (its offsets
    are this agent's now: `a.offset`)."""
    offsets = plan.steps[step].offsets
    a.offset = offsets[a.index]
    if a.joining is not None:  # a reserve joining (agents.join): pinned to its reference
        a.mission_used = []  # alone until it has
        return np.zeros((0, 3)), [], [], 0.0, False
    qv_n, w, held, oldest, paused = _neighbours(a, latest, now_m, timeout, offsets)
    if a.index in plan.steps[step].out:  # left out (the ground took it for lost): no slot of
        paused = True  # its own; it holds, avoiding, until told
    return qv_n, w, held, oldest, paused


def mission_latch(a: AgentRuntime, plan, step: int, t: float, qv: np.ndarray, nb: np.ndarray,
                  wt: np.ndarray, paused: bool) -> None:
    """The latches of this period: a step begun (`_latch_mission_step`), a graph changed
    (`_graph_changed`, or in the period of a step's latch, faded out), a join's progress."""
    e_v = consensus_error(qv, nb, wt)
    graph = tuple(zip(a.mission_used, wt[0][:len(a.mission_used)].tolist(), strict=True))
    if a.ctrl.step_k[0] != step:
        # the first form latches with its neighbours heard (on the repaired graph under
        # `continue`; one heard again later is `_graph_changed`), as (32) does; later steps
        # start from the plan (`step_latch`)
        if step > 0 or not paused:
            _latch_mission_step(a, plan, step, qv, wt, e_v)
            if step > 0 and a.mission_graph_used and graph != a.mission_graph_used and \
                    a.mission_e_v is not None:
                # the graph changed in the same period: what the latch does not take up (e_v
                # less the offsets' part against the last step's), faded out
                h0 = 1.0 if plan.steps[step].tf_s > 0.0 else 0.0
                delta = e_v - h0 * a.ctrl.e_v0 - a.mission_e_v
                a.ctrl = a.ctrl._replace(regraph=regraph_latch(
                    a.ctrl.regraph, np.array([True]), t, delta))
    elif graph != a.mission_graph_used:
        _graph_changed(a, plan, step, t, e_v)
    a.mission_graph_used, a.mission_e_v = graph, e_v
    if a.joining is not None:
        join_progress(a, plan, step, t, qv)


def _neighbours(a: AgentRuntime, latest, now_m: float, timeout: float,
                        offsets: np.ndarray) -> tuple[np.ndarray, list, list, float, bool]:
    """Under a mission: the neighbours this agent's consensus reads (q_vj from their beacons'
    positions and the step's offsets, which every agent knows, so a neighbour a period behind
    across a step's start is read right), their weights, the neighbours held or lost, the
    oldest datum's age, and whether the formation pauses.

    A neighbour silent past `bus.neighbour_timeout_s`, in FAULT, landing or landed (GONE) is
    lost, and stays lost until it flies the formation again; with
    `on_agent_loss: continue` its edge goes to its own neighbours that are heard
    (`agents.control.mission.repaired_weights`) and the mission flies on; otherwise (the
    fleet is landed on a loss) the formation pauses, as without a mission. A neighbour that
    holds, lands or is not yet flying pauses it too (an operator's hold, a landing: the fleet
    stops with it; under `continue` an operator's `gcs land --agents` of one is a loss). An
    agent that hears none of its neighbours, repaired ones included,
    pauses (it may be the one cut off: what the others take it to do)."""
    repair = a.cfg.on_agent_loss == "continue"
    mine = a.mission_tag
    apart: set[int] = set()  # neighbours lost (or holding us) for flying another mission

    def verdict(j: int) -> str:
        got = latest.get(j)
        if got is None or now_m - got[1] > timeout or got[0].lifecycle in GONE or \
                got[0].flags & FLAG_JOINING:  # (a reserve on its way in: agents.join)
            return "lost"
        if got[0].lifecycle is Lifecycle.FORMATION:
            if _apart(a, j, got[0].mission_tag, mine, now_m, repair):  # another mission
                apart.add(j)
                return "lost" if repair else "held"
            a.unjoined.discard(j)
            return "ok"
        # lost once, lost until it flies the formation again (a lost agent is landed); a
        # reserve, until it has joined
        return "lost" if repair and (j in a.lost or j in a.unjoined) else "held"

    edges = [(j, float(wj)) for j, wj in zip(a.neighbours, a.weights, strict=True)]
    say = {j: verdict(j) for j, _ in edges}
    if a.mission_behind or (edges and apart == set(say)):
        # a neighbour has taken an amendment this agent has not, or every neighbour flies
        # another mission: this agent is the one that differs (no repair around them: their
        # substitutes fly theirs too); it pauses
        a.mission_used = []
        return np.zeros((0, 3)), [], sorted(apart), 0.0, True
    lost = {j for j, v in say.items() if v == "lost"}
    if repair:
        for _ in range(len(a.cfg.ids)):  # a substitute that is lost too is routed around
            if lost:
                edges = repaired_weights(a.mission_graph, a.agent_id, lost)
            say.update({j: verdict(j) for j, _ in edges if j not in say})
            more = {j for j, _ in edges if say[j] == "lost"} - lost
            if not more:
                break
            lost |= more
    held = sorted(j for j, _ in edges if say[j] != "ok")
    if repair and lost != a.lost:
        if lost - a.lost:
            log.warning("agent %d: neighbour(s) %s lost: the graph repaired around them, "
                        "the mission goes on with %s", a.agent_id, sorted(lost - a.lost),
                        [j for j, _ in edges if j not in lost])
        if a.lost - lost:
            log.info("agent %d: neighbour(s) %s heard again", a.agent_id,
                     sorted(a.lost - lost))
        a.lost = lost
    used, w, oldest = [], [], 0.0
    a.mission_used = [j for j, _ in edges if say[j] == "ok"]
    for j, wj in edges:
        if say[j] != "ok":
            continue
        got = latest[j]
        age = now_m - got[1]
        a.stats.neighbour_age_s.append(age)
        a.nbr_age_s = max(a.nbr_age_s, age)
        oldest = max(oldest, age)
        used.append((j, got[0], age))
        w.append(wj)
    qv_n = carried_beacons(used, "pos_enu_m")
    if used:
        qv_n += offsets[[a.index_of[j] for j, _, _ in used]]
    paused = bool(a.neighbours) and (not w or any(say[j] == "held" for j, _ in edges) or
                                     (not repair and bool(lost)))
    return qv_n, w, (held if (paused or not repair) else []), oldest, paused


def _graph_changed(a: AgentRuntime, plan, step: int, t: float, e_v: np.ndarray) -> None:
    """Under a mission, the graph in use changed (a neighbour lost, repaired, back, a reserve
    joined): the change of the consensus error is taken up so that the feedback goes on from
    last period's value instead of jumping by the edges' change
    (`agents.control.mission.regraph_step`)."""
    if a.mission_e_v is None:
        return
    a.ctrl = regraph_step(a.ctrl, np.array([True]), plan, step, t, e_v - a.mission_e_v)


def _apart(a: AgentRuntime, j: int, theirs: int, mine: int, now_m: float,
           repair: bool) -> bool:
    """Whether neighbour j, in FORMATION, has flown another mission than ours for
    MISSION_APART_S (`agents.wire.mission_tag`: a count of amendments and a part of the
    digest). One ahead of us in amendments sets `a.mission_behind` (this agent missed one:
    it pauses); one behind, or on a mission of the same count but another digest, is apart
    (lost to us, or it holds us). Tags 0 (no mission, or an older sender) are not judged."""
    if not theirs or not mine or theirs == mine:
        if j in a.tag_apart:
            del a.tag_apart[j]
        return False
    tag, since = a.tag_apart.get(j, (None, now_m))
    if tag != theirs:
        a.tag_apart[j] = (theirs, now_m)
        since = now_m
    if now_m - since < MISSION_APART_S:
        return False
    ahead = 0 < (((theirs >> 12) - (mine >> 12)) & 0xF) < 8
    if since > a.tag_said_m:
        a.tag_said_m = since
        log.warning("agent %d: neighbour %d flies another mission (tag %04x, this agent's "
                    "%04x) for %.1f s: %s", a.agent_id, j, theirs, mine, now_m - since,
                    "this agent missed an amendment: formation paused" if ahead else
                    "taken for lost" if repair else "formation paused")
    if ahead:
        a.mission_behind = True
    return not ahead


def _latch_mission_step(a: AgentRuntime, plan, step: int, qv: np.ndarray, wt: np.ndarray,
                        e_v: np.ndarray) -> None:
    """Begin mission step `step` (`agents.control.mission.step_latch`), e_v this period's."""
    dv = offset_change(plan, step)
    e_dv = np.zeros(3)
    for j, wj in zip(a.mission_used, wt[0].tolist(), strict=False):  # (no neighbour: 0)
        e_dv += wj * (dv[a.index_of[j]] - dv[a.index])
    e0, q0 = step_latch(plan, step, np.array([a.index]), qv, e_v, e_dv[None])
    a.ctrl = latch_step(a.ctrl, np.array([True]), step, e0, q0)
    join = a.ctrl.join
    if a.joining is not None and np.isfinite(join[0, 0]):
        # a joiner's start q_j is virtual: it moves with the offsets as q_v and r do, or the
        # blend h_j q_j + (1 − h_j) r would jump by h_j Δv
        join = join.copy()
        join[0, 2:] += dv[a.index]
        a.ctrl = a.ctrl._replace(join=join)
    log.info("agent %d: mission step %d (%s) begins", a.agent_id, plan.steps[step].index,
             plan.steps[step].kind)


