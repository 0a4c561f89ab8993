"""How `gcs launch` watches a mission and ends it: the states it waits for, the faults and
operator commands that stop it (each a mission outcome: `MissionFailed`, `OperatorStop`,
`OperatorHold`), and the landing that every ending goes through — confirmed landed and
disarmed, or the vehicles that are not named. A mission's own side (the agreed mission, the
losses, the reserves): `gcs.mission_watch`."""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agents.wire import id_ranges
from gcs.ground import Ground

if TYPE_CHECKING:
    from gcs.procs import Fleet
    from gcs.tlog import TlogRecorder

log = logging.getLogger("gcs.launch")
LAND_WAIT_S = 60.0  # the launcher waits this long for every vehicle to be landed and disarmed


class MissionFailed(RuntimeError):
    """The mission cannot go on; the message says why."""


class OperatorStop(Exception):
    """An operator's `gcs land` or `gcs abort` (from another terminal) ended the mission."""


class OperatorHold(Exception):
    """An operator's `gcs hold`: the mission stops, the fleet hovers until told to land."""


def check_operator(ground: Ground) -> list[dict]:
    """An operator's command, sent by someone else than this launcher, is a mission outcome;
    returns the amendments among them (`mission`: `gcs goto`, `gcs reshape`, `gcs mission`),
    for the launcher to follow as the agents do."""
    held, amends = None, []
    for c in ground.take_operator_commands():  # all of them: a land after a hold wins
        who = c.get("agents") or "all"
        if c["cmd"] in ("land", "abort"):
            raise OperatorStop(f"operator {c['cmd']} (agents {who})")
        if c["cmd"] == "hold":
            held = f"operator hold (agents {who})"
        if c["cmd"] == "mission":
            amends.append(c)
    if held:
        raise OperatorHold(held)
    return amends


