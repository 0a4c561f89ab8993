"""The launcher's side of a mission (`gcs launch` and the dashboard follow it): the mission
agreed with the agents as they amend it, the slots reassigned after a loss, the agents lost in
flight and what the ground does about each, the reserves waiting to join."""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

from gcs.ground import Ground
from gcs.supervise import LAND_WAIT_S, MissionFailed, check_alive

if TYPE_CHECKING:
    from gcs.procs import Fleet

log = logging.getLogger("gcs.launch")
MISSION_SETTLE_MAX_S = 15.0  # a mission's launch waits this long past its end to settle
DISAGREE_S = 2.0  # agents reporting another mission than the launcher's this long: it ends
AMEND_WAIT_S = 15.0  # an amendment no agent has answered this long is not followed


def disagree_s(cfg) -> float:
    """How long agents may report another mission than the launcher's before it ends the
    mission: 2 s, or two status periods if those are longer."""
    return max(DISAGREE_S, 2.0 / cfg.bus.status_hz)


class MissionAgreement:
    """The mission the launcher (or the dashboard) follows: the file's, amended as the agents
    amend it (`agents.mission_amend`). An operator's amendment is followed once an agent has
    accepted it (its acknowledgement), in the order they were sent (each names the mission it
    amends: `base`), judged as of when it was sent; dropped when every agent that answered
    refused it, or after AMEND_WAIT_S without an answer. `check` ends the mission when an agent
    not lost has reported another mission's digest for `disagree_s`: an amendment that did not
    reach it, or that it refused while others flew it."""

    def __init__(self, cfg, t0: float):
        from agents.assemble import mission_plan
        from agents.mission_amend import digest

        self.cfg, self.t0 = cfg, t0
        self.steps = cfg.mission
        self.plan = mission_plan(cfg)
        self.digest = digest(cfg.mission)
        self._since: dict[int, float] = {}
        self._waiting: list[tuple[dict, float]] = []

    @property
    def waiting(self) -> bool:
        """An amendment sent and not yet answered (followed or dropped)."""
        return bool(self._waiting)

    def follow(self, amends: list[dict], answered) -> None:
        """`answered(id)`: True once an agent accepted command `id`, False once every agent
        that answered refused it, None before an answer."""
        from agents.mission_amend import AmendRefused, amend, digest, parse_steps

        now = time.monotonic()
        self._waiting += [(c, now) for c in amends]
        keep = []
        for c, since in self._waiting:
            got = answered(c.get("id"))
            if got is None and now - since < AMEND_WAIT_S:
                keep.append((c, since))
                continue
            if not got:
                log.warning("operator's mission %s: %s", c.get("id"),
                            "refused by the agents" if got is False else "no agent answered")
                continue
            try:
                sent = float(c.get("sent_s") or time.time())
                steps, plan = amend(self.cfg, self.steps, self.t0, float(c.get("not_before")),
                                    parse_steps(c.get("steps")), sent, c.get("base"))
            except (AmendRefused, TypeError, ValueError) as exc:
                log.warning("operator's mission %s, accepted by agents, refused here: %s",
                            c.get("id"), exc)
                continue
            self.steps, self.plan, self.digest = steps, plan, digest(steps)
            log.info("mission amended by the operator (%s): %d steps, %s, ends %.1f s after "
                     "t0", c.get("origin") or "?", len(steps),
                     ", ".join(st.kind for st in plan.steps), plan.end_s)
        self._waiting = keep

    def check(self, ground: Ground, ids: list[int], lost=()) -> None:
        now = time.monotonic()
        with ground.lock:
            said = {i: (ground.status.get(i) or {}).get("mission", {}).get("digest")
                    for i in ids if i not in lost}
        for i, d in said.items():
            if d is None or d == self.digest:
                self._since.pop(i, None)
                continue
            first = self._since.setdefault(i, now)
            if now - first >= disagree_s(self.cfg):
                others = sorted(j for j, x in said.items() if x not in (None, self.digest))
                raise MissionFailed(f"agents {others} fly another mission ({d}) than the "
                                    f"launcher's ({self.digest}): an amendment did not reach "
                                    "them, or they refused it")


