"""PX4 facts both links need: mode names from HEARTBEAT, command ids, the setpoint mask."""

from __future__ import annotations

PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
            7: "STABILIZED"}
PX4_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}
PREARM_CHECK = 0x10000000
SENSOR_GPS = 0x20
VELOCITY_ONLY_MASK = 0x0DC7  # SET_POSITION_TARGET_LOCAL_NED: use vx, vy, vz; ignore the rest
MAV_FRAME_LOCAL_NED = 1
CMD = {"arm": 400, "disarm": 400, "takeoff": 22, "land": 21, "rtl": 20, "set_mode": 176,
       "request_message": 512}
MODE_OFFBOARD = (129, 6, 0)  # DO_SET_MODE params: base (custom enabled | armed), main, sub
MODE_HOLD = (129, 4, 3)  # AUTO.LOITER


def px4_mode_name(custom_mode: int) -> str:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = PX4_MAIN.get(main, f"MAIN{main}")
    if main == 4:
        return f"AUTO.{PX4_AUTO_SUB.get(sub, sub)}"
    return name


# offboard-loss action -> (NAV_RCL_ACT, COM_OBL_RC_ACT) as PX4 numbers them (v1.14 on); PX4
# with no RC (SITL, most companion-computer setups) takes NAV_RCL_ACT, with RC COM_OBL_RC_ACT
FAILSAFE_PARAMS = {"hold": (1, 5), "land": (3, 4)}


class FailsafeParams:
    """The offboard-loss failsafe a link sets at connect, and whether the vehicle confirmed
    it (its echoed INT32 values in `params`). Mixed into both links."""

    _failsafe: dict[str, int]
    params: dict[str, int]

    def configure_failsafe(self, action: str) -> None:
        """What PX4 does on offboard loss: "hold" (stay put) or "land" (in place)."""
        rcl, obl = FAILSAFE_PARAMS[action]
        self._failsafe = {"NAV_RCL_ACT": rcl, "COM_OBL_RC_ACT": obl}

    @property
    def failsafe_confirmed(self) -> bool:
        return all(self.params.get(k) == v for k, v in self._failsafe.items())
