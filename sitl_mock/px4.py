"""PX4 facts the mock reproduces: custom modes, HEARTBEAT flags, sensor bits, parameters.

Sources: the PX4 SITL session in shared/reference (HEARTBEAT fields per phase, SYS_STATUS bits,
parameter values read back from PX4 v1.16-era main), and PX4's published mode encoding.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

# ---- MAVLink enums used here (values from the common dialect) ----------------------------------
MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
FLAG_CUSTOM, FLAG_AUTO, FLAG_GUIDED, FLAG_STABILIZE, FLAG_MANUAL, FLAG_ARMED = 1, 4, 8, 16, 64, 128
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4


class Mode(IntEnum):
    """PX4 flight modes as custom_mode = main << 16 | sub << 24."""

    POSCTL = 3 << 16
    OFFBOARD = 6 << 16
    AUTO_TAKEOFF = (4 << 16) | (2 << 24)
    AUTO_LOITER = (4 << 16) | (3 << 24)
    AUTO_MISSION = (4 << 16) | (4 << 24)
    AUTO_RTL = (4 << 16) | (5 << 24)
    AUTO_LAND = (4 << 16) | (6 << 24)

    @property
    def label(self) -> str:
        return {"POSCTL": "POSCTL", "OFFBOARD": "OFFBOARD"}.get(
            self.name, self.name.replace("_", "."))

    @staticmethod
    def from_main_sub(main: int, sub: int) -> Mode | None:
        custom = (int(main) << 16) | ((int(sub) << 24) if int(main) == 4 else 0)
        try:
            return Mode(custom)
        except ValueError:
            return None


# CURRENT_MODE.standard_mode (MAV_STANDARD_MODE) per PX4 mode, as recorded: TAKEOFF 8, RTL 5
# (SAFE_RECOVERY), LAND 7, LOITER and OFFBOARD 0 (non-standard); POSCTL and MISSION after PX4's
# standard-mode table (POSITION_HOLD 1, MISSION 6).
STANDARD_MODE: dict[Mode, int] = {Mode.POSCTL: 1, Mode.AUTO_TAKEOFF: 8, Mode.AUTO_RTL: 5,
                                  Mode.AUTO_LAND: 7, Mode.AUTO_MISSION: 6}


def base_mode(mode: Mode, armed: bool) -> int:
    """HEARTBEAT base_mode as PX4 sends it (recorded: AUTO.* 29, OFFBOARD 17, +128 armed)."""
    if mode is Mode.OFFBOARD:
        flags = FLAG_CUSTOM | FLAG_STABILIZE
    elif mode is Mode.POSCTL:
        flags = FLAG_CUSTOM | FLAG_MANUAL | FLAG_STABILIZE | FLAG_GUIDED
    else:
        flags = FLAG_CUSTOM | FLAG_AUTO | FLAG_GUIDED | FLAG_STABILIZE
    return flags | (FLAG_ARMED if armed else 0)


# SYS_STATUS sensor bits as recorded from PX4 SIH (present, enabled, health with PREARM_CHECK)
SENSORS_PRESENT = 50348079
SENSORS_ENABLED = 50413615
SENSORS_HEALTH = 320915519
PREARM_CHECK_BIT = 0x10000000
GPS_BIT = 0x20


class ParamType(IntEnum):
    INT32 = 6
    REAL32 = 9


@dataclass(frozen=True)
class ParamDef:
    name: str
    default: float
    type: ParamType
    minimum: float | None = None
    maximum: float | None = None


# The PX4 parameters that matter to offboard fleets, with PX4's defaults and types.
PARAMS: tuple[ParamDef, ...] = (
    ParamDef("MIS_TAKEOFF_ALT", 2.5, ParamType.REAL32, 0.0, 80.0),
    ParamDef("COM_OF_LOSS_T", 1.0, ParamType.REAL32, 0.0, 60.0),
    ParamDef("COM_OBL_RC_ACT", 0, ParamType.INT32, 0, 7),
    ParamDef("NAV_RCL_ACT", 2, ParamType.INT32, 0, 6),
    ParamDef("COM_RC_IN_MODE", 0, ParamType.INT32, 0, 4),
    ParamDef("COM_DISARM_LAND", 2.0, ParamType.REAL32, -1.0, 20.0),
    ParamDef("COM_DISARM_PRFLT", 10.0, ParamType.REAL32, -1.0, 20.0),
    ParamDef("MPC_XY_VEL_MAX", 12.0, ParamType.REAL32, 0.0, 20.0),
    ParamDef("MPC_XY_CRUISE", 5.0, ParamType.REAL32, 3.0, 20.0),
    ParamDef("MPC_Z_VEL_MAX_UP", 3.0, ParamType.REAL32, 0.5, 8.0),
    ParamDef("MPC_Z_VEL_MAX_DN", 1.5, ParamType.REAL32, 0.5, 4.0),
    ParamDef("MPC_ACC_HOR", 3.0, ParamType.REAL32, 2.0, 15.0),
    ParamDef("MPC_LAND_SPEED", 0.7, ParamType.REAL32, 0.6, 5.0),
    ParamDef("MPC_LAND_CRWL", 0.3, ParamType.REAL32, 0.1, 1.0),
    ParamDef("MPC_LAND_ALT2", 1.0, ParamType.REAL32, 0.0, 122.0),
    ParamDef("MPC_TKO_SPEED", 1.5, ParamType.REAL32, 1.0, 5.0),
    ParamDef("MPC_TKO_RAMP_T", 3.0, ParamType.REAL32, 0.0, 5.0),
    ParamDef("MPC_Z_VEL_P_ACC", 4.0, ParamType.REAL32, 2.0, 15.0),
    ParamDef("COM_SPOOLUP_TIME", 1.0, ParamType.REAL32, 0.0, 30.0),
    ParamDef("NAV_MC_ALT_RAD", 0.8, ParamType.REAL32, 0.05, 200.0),
    ParamDef("MPC_XY_P", 0.95, ParamType.REAL32, 0.0, 2.0),
    ParamDef("MPC_Z_P", 1.0, ParamType.REAL32, 0.0, 1.5),
    ParamDef("RTL_RETURN_ALT", 30.0, ParamType.REAL32, 0.0, 150.0),
    ParamDef("RTL_DESCEND_ALT", 10.0, ParamType.REAL32, 2.0, 100.0),
    ParamDef("RTL_MIN_DIST", 10.0, ParamType.REAL32, 0.5, 100.0),
    ParamDef("MAV_SYS_ID", 1, ParamType.INT32, 1, 250),
    ParamDef("SYS_AUTOSTART", 10040, ParamType.INT32),
    ParamDef("BAT1_N_CELLS", 4, ParamType.INT32, 1, 16),
)
PARAM_INDEX = {p.name: i for i, p in enumerate(PARAMS)}

# RC-loss actions (NAV_RCL_ACT) → the mode PX4 takes; with no RC (SITL) PX4 takes this on
# offboard loss too, since COM_OBL_RC_ACT's actions need RC
RCL_ACTION_MODE = {0: None, 1: Mode.AUTO_LOITER, 2: Mode.AUTO_RTL, 3: Mode.AUTO_LAND,
                   5: Mode.AUTO_LOITER, 6: Mode.AUTO_LOITER}