class SlotReassignment:
    """`reassign_slots`: once agents are lost in a mission flown on, the launcher amends the
    mission (`agents.mission_amend.reassigned`, the fleet command `mission`, followed as an
    operator's once an agent accepted it): at the first step boundary REASSIGN_LEAD_S ahead, the
    shape flown is re-formed for the agents left, and every later shape made for them. Only
    once every lost vehicle is disarmed (a survivor's new slot may be where one was), and only
    where no new slot comes within the agents' safety distance of a lost agent's last reported
    position (where the others' avoidance still puts it: a dead agent's last beacon). One
    amendment at a time; again whenever the mission flown leaves out fewer agents than are lost
    (an operator's amendment after it drops its `without`)."""

    def __init__(self, cfg, ground: Ground, t0: float):
        self.cfg, self.ground, self.t0 = cfg, ground, t0
        self.tried: tuple | None = None  # (mission digest, lost) last judged

    def check(self, losses: Losses, agreed: MissionAgreement) -> None:
        from agents.checks_mission import keep_out_problems
        from agents.mission_amend import REASSIGN_LEAD_S, AmendRefused, amend, kind_of, reassigned

        lost = set(losses.lost)
        out = {self.cfg.ids[k] for k in agreed.plan.steps[-1].out}
        if not lost - out or agreed.waiting or self.tried == (agreed.digest, frozenset(lost)):
            return
        if any(losses.armed(i) is not False for i in lost):
            return  # not yet down (judged again next tick)
        self.tried = (agreed.digest, frozenset(lost))
        nb = time.time() + REASSIGN_LEAD_S
        steps = reassigned(self.cfg, agreed.steps, self.t0, nb, lost)
        why = None if steps is not None else "the mission is flown, or its shapes are offsets"
        if steps is not None:
            try:
                amended, plan = amend(self.cfg, agreed.steps, self.t0, nb, steps, time.time(),
                                      agreed.digest)
                pos = self.ground.latest_positions(sorted(lost))
                bad = [] if pos is None else keep_out_problems(
                    self.cfg, plan, len(amended) - len(steps) - 1, pos)
                why = bad[0][1] if bad else None
            except AmendRefused as exc:
                why = str(exc)
        if why:
            log.warning("agents %s lost: their slots not reassigned (%s)", sorted(lost), why)
            return
        body = {"steps": [st.model_dump(mode="json") for st in steps], "base": agreed.digest,
                "not_before": nb}
        cid = self.ground.send("mission", **body)
        log.warning("agents %s lost: their slots reassigned among the others from the first "
                    "step boundary after %.1f s (%s)", sorted(lost), nb - self.t0,
                    ", ".join(kind_of(st) for st in steps))
        agreed.follow([{"cmd": "mission", "id": cid, "sent_s": time.time(),
                        "origin": "gcs launch (reassign_slots)", **body}], acked(self.ground))


def acked(ground: Ground):
    """`MissionAgreement.follow`'s `answered` from a Ground's acknowledgements."""
    def answered(cid) -> bool | None:
        acks = ground.acks_for(cid) if isinstance(cid, str) else []
        if any(a.get("ok") for a in acks):
            return True
        return False if acks else None
    return answered


def mission_phase(plan, t_s: float) -> str:
    """What the terminal view says a mission is doing at t (since t0)."""
    k = plan.index_at(t_s)
    st = plan.steps[k]
    if t_s >= plan.end_s:
        return f"mission flown ({len(plan.steps)} steps): settling"
    return f"mission step {st.index + 1}/{len(plan.steps)}: {st.kind} " \
           f"({max(0.0, t_s - st.t0_s):.0f}/{st.t1_s - st.t0_s:.0f} s)"


