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