def wait_states(ground: Ground, ids: list[int], states: set[str], timeout_s: float,
                fleet: Fleet, what: str, on_tick=None, amends: list | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        check_alive(fleet)
        now = ground.states(ids)
        if all(s in states for s in now.values()):
            return
        check_faults(ground, ids, what)
        got = check_operator(ground)
        if amends is not None:  # kept for the mission that follows
            amends += got
        if on_tick:
            on_tick()
        time.sleep(0.1)
    lagging = {i: s for i, s in ground.states(ids).items() if s not in states}
    raise MissionFailed(f"{what}: not reached after {timeout_s:g} s by " + ", ".join(
        f"agent {i} ({s or 'no status'})" for i, s in lagging.items()))


def check_heard(ground: Ground, ids: list[int], silent_s: float, what: str) -> None:
    """An agent whose beacons have not reached the ground for `silent_s` ends the mission:
    for agents on other machines, what a dead process is for the launch's own."""
    now = time.monotonic()
    with ground.lock:
        quiet = {i: now - ground.beacon_rx[i] if i in ground.beacon_rx else None for i in ids}
    quiet = {i: q for i, q in quiet.items() if q is None or q > silent_s}
    if quiet:
        raise MissionFailed(f"{what}: not heard on the bus for over {silent_s:g} s: " + ", ".join(
            f"agent {i}" for i in quiet))


def check_faults(ground: Ground, ids: list[int], what: str) -> None:
    """An agent in FAULT ends the mission (the fleet is then landed): say which and why."""
    faults = {i: ground.status.get(i, {}).get("reason") for i, s in ground.states(ids).items()
              if s == "FAULT"}
    if faults:  # agents of one reason named together: 26 of 100 unhealthy is one line
        by_reason: dict[str, list[int]] = {}
        for i, r in faults.items():
            by_reason.setdefault(str(r), []).append(i)
        raise MissionFailed(f"{what}: agent fault " + "; ".join(
            f"agent{'s' if len(g) > 1 else ''} {id_ranges(g)}: {r}"
            for r, g in by_reason.items()))


FENCE_BREACH_M = 0.5  # a reported position this far outside the geofence is a breach


def formation_wait_s(cfg, duration_s: float | None = None) -> float:
    """How long after t0 the launcher waits for the formation: `--duration`, else 2 t_f + 10 s
    (the predefined law), else 50 s."""
    tf = cfg.control.tf_s
    return duration_s or ((tf or 20.0) * 2.0 + 10.0)


def current_error(cfg, ground: Ground, offsets: np.ndarray | None = None,
                  without=()) -> float | None:
    """The formation error of the newest reported positions (`gcs.metrics.formation_error`)
    with `offsets` (N,3; the fleet file's by default), of the agents not in `without` (lost
    ones), None while an agent has none."""
    from gcs.metrics import formation_error

    ids = [i for i in cfg.ids if i not in without]
    pos = ground.latest_positions(ids)
    if pos is None or not ids:
        return None
    off = cfg.offsets_enu_m() if offsets is None else offsets
    row_of = {a: k for k, a in enumerate(cfg.ids)}  # (`index_of` per agent: N² at 100 drones)
    rows = [row_of[i] for i in ids]
    return float(formation_error(pos[None] + off[rows][None])[0])


class Watch:
    """What the launcher checks in the fleet's reported positions while it flies, every
    supervision tick: two bodies in contact, a body in an obstacle, a vehicle outside the
    geofence by more than FENCE_BREACH_M plus twice `vehicles.tolerance_floor_m` (the agents'
    own fence turns a vehicle back at its faces: one beyond is not under their control). Each
    ends the mission, named (the fleet is then landed)."""

    def __init__(self, cfg):
        from agents.assemble import obstacle_shapes
        from agents.control.obstacles import ObstacleSet

        self.cfg, self.ids = cfg, cfg.ids
        self.radii = np.array([a.body_radius_m for a in cfg.agents])
        self.obstacles = ObstacleSet(obstacle_shapes(cfg))  # all at once (20 Hz)
        g = cfg.runtime.geofence
        self.fence = None if g is None else (np.array(g.min_enu_m, float),
                                             np.array(g.max_enu_m, float))
        # beyond the vehicles' own position noise (PX4 SIH: vertical errors of decimetres)
        self.breach_m = FENCE_BREACH_M + 2.0 * cfg.vehicles.tolerance_floor_m

    def check(self, ground: Ground, what: str, without=()) -> None:
        """`without`: agents lost (a mission's `on_agent_loss: continue`): their last beacons
        are not where their vehicles are (landing), and are not judged."""
        ids, radii = self.ids, self.radii
        if without:
            keep = [k for k, i in enumerate(self.ids) if i not in without]
            ids, radii = [self.ids[k] for k in keep], self.radii[keep]
        pos = ground.latest_positions(ids)
        if pos is None or not np.isfinite(pos).all():
            return
        d = np.linalg.norm(pos[:, None] - pos[None], axis=2) + np.eye(len(ids)) * 1e9
        touch = np.argwhere(np.triu(d < radii[:, None] + radii[None, :]))
        if touch.size:
            i, j = touch[0]
            raise MissionFailed(f"{what}: contact: agents {ids[i]} and {ids[j]} "
                                f"{d[i, j]:.2f} m apart (bodies {radii[i]:g} + "
                                f"{radii[j]:g} m)")
        if self.obstacles.k:
            sd = self.obstacles.query(pos)[0]  # (N, K) signed distances
            inside = np.argwhere(sd < radii[:, None])
            if inside.size:
                i, k = inside[0]
                raise MissionFailed(f"{what}: contact: agent {ids[i]} with obstacle {k} "
                                    f"(clearance {sd[i, k]:.2f} m, body {radii[i]:g} m)")
        if self.fence is not None:
            lo, hi = self.fence
            out = np.maximum(lo - pos, 0.0) + np.maximum(pos - hi, 0.0)
            far = np.nonzero(np.linalg.norm(out, axis=1) > self.breach_m)[0]
            if far.size:
                i = far[0]
                raise MissionFailed(
                    f"{what}: geofence breach: agent {ids[i]} at "
                    f"[{', '.join(f'{x:.2f}' for x in pos[i])}] m, "
                    f"{np.linalg.norm(out[i]):.2f} m outside runtime.geofence")


def check_alive(fleet: Fleet) -> None:
    dead = fleet.dead()
    if any(n == "dashboard" for n, _ in dead) and not fleet.dashboard_lost:
        fleet.dashboard_lost = True  # the flight goes on without it
        log.warning("the dashboard stopped (exit %s); the fleet flies on, see logs/dashboard.log",
                    fleet.procs["dashboard"].returncode)
    dead = [(n, rc) for n, rc in dead if n != "dashboard"]
    if dead:
        raise MissionFailed("process died: " + ", ".join(f"{n} (exit {rc})" for n, rc in dead))


def hold_until_told(ground: Ground, fleet: Fleet, ids: list[int], tick, why: str, out: Path) -> str:
    """After an operator's hold: the fleet hovers, supervised (faults, processes), until the
    operator lands or aborts it, or Ctrl-C (which lands it); returns the outcome."""
    log.warning("%s: the mission is stopped and the fleet hovers; land it with `gcs land %s` "
                "(or Ctrl-C here)", why, out)
    while True:
        try:
            check_alive(fleet)
            check_faults(ground, ids, "held")
        except MissionFailed as exc:  # the outcome, said as such (and the fleet landed)
            return f"{why}, then {exc}"
        try:
            check_operator(ground)
        except OperatorStop as exc:
            return f"{why}, then {exc}"
        except OperatorHold:
            pass
        tick()
        time.sleep(0.1)


def land_all(ground: Ground, fleet: Fleet, ids: list[int], recorder: TlogRecorder | None = None,
             system_ids: dict[int, int] | None = None, on_tick=None, reserves=()
             ) -> dict[int, str]:
    """Land whatever is flying and wait, at most LAND_WAIT_S, until every vehicle is landed
    and disarmed. A vehicle whose agent process is gone (its PX4 holds on offboard loss) is
    landed by the ground itself, over its GCS link (`recorder`), and judged by that link's
    heartbeats. Returns the vehicles that are not down, each with what is known of it (state,
    mode, height, or the link's armed flag). `on_tick()` is called on every poll (the view).
    `reserves`: a mission's reserves (`agents[i].reserve`), told too even on the ground."""
    # (an agent this launch did not start runs elsewhere: it is reached over the bus)
    alive = [i for i in ids if i not in fleet.agent_proc or
             fleet.procs[fleet.agent_proc[i]].poll() is None]
    states = ground.states(alive)
    flying = [i for i, s in states.items() if s not in (None, "CONNECTING", "HEALTHY", "LANDED")]
    if flying:
        log.info("landing agents %s", flying)
    told = [i for i, s in states.items() if s is not None]
    if flying or set(told) & set(reserves):
        # the agents on the ground too: a stop they have acted on refuses any later motion
        # (a reserve's `gcs join` in flight), and they answer at once
        ground.send("land", agents=told)
    orphans = {}  # agent id -> system id of a vehicle still armed whose agent is gone
    if recorder is not None and system_ids:
        orphans = {i: system_ids[i] for i in ids if i not in alive and i in fleet.agent_proc
                   and recorder.armed.get(system_ids[i])}
    if orphans:
        log.warning("landing over the GCS link the vehicles of agents %s (their agents are "
                    "gone)", sorted(orphans))
    deadline, asked = time.monotonic() + LAND_WAIT_S, -math.inf
    while True:
        up = airborne(ground, flying)
        for i, sysid in orphans.items():
            if recorder.armed.get(sysid):
                up[i] = f"agent process gone; vehicle {sysid} armed (GCS link), landing it"
        if not up or time.monotonic() >= deadline:
            break
        if orphans and time.monotonic() - asked >= 2.0:  # asked again: a datagram can be lost
            asked = time.monotonic()
            for sysid in orphans.values():
                if recorder.armed.get(sysid):
                    recorder.land(sysid)
        if on_tick is not None:
            try:
                on_tick()  # the terminal view, live through the landing
            except Exception:  # a drawing problem never stops the landing
                log.debug("view failed", exc_info=True)
        time.sleep(0.2)
    return up


def airborne(ground: Ground, ids: list[int]) -> dict[int, str]:
    out = {}
    with ground.lock:
        status = {i: dict(ground.status.get(i, {})) for i in ids}
    for i in ids:
        st = status[i]
        state, armed = st.get("state"), st.get("armed")
        if state == "LANDED" or (state == "FAULT" and armed is False):
            continue
        z = (st.get("pos_enu_m") or [None] * 3)[2]
        out[i] = f"{state}, {st.get('mode')}, armed {armed}" + \
            (f", {z:.1f} m up" if isinstance(z, int | float) else "")
    return out