class Reserves:
    """A mission's reserves (`agents[i].reserve`): on the ground until an operator's `gcs
    join`, then on their way in (status `joining`), then in the formation. `out`: those not
    yet in it (no formation error of the others'), `joined`: agent id -> seconds since t0 when
    each was first seen in it."""

    def __init__(self, cfg):
        self.ids = [a.id for a in cfg.agents if a.reserve]
        self.joined: dict[int, float] = {}

    def update(self, ground: Ground, t_s: float) -> None:
        with ground.lock:
            now = {i: dict(ground.status.get(i) or {}) for i in self.ids if i not in self.joined}
        for i, st in now.items():
            if st.get("state") == "FORMATION" and not st.get("joining"):
                self.joined[i] = t_s
                log.warning("reserve agent %d joined the formation at %.1f s", i, t_s)

    @property
    def out(self) -> set[int]:
        return {i for i in self.ids if i not in self.joined}


class Losses:
    """`on_agent_loss: continue`: the agents lost in flight, and what the ground does about
    each — an agent whose process died or that is in FAULT is lost (said once, with why). Its
    vehicle is landed: a dead agent's over its GCS link (`recorder`: it holds on offboard loss,
    in the fleet's way), a FAULT agent's by a `land` to that agent over the bus (it no longer
    commands its vehicle until told); asked again every 2 s while armed. A lost vehicle still
    armed LAND_WAIT_S after its loss ends the mission (the fleet is landed, it is named). The
    mission ends too when every agent is lost, or another process dies. `lost` maps agent id ->
    seconds since t0 when it was found lost; `gone`: those whose process died (their last
    beacons are not where their vehicles are: the contact watch leaves them out, and keeps a
    FAULT agent, whose beacons still say where its vehicle is)."""

    def __init__(self, ground: Ground, fleet: Fleet, ids: list[int], recorder,
                 system_ids: dict[int, int]):
        self.ground, self.fleet, self.ids = ground, fleet, ids
        self.recorder, self.system_ids = recorder, system_ids
        self.lost: dict[int, float] = {}
        self.gone: set[int] = set()
        self._asked: dict[int, float] = {}
        self._lost_m: dict[int, float] = {}

    def check(self, t_s: float, what: str) -> None:
        dead = self.fleet.dead()
        if any(n == "dashboard" for n, _ in dead):
            check_alive(self.fleet)  # says so once; the flight goes on
        gone = {}
        for name, rc in dead:
            if name == "dashboard":
                continue
            agents = [i for i, p in self.fleet.agent_proc.items() if p == name]
            if not agents:  # the mock, ...: the mission cannot go on
                raise MissionFailed(f"process died: {name} (exit {rc})")
            gone.update(dict.fromkeys(agents, f"its process died (exit {rc})"))
        self.gone |= set(gone)
        for i, s in self.ground.states(self.ids).items():
            if s == "FAULT" and i not in gone:
                gone[i] = f"FAULT: {self.ground.status.get(i, {}).get('reason')}"
        now = time.monotonic()
        for i, why in sorted(gone.items()):
            if i not in self.lost:
                self.lost[i], self._lost_m[i] = t_s, now
                log.warning("%s: agent %d lost at %.1f s (%s): its vehicle is landed, the "
                            "mission goes on without it", what, i, t_s, why)
        for i in self.lost:
            armed = self.armed(i)
            if armed is False:
                continue
            if now - self._lost_m[i] > LAND_WAIT_S:
                raise MissionFailed(f"{what}: the vehicle of lost agent {i} is still armed "
                                    f"{LAND_WAIT_S:g} s after its loss")
            if now - self._asked.get(i, -1e9) >= 2.0:
                self._asked[i] = now
                sysid = self.system_ids.get(i)
                if i in self.gone and self.recorder is not None and sysid is not None:
                    self.recorder.land(sysid)
                else:  # its agent is there (FAULT), or no GCS link: through the agent
                    self.ground.send("land", agents=[i])
        if len(self.lost) == len(self.ids):
            raise MissionFailed(f"{what}: every agent lost")

    def armed(self, i: int) -> bool | None:
        """Whether lost agent i's vehicle is armed, as its GCS link (a dead agent) or its
        agent's status says; None when unknown."""
        sysid = self.system_ids.get(i)
        if i in self.gone and self.recorder is not None and sysid is not None:
            return self.recorder.armed.get(sysid)
        with self.ground.lock:
            return (self.ground.status.get(i) or {}).get("armed")
