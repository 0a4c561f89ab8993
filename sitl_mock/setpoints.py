"""Offboard setpoints as PX4 reads them: SET_POSITION_TARGET_LOCAL_NED → a Setpoint (pure)."""

from __future__ import annotations

import math

import numpy as np

from sitl_mock.autopilot import Setpoint

# POSITION_TARGET_TYPEMASK
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = 0b111, 0b111000, 0b111000000
IGNORE_YAW, IGNORE_YAW_RATE = 1024, 2048
FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 1, 7, 8, 9


def parse_setpoint(msg, now_s: float, yaw_enu_rad: float, here_enu_m: np.ndarray,
                   origin_enu_m: np.ndarray) -> Setpoint | None:
    """SET_POSITION_TARGET_LOCAL_NED → a Setpoint in fleet ENU, or None if unusable.

    `here_enu_m` the vehicle's position (for the offset and body frames), `origin_enu_m` its
    local origin (LOCAL_NED positions are relative to it). A NaN, infinite or absurd (> 1e6)
    used field makes the whole setpoint unusable: it is ignored, never flown."""
    mask = msg.type_mask
    frame = msg.coordinate_frame
    if frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED,
                     FRAME_BODY_OFFSET_NED):
        return None
    use_pos = (mask & IGNORE_POS) != IGNORE_POS
    use_vel = (mask & IGNORE_VEL) != IGNORE_VEL
    use_yaw = not mask & IGNORE_YAW
    use_rate = not mask & IGNORE_YAW_RATE
    if not (use_pos or use_vel):
        return None  # yaw (rate) alone: PX4 needs a position, velocity or acceleration
    vals = []
    if use_pos:
        vals += [msg.x, msg.y, msg.z]
    if use_vel:
        vals += [msg.vx, msg.vy, msg.vz]
    if use_yaw:
        vals.append(msg.yaw)
    if use_rate:
        vals.append(msg.yaw_rate)
    if not vals or not all(math.isfinite(x) and abs(x) < 1e6 for x in vals):
        return None  # nothing usable, or NaN/inf/absurd: ignored, never flown
    psi = math.pi / 2 - yaw_enu_rad  # NED yaw
    body = frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)

    def to_enu(x: float, y: float, z: float) -> np.ndarray:
        """A vector of the message's frame in fleet ENU (plain floats: every setpoint)."""
        if body:
            x, y = math.cos(psi) * x - math.sin(psi) * y, math.sin(psi) * x + math.cos(psi) * y
        return np.array((y, x, -z))  # NED -> ENU

    pos = None
    if use_pos:
        relative = frame in (FRAME_LOCAL_OFFSET_NED, FRAME_BODY_OFFSET_NED, FRAME_BODY_NED)
        base = here_enu_m if relative else origin_enu_m
        pos = base + to_enu(msg.x, msg.y, msg.z)
    vel = to_enu(msg.vx, msg.vy, msg.vz) if use_vel else None
    yaw = (math.pi / 2 - msg.yaw) if use_yaw else None
    rate = -msg.yaw_rate if use_rate else None
    return Setpoint(now_s, vel, pos, yaw, rate)
