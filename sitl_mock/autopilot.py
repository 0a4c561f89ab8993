"""PX4's mode logic for one vehicle, as a pure state machine: no sockets, no clock.

Time comes in as `now_s` (seconds since the mock booted); positions and velocities in the fleet
ENU frame (metres, m/s). The server feeds it commands and setpoints and asks it, every physics
tick, for the velocity the vehicle should fly (`velocity_command`) and to advance its timers
(`tick`). What PX4 would say comes out as `texts` (STATUSTEXT) for the server to send.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sitl_mock.px4 import (
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    MAV_STATE_ACTIVE,
    MAV_STATE_CRITICAL,
    MAV_STATE_STANDBY,
    PARAMS,
    RCL_ACTION_MODE,
    Mode,
)

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_CMD
CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 20, 21, 22
CMD_DO_SET_MODE, CMD_COMPONENT_ARM_DISARM = 176, 400
FORCE_MAGIC = 21196
SEV_CRITICAL, SEV_WARNING, SEV_INFO = 2, 4, 6

GROUND_EPS_M = 0.02
TAKEOFF_DETECT_M = 0.3
LAND_DETECT_S = 0.6
HOLD_P_XY, HOLD_P_Z = 0.95, 1.0
G_M_S2 = 9.80665
# AUTO.TAKEOFF after PX4's TakeoffHandling (mc_pos_control): motors spool up for
# COM_SPOOLUP_TIME after arming, then the climb-rate limit ramps over MPC_TKO_RAMP_T from
# -g / MPC_Z_VEL_P_ACC (zero thrust) to MPC_TKO_SPEED. PX4's auto trajectory then follows that
# limit with bounded acceleration and brakes before the takeoff altitude; the two constants below
# are those effective bounds, fitted to the recorded PX4 SIH takeoff (shared/reference: local z
# RMS 0.11 m over the climb, time to 90 % of the height 7.0 s vs PX4's 6.95 s).
TKO_ACC_M_S2 = 1.0
TKO_BRAKE_M_S2 = 0.3


@dataclass
class Setpoint:
    """An offboard setpoint in the fleet ENU frame; None where the type_mask ignores it."""

    t_s: float
    vel_enu_m_s: np.ndarray | None = None
    pos_enu_m: np.ndarray | None = None
    yaw_enu_rad: float | None = None
    yaw_rate_rad_s: float | None = None


@dataclass
class Autopilot:
    instance: int
    home_enu_m: np.ndarray  # where it booted: home and local origin
    boot_time_s: float = 4.0  # armable after this (PX4 SIH: 4–7 s)
    params: dict[str, float] = field(default_factory=lambda: {p.name: p.default for p in PARAMS})
    armed: bool = False
    mode: Mode = Mode.AUTO_LOITER
    landed_state: int = LANDED_ON_GROUND
    failsafe: bool = False
    yaw_enu_rad: float = math.pi / 2  # facing north
    texts: list[tuple[int, str]] = field(default_factory=list)
    setpoint: Setpoint | None = None
    # the last few setpoints: a physics tick for a moment before the newest one's receipt
    # (catching up after the mock's own loop stalled) flies the newest received by then, so that
    # no command acts before it arrived
    recent: list[Setpoint] = field(default_factory=list)
    hold_enu_m: np.ndarray | None = None
    takeoff_alt_m: float = 0.0
    armed_at_s: float = -1.0
    ground_since_s: float | None = None
    landed_at_s: float | None = None
    took_off: bool = False
    rtl_phase: str = ""
    rtl_alt_m: float = 0.0
    intended_mode: Mode = Mode.AUTO_LOITER  # the user's choice; a failsafe does not change it
    _tko_vz: float = 0.0  # AUTO.TAKEOFF: the climb rate the trajectory has reached (m/s)
    _tko_ramp: bool = False  # this takeoff started on the ground: spool-up and ramp apply

    @property
    def system_id(self) -> int:
        return self.instance + 1

    def armable(self, now_s: float) -> bool:
        return now_s >= self.boot_time_s

    def system_status(self) -> int:
        if self.failsafe:
            return MAV_STATE_CRITICAL
        return MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY

    def say(self, text: str, severity: int = SEV_INFO) -> None:
        self.texts.append((severity, text))

    # ---- commands --------------------------------------------------------------------------
    def command(self, cmd: int, p: list[float], pos: np.ndarray, now_s: float) -> int:
        """A COMMAND_LONG/INT for the autopilot; returns the MAV_RESULT to acknowledge."""
        if cmd == CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(p, pos, now_s)
        # PX4 SITL (main, 2026) accepts NAV_TAKEOFF, NAV_LAND and RTL while disarmed too: the
        # mode changes, the vehicle stays on the ground and says nothing; arming in
        # AUTO.TAKEOFF then takes off (QGroundControl's flow). Measured in this project.
        if cmd == CMD_NAV_TAKEOFF:
            alt = self.params["MIS_TAKEOFF_ALT"]
            if math.isfinite(p[6]):
                alt = p[6] - self._alt0_amsl
            else:
                if self.armed:
                    self.say(f"Using default takeoff altitude: {alt:.1f} m")
            self.takeoff_alt_m = float(np.clip(alt, 0.5, 80.0))
            self._enter(Mode.AUTO_TAKEOFF, pos, now_s)
            return ACCEPTED
        if cmd == CMD_NAV_LAND:
            self._enter(Mode.AUTO_LAND, pos, now_s)
            if self.armed:
                self.say("Landing at current position")
            return ACCEPTED
        if cmd == CMD_NAV_RETURN_TO_LAUNCH:
            self._enter(Mode.AUTO_RTL, pos, now_s)
            return ACCEPTED
        if cmd == CMD_DO_SET_MODE:
            if not (math.isfinite(p[1]) and math.isfinite(p[2])):
                return DENIED
            mode = Mode.from_main_sub(int(p[1]), int(p[2]))
            return UNSUPPORTED if mode is None else self.set_mode(mode, pos, now_s)
        return UNSUPPORTED

    _alt0_amsl: float = 0.0  # set by the server: the datum's altitude (NAV_TAKEOFF param 7)

    def _arm_disarm(self, p: list[float], pos: np.ndarray, now_s: float) -> int:
        forced = p[1] == FORCE_MAGIC
        if p[0] == 1.0:
            if self.armed:
                return ACCEPTED
            if not (self.armable(now_s) or forced):
                # PX4's Commander: a refused arm (or disarm) is TEMPORARILY_REJECTED
                self.say("Arming denied: system not ready (preflight checks)", SEV_CRITICAL)
                return TEMPORARILY_REJECTED
            self.armed, self.armed_at_s, self.took_off = True, now_s, False
            self.landed_state, self.failsafe = LANDED_ON_GROUND, False
            self.hold_enu_m = np.array(pos, float)
            self.say("Armed by external command")
            return ACCEPTED
        if p[0] == 0.0:
            if not self.armed:
                return ACCEPTED
            if self.landed_state != LANDED_ON_GROUND and not forced:
                self.say("Disarming denied: not landed", SEV_CRITICAL)
                return TEMPORARILY_REJECTED
            self._disarm("Disarmed by external command")
            return ACCEPTED
        return DENIED

    def _disarm(self, text: str) -> None:
        self.armed, self.failsafe = False, False
        self.mode, self.setpoint = Mode.AUTO_LOITER, None
        self.intended_mode = Mode.AUTO_LOITER
        self.landed_state = LANDED_ON_GROUND
        self.say(text)

    def set_mode(self, mode: Mode, pos: np.ndarray, now_s: float) -> int:
        if mode is Mode.OFFBOARD:
            sp = self.setpoint
            if sp is None or now_s - sp.t_s > 1.0:
                self.say("Switching to Offboard is currently not available", SEV_CRITICAL)
                return TEMPORARILY_REJECTED
        # PX4 answers every refused mode change with TEMPORARILY_REJECTED
        if mode is Mode.AUTO_MISSION:
            self.say("Switching to Mission is currently not available", SEV_CRITICAL)
            return TEMPORARILY_REJECTED
        if mode is Mode.AUTO_TAKEOFF and not self.armed:
            self.say("Switching to Takeoff is currently not available", SEV_CRITICAL)
            return TEMPORARILY_REJECTED
        self._enter(mode, pos, now_s)
        return ACCEPTED

    def _enter(self, mode: Mode, pos: np.ndarray, now_s: float, *, failsafe: bool = False,
               hold: np.ndarray | None = None) -> None:
        if mode is not self.mode or mode in (Mode.AUTO_LOITER, Mode.POSCTL):
            self.hold_enu_m = np.array(pos if hold is None else hold, float)
        if mode is Mode.AUTO_TAKEOFF and mode is not self.mode:
            self._tko_vz, self._tko_ramp = 0.0, not self.took_off
        if mode is Mode.AUTO_RTL and self.armed:
            home = self.home_enu_m
            far = math.hypot(*(pos[:2] - home[:2])) > self.params["RTL_MIN_DIST"]
            climb = self.params["RTL_RETURN_ALT"] if far else 5.0
            self.rtl_alt_m = max(float(pos[2]), home[2] + climb)
            self.rtl_phase = "climb"
            above = self.rtl_alt_m - home[2]
            self.say(f"RTL: start return at {self._alt0_amsl + self.rtl_alt_m:.0f} m "
                     f"({above:.0f} m above destination)")
        if mode is not Mode.OFFBOARD and self.mode is Mode.OFFBOARD:
            self.setpoint = None if mode is not Mode.OFFBOARD else self.setpoint
        self.mode = mode
        self.failsafe = failsafe
        if not failsafe:
            self.intended_mode = mode

    # ---- offboard --------------------------------------------------------------------------
    def on_setpoint(self, sp: Setpoint) -> None:
        if self.setpoint is None:
            self.recent.clear()  # a new offboard stream: nothing before it counts
        self.setpoint = sp
        self.recent.append(sp)
        if len(self.recent) > 8:
            del self.recent[0]

    def in_force(self, now_s: float) -> Setpoint | None:
        """The setpoint in force at `now_s`: the newest received by then. A tick that runs
        behind the mock's clock (catching up after a stall) never sees one that came after it,
        to fly or to keep the stream alive by; one from before the 8 kept, the oldest kept."""
        sp = self.setpoint
        if sp is None or sp.t_s <= now_s:
            return sp
        return next((r for r in reversed(self.recent) if r.t_s <= now_s), self.recent[0])

    # ---- the control the autopilot asks of the vehicle --------------------------------------
    def velocity_command(self, pos: np.ndarray, vel: np.ndarray, now_s: float,
                         dt_s: float) -> np.ndarray:
        """ENU velocity command (3,) for this tick; zero on the ground when disarmed."""
        p = self.params
        if not self.armed:
            return np.zeros(3)
        hold = self.hold_enu_m if self.hold_enu_m is not None else pos
        u = np.zeros(3)
        m = self.mode
        if m is Mode.OFFBOARD and self.setpoint is not None:
            sp = self.in_force(now_s)
            if sp.pos_enu_m is not None:
                u = np.array([HOLD_P_XY, HOLD_P_XY, HOLD_P_Z]) * (sp.pos_enu_m - pos)
                if sp.vel_enu_m_s is not None:
                    u = u + sp.vel_enu_m_s
            elif sp.vel_enu_m_s is not None:
                u = sp.vel_enu_m_s.copy()
            if sp.yaw_enu_rad is not None:
                err = (sp.yaw_enu_rad - self.yaw_enu_rad + math.pi) % (2 * math.pi) - math.pi
                self.yaw_enu_rad += float(np.clip(3.0 * err, -3.5, 3.5)) * dt_s
            elif sp.yaw_rate_rad_s is not None:
                self.yaw_enu_rad += float(np.clip(sp.yaw_rate_rad_s, -3.5, 3.5)) * dt_s
        elif m is Mode.AUTO_TAKEOFF:
            u[:2] = HOLD_P_XY * (hold[:2] - pos[:2])
            u[2] = self._takeoff_climb(pos, now_s, dt_s)
        elif m is Mode.AUTO_LAND or (m is Mode.AUTO_RTL and self.rtl_phase == "land"):
            u[:2] = HOLD_P_XY * (hold[:2] - pos[:2])
            agl = pos[2] - self.home_ground_z
            u[2] = -(p["MPC_LAND_SPEED"] if agl > p["MPC_LAND_ALT2"] else p["MPC_LAND_CRWL"])
        elif m is Mode.AUTO_RTL:
            u = self._rtl(pos)
        else:  # AUTO.LOITER, POSCTL without sticks: hold where entered
            u = np.array([HOLD_P_XY, HOLD_P_XY, HOLD_P_Z]) * (hold - pos)
        return self._limit(u)

    home_ground_z: float = 0.0

    def _takeoff_climb(self, pos: np.ndarray, now_s: float, dt_s: float) -> float:
        """AUTO.TAKEOFF climb rate (m/s, up): PX4's spool-up and ramp, then brake to altitude."""
        p = self.params
        v_tko = p["MPC_TKO_SPEED"]
        limit = v_tko
        if self._tko_ramp:  # from the ground: spool up, then ramp from zero thrust
            v0 = -G_M_S2 / max(p["MPC_Z_VEL_P_ACC"], 0.01)
            start = max(self.armed_at_s + p["COM_SPOOLUP_TIME"], self._mode_since(now_s))
            ramp = p["MPC_TKO_RAMP_T"]
            progress = 1.0 if ramp <= dt_s else (now_s - start) / ramp
            limit = v0 if progress < 0 else v0 + min(progress, 1.0) * (v_tko - v0)
        d = self.home_ground_z + self.takeoff_alt_m - float(pos[2])
        brake = (min(math.sqrt(2.0 * TKO_BRAKE_M_S2 * d), HOLD_P_Z * d) if d > 0
                 else HOLD_P_Z * d)
        want = min(limit, brake)
        self._tko_vz = want if want < self._tko_vz else min(want, self._tko_vz
                                                            + TKO_ACC_M_S2 * dt_s)
        return self._tko_vz

    def _rtl(self, pos: np.ndarray) -> np.ndarray:
        home, p = self.home_enu_m, self.params
        u = np.zeros(3)
        if self.rtl_phase == "climb":
            u[:2] = HOLD_P_XY * (self.hold_enu_m[:2] - pos[:2])
            u[2] = min(p["MPC_Z_VEL_MAX_UP"], HOLD_P_Z * (self.rtl_alt_m - pos[2]) + 0.3)
            if pos[2] >= self.rtl_alt_m - 0.1:
                self.rtl_phase = "return"
        elif self.rtl_phase == "return":
            d = home[:2] - pos[:2]
            dist = math.hypot(*d)
            speed = min(p["MPC_XY_CRUISE"], HOLD_P_XY * dist)
            if dist > 1e-6:
                u[:2] = d / dist * speed
            u[2] = HOLD_P_Z * (self.rtl_alt_m - pos[2])
            if dist < 0.3:
                self.rtl_phase = "land"
                self.hold_enu_m = np.array([home[0], home[1], pos[2]])
        return u

    def _limit(self, u: np.ndarray) -> np.ndarray:
        p = self.params
        h = math.hypot(u[0], u[1])
        if h > p["MPC_XY_VEL_MAX"]:
            u[:2] *= p["MPC_XY_VEL_MAX"] / h
        u[2] = min(max(u[2], -p["MPC_Z_VEL_MAX_DN"]), p["MPC_Z_VEL_MAX_UP"])
        return u

    _mode_t0: float = 0.0
    _mode_seen: Mode | None = None

    def _mode_since(self, now_s: float) -> float:
        if self._mode_seen is not self.mode:
            self._mode_seen, self._mode_t0 = self.mode, now_s
        return self._mode_t0

    # ---- timers: failsafes, takeoff and landing detection, auto-disarm ----------------------
    def tick(self, pos: np.ndarray, vel: np.ndarray, now_s: float) -> None:
        p = self.params
        self._mode_since(now_s)
        if not self.armed:
            return
        agl = pos[2] - self.home_ground_z
        on_ground = agl <= GROUND_EPS_M and vel[2] <= 0.05
        if self.mode is Mode.OFFBOARD:
            sp = self.in_force(now_s)
            if sp is None or now_s - sp.t_s > p["COM_OF_LOSS_T"]:
                self._offboard_lost(pos, now_s)
        if self.mode is Mode.AUTO_TAKEOFF and agl >= self.takeoff_alt_m - p["NAV_MC_ALT_RAD"]:
            # PX4's navigator: takeoff done within NAV_MC_ALT_RAD; Hold at the takeoff point
            goal = np.array([*self.hold_enu_m[:2], self.home_ground_z + self.takeoff_alt_m])
            self._enter(Mode.AUTO_LOITER, pos, now_s, hold=goal)
        if not self.took_off:
            # EXTENDED_SYS_STATE as PX4 SIH: ON_GROUND until the takeoff is detected, then
            # TAKEOFF while AUTO.TAKEOFF climbs, IN_AIR after
            if agl > TAKEOFF_DETECT_M:
                self.took_off = True
                self.landed_state = (LANDED_TAKEOFF if self.mode is Mode.AUTO_TAKEOFF
                                     else LANDED_IN_AIR)
                self.say("Takeoff detected")
            elif self.mode is Mode.AUTO_TAKEOFF:
                self.landed_state = LANDED_ON_GROUND
            elif (p["COM_DISARM_PRFLT"] > 0 and
                  now_s - self.armed_at_s > p["COM_DISARM_PRFLT"]):
                self._disarm("Disarmed by auto preflight disarming")
            return
        landing = self.mode is Mode.AUTO_LAND or (self.mode is Mode.AUTO_RTL and
                                                  self.rtl_phase == "land")
        if self.landed_state != LANDED_ON_GROUND:
            self.landed_state = (LANDED_LANDING if landing else LANDED_TAKEOFF
                                 if self.mode is Mode.AUTO_TAKEOFF else LANDED_IN_AIR)
            if on_ground:
                self.ground_since_s = self.ground_since_s or now_s
                if now_s - self.ground_since_s >= LAND_DETECT_S:
                    self.landed_state, self.landed_at_s = LANDED_ON_GROUND, now_s
                    self.say("Landing detected")
            else:
                self.ground_since_s = None
        elif not on_ground:
            self.landed_state, self.ground_since_s, self.landed_at_s = LANDED_IN_AIR, None, None
        elif (self.landed_at_s is not None and p["COM_DISARM_LAND"] > 0 and
              now_s - self.landed_at_s >= p["COM_DISARM_LAND"]):
            self._disarm("Disarmed by landing")

    def _offboard_lost(self, pos: np.ndarray, now_s: float) -> None:
        """PX4 with no RC (SITL): COM_OBL_RC_ACT needs RC, so it falls back to NAV_RCL_ACT
        (2 = Return, as recorded); NAV_RCL_ACT 0 (disabled) still holds rather than drift."""
        p = self.params
        action = RCL_ACTION_MODE.get(int(p["NAV_RCL_ACT"]), Mode.AUTO_RTL)
        self._enter(action or Mode.AUTO_LOITER, pos, now_s, failsafe=True)
