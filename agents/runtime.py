"""The live agent: a fixed-rate loop that owns the agent's I/O and runs its lifecycle.

connect → healthy → (takeoff command) armed → takeoff → hold → (goto_start) goto start → ready
→ (start_formation at t0) formation → (hold | land | abort) hold / landing → landed.

Every period: read the vehicle (`VehicleLink.poll`), take fleet commands, advance the
lifecycle, command the vehicle, publish the beacon (and the status a few times a second). The
control law is `agents.control.controller.control_step` with N = 1, the same function the
offline simulator calls for the whole fleet.

Safety, none of it resting on timing:
- Every datum is aged by its sampling stamp (`NeighbourBus.latest`), not by its arrival. The
  formation gain is scaled by how much of the loop's delay margin the data age and the loop's
  own lateness eat (`degrade_scale`): a late loop or late data slows the formation, never
  destabilises it (the beacon's FLAG_DEGRADED says so). Avoidance keeps priority and full
  strength.
- Every agent ever heard stays an obstacle: a fresh one where its velocity takes it over its
  data's age (plus `control.lookahead_s`), a silent one at its last position carried on for at
  most `SILENT_DRIFT_S` (a vehicle whose agent went silent holds: see the failsafe below).
- Only graph neighbours that are fresh and in FORMATION drive the consensus; a silent,
  faulted, holding or landing neighbour pauses the formation motion until it is back.
- At connect the agent sets PX4's offboard-loss failsafe (`vehicles.offboard_loss`, hold by
  default: the vehicle stays where the fleet sees it, not PX4's RTL through the fleet) and is
  not healthy until the vehicle has confirmed it.
- If the agent's own loop stalled long enough for PX4 to leave OFFBOARD (a frozen process),
  it takes its vehicle back when it resumes (setpoints first, then OFFBOARD); a vehicle that
  left OFFBOARD for any other reason is not fought, and the agent faults.
- A vehicle silent for longer than `vehicles.vehicle_timeout_s` is no longer commanded and
  the agent reports it; non-finite inputs give a zero command; the velocity limits and the
  geofence bound every command.
- Landing is retried until the vehicle reports AUTO.LAND and confirmed by touchdown
  (landed and disarmed); out of a formation a drone first steps aside from any drone below.
  Stopping (SIGTERM/SIGINT) goes through the same path (`begin_exit`, `exit_done`): the
  vehicle is left in `runtime.on_exit` (hold or land), never in OFFBOARD without setpoints.
"""

from __future__ import annotations

import collections
import functools
import logging
import math
import time
from typing import Any

import numpy as np

from agents.assemble import (
    control_params,
    graph_by_id,
    graph_csr,
    obstacle_shapes,
    pinned_detours,
)
from agents.commands import FleetCommands
from agents.config import FleetConfig
from agents.control.barrier import sensing_for
from agents.control.controller import ControllerState, state_row
from agents.control.obstacles import ObstacleSet
from agents.formation import (
    OWN_CARRY_PERIODS,
    SILENT_DRIFT_S,
    FormationInputs,
    StaleGuard,
    carried,
    formation_inputs,
    solve_formation,
)
from agents.geofence import fence_command
from agents.identifying import StartIdentification
from agents.intake import MAX_PER_STEP
from agents.join import JOIN_OFFBOARD_S, enter_approach
from agents.landing import Landing
from agents.loopstats import LoopStats
from agents.ports import NeighbourBus, VehicleLink
from agents.status import agent_status
from agents.tracking_start import TrackingStart
from agents.wire import (
    FLAG_AVOIDING,
    FLAG_RECLAIMING,
    FLAG_VEHICLE_LOST,
    Lifecycle,
    StateBeacon,
    mission_tag,
)

log = logging.getLogger(__name__)
OFFBOARD_PRESTREAM_S = 1.2  # PX4 wants setpoints for > 1 s at > 2 Hz before OFFBOARD
STALL_S = 0.8  # a gap between two periods this long: PX4 may have declared offboard loss
RECLAIM_WINDOW_S = 15.0  # after our own stall, a vehicle found out of OFFBOARD is taken back


class AgentRuntime(FleetCommands, Landing):
    def __init__(self, cfg: FleetConfig, agent_id: int, bus: NeighbourBus, link: VehicleLink):
        self.cfg, self.agent_id, self.bus, self.link = cfg, agent_id, bus, link
        self.index = cfg.index_of(agent_id)
        agent = cfg.agents[self.index]
        self.offset = np.array(agent.offset_enu_m, float)
        self.start = np.array(agent.start_enu_m, float)
        self.static = agent.static
        # a mission's reserve: on the ground until `gcs join` (agents.join); "takeoff" then
        # "approach" while it joins, None once it flies the formation with the others
        self.reserve = agent.reserve
        self.joining: str | None = None
        self.join_asked_m = 0.0
        self.body_radius = agent.body_radius_m
        self.max_body_radius = max(a.body_radius_m for a in cfg.agents)  # of the others
        self.params = control_params(cfg)
        self.detours = pinned_detours(cfg, self.params)  # clear_slots: every agent's, by id
        self.obstacles = ObstacleSet(obstacle_shapes(cfg))
        self.attention = sensing_for(self.obstacles, self.params)  # the seed's or barriers
        adj = graph_csr(cfg)
        row = slice(adj.indptr[self.index], adj.indptr[self.index + 1])
        self.neighbours = [cfg.ids[j] for j in adj.indices[row]]
        self.weights = np.array(adj.data[row], float)
        self.index_of = {j: k for k, j in enumerate(cfg.ids)}
        # a mission (`control.mission`): the fleet file's graph by id, to repair it around
        # lost neighbours (agents.mission_inputs._neighbours); those lost, those used
        self.mission_graph = graph_by_id(cfg)
        self.lost: set[int] = set()
        # the reserves not yet seen flying the formation: lost to a mission until they have
        self.unjoined = {a.id for a in cfg.agents if a.reserve and a.id != agent_id}
        # the mission's steps as flown (amended in flight by the fleet command `mission`) and
        # their digest, in every status (agents.mission_amend)
        self.mission_steps = cfg.mission
        self.mission_digest = None
        if cfg.mission is not None:
            from agents.mission_amend import digest

            self.mission_digest = digest(cfg.mission)
        # neighbours whose beacons tag another mission than ours, since when (monotonic s)
        self.tag_apart: dict[int, tuple[int, float]] = {}  # j -> (its tag, since)
        self.mission_amendments = 0  # the amendments taken (in the beacons' mission tag)
        self.mission_behind = False  # a neighbour took one we have not: paused for good
        self.tag_said_m = -math.inf  # the start of the last such episode said in the log
        self.mission_used: list[int] = list(self.neighbours)
        self.mission_graph_used: tuple = ()  # (id, weight) of the edges used last period
        self.mission_e_v: np.ndarray | None = None  # and the consensus error they gave
        self.key_of = _key_map(tuple(cfg.ids), self.obstacles.k)  # one per fleet: shared
        self.period = 1.0 / cfg.control.rate_hz
        self.state = Lifecycle.CONNECTING
        self._ctrl_row: tuple[ControllerState, int] | None = None
        self.ctrl = ControllerState.initial(1)
        self.t0: float | None = None
        self.latched = False
        self.seq = 0
        self.flags = 0
        self.h = 0.0
        self.started_m = time.monotonic()
        self.entered_m = self.started_m
        self.prestream_since: float | None = None
        self.offboard_asked_m = -1e9
        self.next_status_m = 0.0  # when the next status is due (`_status_due`)
        self.reason = ""
        self.stats = LoopStats()
        self.last_u = np.zeros(3)
        self.sent_u: np.ndarray | None = None  # the setpoint sent in this period, if any
        self.sent_m = 0.0  # when it was sent (monotonic)
        self.nbr_age_s = -1.0  # the oldest neighbour datum used in this period
        self.was_offboard = False
        self.clearing_until: float | None = None  # landing: stepping aside until then
        # landing beside another drone: bodies apart by 0.3 m more than contact
        self.land_clearance_m = 2.0 * cfg.agents[self.index].body_radius_m + 0.3
        self.last_step_m: float | None = None
        self.loop_dt = self.period
        self.stalled_m = -1e9  # when our own loop last stalled for STALL_S or more
        self.land_asked_m = -1e9
        self.scale = 1.0  # this period's formation gain factor (degrade_scale)
        # the cap on the command from stale data about others (StaleGuard; set by
        # solve_formation), m/s, and the held age it comes from
        self.speed_cap, self.age_held = math.inf, 0.0
        self.stale_guard = StaleGuard.of(cfg, self.params, SILENT_DRIFT_S)
        self.exiting: str | None = None  # "land" | "hold" once stopping
        self.exit_since_m = 0.0
        self.paused_by: list[int] = []
        # id → (answer, when: monotonic s) of the commands acted on (agents.commands)
        self.answered: collections.OrderedDict[str, tuple[dict[str, Any], float]] = \
            collections.OrderedDict()
        self.last_stop_sent_s = -math.inf  # when the newest stop we acted on was first sent
        self.pending: FormationInputs | None = None
        self.degraded_count = 0
        self.degraded_logged_m = -1e9
        # law tracking: the agreement on the formation's start and the reference it gives
        self.tracking = TrackingStart(self) if self.params.law == "tracking" else None
        # vehicles.response.identify: the vehicle's response measured at its start
        self.identify = StartIdentification(self) if self.tracking is not None and \
            cfg.vehicles.response.identify else None
        self.failsafe = cfg.vehicles.offboard_loss
        if self.failsafe != "keep" and hasattr(link, "configure_failsafe"):
            link.configure_failsafe(self.failsafe)
        else:
            self.failsafe = "keep"

    # ---- the loop -----------------------------------------------------------------------------
    def run(self, stop) -> int:
        """Run at control.rate_hz until `stop()`; then leave the vehicle safe. 0 ok, 1 fault."""
        from agents.host import run_agents

        return run_agents([self], stop, flush=getattr(self.bus, "flush", None))

    def _account(self, dt: float) -> None:
        self.stats.periods += 1
        self.stats.compute_s.append(dt)

    def step(self) -> None:
        """One control period on its own (a host of several agents calls the three parts
        itself, with one batched controller call in the middle)."""
        self.begin_step()
        if self.pending is not None:
            solve_formation([self])
        self.end_step()

    def begin_step(self) -> None:
        """Read the vehicle and the commands, advance the lifecycle and command the vehicle —
        except in FORMATION, where the controller's inputs are left in `pending` for
        `solve_formation`, which calls `complete`."""
        now_m, now_w = time.monotonic(), time.time()
        self.pending = None
        if self.last_step_m is not None:
            self.loop_dt = now_m - self.last_step_m
            if self.loop_dt >= STALL_S:
                self.stalled_m = now_m
                log.warning("agent %d: control loop stalled for %.2f s", self.agent_id,
                            self.loop_dt)
        self.last_step_m = now_m
        tel = self.link.poll()
        self._tel, self._now_m, self._now_w = tel, now_m, now_w
        for cmd in self.bus.take_commands(MAX_PER_STEP):
            self._on_command(cmd, now_w)
        vehicle_fresh = tel.connected and now_m - tel.last_position_s < \
            self.cfg.vehicles.vehicle_timeout_s
        if self.state not in (Lifecycle.CONNECTING, Lifecycle.LANDED, Lifecycle.FAULT) and \
                not vehicle_fresh:
            self._fault("vehicle silent: no telemetry for "
                        f"{self.cfg.vehicles.vehicle_timeout_s:g} s; no longer commanding it")
            self.flags |= FLAG_VEHICLE_LOST
        self.sent_u, self.nbr_age_s = None, -1.0
        self._lifecycle(tel, now_m, now_w)

    def complete(self, u: np.ndarray, h: float) -> None:
        """The formation command of this period (from `solve_formation`): send it."""
        self.pending = None
        self.h = h
        self.flags = (self.flags | FLAG_AVOIDING) if h > 0 else (self.flags & ~FLAG_AVOIDING)
        self._stream(u, self._tel, self._now_m)

    def end_step(self) -> None:
        """Publish this period's beacon (and the status a few times a second)."""
        tel, now_m, now_w = self._tel, self._now_m, self._now_w
        if tel.last_position_s > 0 and math.isfinite(float(tel.pos_enu_m.sum())):
            self.seq += 1
            # where the vehicle is at the beacon's stamp: its position, streamed up to a
            # period before, carried on to now (`carried`); one older than the stream's
            # jitter (a stalled vehicle link) is sent as it is, stamped when it was sampled,
            # so that every receiver sees its age (their stale-data guards act on it)
            own_age = max(0.0, now_m - tel.last_position_s)
            if own_age <= OWN_CARRY_PERIODS * self.period:
                here, stamp = carried(tel.pos_enu_m, tel.vel_enu_m_s, own_age), now_w
            else:
                here, stamp = tel.pos_enu_m, now_w - own_age
            self.bus.publish_state(StateBeacon(
                self.agent_id, self.seq, stamp, self.state, here, tel.vel_enu_m_s,
                here + self.offset, self.flags,
                self.sent_u if self.sent_u is not None else np.zeros(3),
                self.h if self.state is Lifecycle.FORMATION else 0.0, self.nbr_age_s,
                self.stats.missed_deadlines, self.mission_tag))
        if self._status_due(now_m):
            self.bus.publish_status(self.status(tel, now_m))

    def _status_due(self, now_m: float) -> bool:
        """Whether this period carries the status: the first period does, then every
        1/`bus.status_hz` s on this agent's own phase (its id times the golden ratio, as a
        share of the interval), so that a host's agents spread their statuses over the
        periods instead of all sending theirs in one (100 statuses in one period made it late,
        and the ground took them in one burst). After a stall the agent goes back to its
        phase, not to a burst."""
        if now_m < self.next_status_m:
            return False
        dt = 1.0 / self.cfg.bus.status_hz
        nxt = self.next_status_m + dt
        if self.next_status_m == 0.0 or nxt <= now_m:
            nxt = now_m + dt * (0.5 + (self.agent_id * 0.6180339887) % 1.0)
        self.next_status_m = nxt
        return True

    @property
    def ctrl(self) -> ControllerState:
        """This agent's controller state: its own, or its row of the batched state that the
        host's last `solve_formation` left (split off when first read)."""
        if self._ctrl is None:
            stacked, k = self._ctrl_row
            self._ctrl = state_row(stacked, k)
        return self._ctrl

    @property
    def mission_tag(self) -> int:
        """Our mission's 16-bit tag, in every beacon (`agents.wire.mission_tag`)."""
        return mission_tag(self.mission_digest, self.mission_amendments)

    @ctrl.setter
    def ctrl(self, st: ControllerState) -> None:
        self._ctrl, self._ctrl_row = st, None

    def set_ctrl_row(self, stacked: ControllerState, k: int) -> None:
        """Our state is row k of `stacked` (a batched `control_step`'s result)."""
        self._ctrl, self._ctrl_row = None, (stacked, k)

    def _enter(self, s: Lifecycle) -> None:
        if s is not self.state:
            log.info("agent %d: %s -> %s", self.agent_id, self.state.name, s.name)
            self.state, self.entered_m = s, time.monotonic()
            if s is Lifecycle.GOTO_START:
                self.prestream_since = None

    def _fault(self, why: str) -> None:
        if self.state is not Lifecycle.FAULT:
            log.error("agent %d: %s", self.agent_id, why)
            self.reason = why
            self._enter(Lifecycle.FAULT)

    # ---- the lifecycle --------------------------------------------------------------------------
    def _lifecycle(self, tel, now_m: float, now_w: float) -> None:
        s, v = self.state, self.cfg.vehicles
        in_state = now_m - self.entered_m
        if s is Lifecycle.CONNECTING:
            failsafe_ok = self.failsafe == "keep" or self.link.failsafe_confirmed
            if tel.connected and tel.armable and tel.home_set and tel.last_position_s > 0 \
                    and failsafe_ok:
                self._enter(Lifecycle.HEALTHY)
            elif now_m - self.started_m > v.health_timeout_s:
                self._fault(f"vehicle not healthy after {v.health_timeout_s:g} s "
                            f"(connected={tel.connected}, armable={tel.armable}, "
                            f"home={tel.home_set}, offboard-loss failsafe "
                            f"{self.failsafe} confirmed={failsafe_ok})"
                            + (f": {why}" if (why := getattr(self.link, "signing_mismatch",
                                                             None)) else ""))
        elif s is Lifecycle.ARMED:
            if tel.armed:
                self.link.takeoff(max(1.0, float(self.start[2])))  # fleet-ENU altitude
                self._enter(Lifecycle.TAKEOFF)
            elif in_state > 5.0:
                self._fault(f"arming refused (result {self.link.results.get('arm')})")
        elif s is Lifecycle.TAKEOFF:
            up = tel.pos_enu_m[2] >= max(1.0, float(self.start[2])) - 0.35
            if up and tel.mode == "AUTO.LOITER" and self.joining == "takeoff":
                enter_approach(self)  # a reserve up, into the flying mission (agents.join)
            elif up and tel.mode == "AUTO.LOITER":
                self._enter(Lifecycle.HOLD)
            elif in_state > 60.0:
                self._fault("takeoff did not complete in 60 s")
        elif s in (Lifecycle.GOTO_START, Lifecycle.READY, Lifecycle.FORMATION) and \
                self.was_offboard and tel.mode != "OFFBOARD":
            if now_m - self.stalled_m < RECLAIM_WINDOW_S and tel.mode == "AUTO.LOITER" and \
                    tel.armed:
                # our own loop stalled and PX4's offboard-loss hold took over: take the
                # vehicle back (setpoints stream first, then OFFBOARD is asked again)
                log.warning("agent %d: vehicle in %s after our loop stalled: taking it back",
                            self.agent_id, tel.mode)
                self.was_offboard, self.prestream_since = False, None
                self.flags |= FLAG_RECLAIMING
            else:
                # PX4 left OFFBOARD by itself (a failsafe) or someone took over: never fight it
                self._fault(f"vehicle left OFFBOARD (now {tel.mode}); no longer commanding it")
        elif s in (Lifecycle.GOTO_START, Lifecycle.READY):
            u = self._goto(tel.pos_enu_m, self.start)
            at_start = tel.mode == "OFFBOARD" and \
                np.linalg.norm(self.start - tel.pos_enu_m) < self.cfg.runtime.start_tolerance_m
            ident = self.identify if s is Lifecycle.GOTO_START else None
            if ident is not None and (at_start or ident.began_m is not None):
                u = ident.step(tel, now_m, u)  # the manoeuvre, then the fit (agents.identify)
                if self.state is Lifecycle.FAULT:  # refused: the vehicle was put in hold
                    return
            elif ident is not None:
                ident.away()
            self._stream(u, tel, now_m)
            if ident is not None:
                ident.sent(self.sent_u, now_m, self.sent_m)
            if s is Lifecycle.GOTO_START and at_start and (ident is None or ident.done) and \
                    self.state is Lifecycle.GOTO_START:
                self._enter(Lifecycle.READY)
        elif s is Lifecycle.FORMATION:
            if self.joining is not None and not self.was_offboard:
                if in_state > JOIN_OFFBOARD_S:  # it hovers in PX4's hold: no longer ours
                    self._fault(f"joining: the vehicle not in OFFBOARD {JOIN_OFFBOARD_S:g} s "
                                f"after its take-off (now {tel.mode})")
                    return
                self._stream(np.zeros(3), tel, now_m)  # a joiner: the join begins in OFFBOARD
                return
            if self.tracking is not None and self.t0 is not None:
                self.tracking.step(tel, now_m, now_w)  # agree on the start (law tracking)
            if self.t0 is not None and now_w < self.t0:
                hold = self.start if self.tracking is None else self.tracking.hold_target()
                self._stream(self._goto(tel.pos_enu_m, hold), tel, now_m)  # until t0
            else:
                self.pending = formation_inputs(self, tel, now_m, now_w)
        elif s is Lifecycle.LANDING:
            self._landing(tel, now_m)

    def _stream(self, u: np.ndarray, tel, now_m: float) -> None:
        """Send a setpoint; enter OFFBOARD once they have streamed long enough."""
        u = np.asarray(u, float)
        if not math.isfinite(float(u.sum())):
            u = np.where(np.isfinite(u), u, 0.0)
        u = self._fence(u, tel.pos_enu_m)
        self.last_u = self.sent_u = u
        self.sent_m = time.monotonic()  # when it went out (what identification records)
        self.link.send_velocity_enu(u)
        if tel.mode == "OFFBOARD":
            if self.flags & FLAG_RECLAIMING:
                log.info("agent %d: vehicle back in OFFBOARD", self.agent_id)
                self.flags &= ~FLAG_RECLAIMING
            self.was_offboard = True
        else:
            if self.prestream_since is None:
                self.prestream_since = now_m
            elif now_m - self.prestream_since > OFFBOARD_PRESTREAM_S and \
                    now_m - self.offboard_asked_m >= 1.0:
                self.offboard_asked_m = now_m  # ask, and ask again once a second
                self.link.start_offboard()

    def _goto(self, pos: np.ndarray, target: np.ndarray) -> np.ndarray:
        d = target - pos
        u = 1.0 * d
        speed = float(np.linalg.norm(u))
        lim = self.cfg.runtime.goto_speed_m_s
        return u * (lim / speed) if speed > lim else u

    def _fence(self, u: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """The geofence on a command (`agents.geofence`)."""
        return fence_command(self.cfg.runtime, u, pos)

    # ---- status and exit ------------------------------------------------------------------------
    def status(self, tel, now_m: float) -> dict[str, Any]:
        """This agent's status, a few times a second to the ground (`agents.status`)."""
        return agent_status(self, tel, now_m, time.time())


@functools.lru_cache(maxsize=8)
def _key_map(ids: tuple[int, ...], first: int) -> dict[int, int]:
    """Each agent's attention key (after the `first` fixed obstacles): one dict for all of a
    host's agents, so that what is worked out from it per snapshot is shared (read-only)."""
    return {aid: first + k for k, aid in enumerate(ids)}
