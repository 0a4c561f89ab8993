"""The checks of `law: tracking` (agents/control/tracking.py): the shortest t_f its references
allow from the config's starts, the refusal below it, and how far a stalled host's vehicles fly
unsteered. Re-exported by `agents.checks`."""

from __future__ import annotations

import numpy as np

from agents.config import FleetConfig
from agents.control.consensus import virtual_positions

_PLANNED: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _planned(cfg: FleetConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q_v(0), c, b) of the config's own starts: the plan the agents would fly, computed once
    per config for the checks that all need it (`gcs check` asks three times)."""
    from agents.assemble import tracking_reference

    key = cfg.model_dump_json()
    got = _PLANNED.get(key)
    if got is None:
        qv = virtual_positions(cfg.starts_enu_m(), cfg.offsets_enu_m())
        if len(_PLANNED) > 8:
            _PLANNED.clear()
        got = _PLANNED[key] = (qv, *tracking_reference(cfg, qv))
    return got


def tracking_min_tf(cfg: FleetConfig) -> tuple[float, int]:
    """Law tracking: the shortest t_f (s) that the velocity limits and the vehicle model
    (`vehicles.response`, and PX4's own speed and tilt limits for it) allow from the config's
    starts, leaving the feedback its share of each limit; and the agent id that sets it."""
    from agents.assemble import response, velocity_limits
    from agents.control.tracking_limits import shortest_tf

    qv, c, b = _planned(cfg)  # with the planned detours, as the agents fly it
    tf, k = shortest_tf(response(cfg), c[None, :] - qv, velocity_limits(cfg.control),
                        b_enu_m=b)
    return tf, (cfg.ids[k] if k >= 0 else -1)


def tracking_summary(cfg: FleetConfig) -> tuple[str, str | None]:
    """Law tracking, for `gcs check`: (the line naming the shortest t_f, the refusal or None),
    from one plan."""
    tf, who = tracking_min_tf(cfg)
    return (f"shortest t_f from these starts: {tf:.2f} s (agent {who}; the velocity limits "
            f"and the {cfg.vehicles.response.model} response)", tracking_refusal(cfg, (tf, who)))


def tracking_refusal(cfg: FleetConfig, min_tf: tuple[float, int] | None = None) -> str | None:
    """Why law tracking's t_f cannot be flown from these starts, or None."""
    if cfg.control.law != "tracking":
        return None
    tf, who = min_tf or tracking_min_tf(cfg)
    have = cfg.control.tracking.tf_s
    if have >= tf:
        return None
    return (f"control.tracking.tf_s: {have:g} s is shorter than the {tf:.2f} s that the "
            f"velocity limits and the vehicles' response ({cfg.vehicles.response.model}) allow "
            f"from these starts (agent {who} sets it); use tf_s ≥ {tf:.2f}")


UNSTEERED_WARN_M = 1.5  # a stalled host's vehicle unsteered further than this: say so
OFFBOARD_LOSS_S = 1.0  # PX4's COM_OF_LOSS_T: the last setpoint is flown this long
BRAKE_M_S2 = 3.0  # PX4's hold brakes at about MPC_ACC_HOR (3 m/s²)


def _unsteered_notes(cfg: FleetConfig) -> list[str]:
    """Law tracking without `runtime.freeze_safe_s`: how far a vehicle flies unsteered if its
    agent host stalls at the reference's top speed (the offboard-loss time, then braking)."""
    if cfg.runtime.freeze_safe_s > 0.0:
        return []
    from agents.control.tracking import bump, septic

    qv, c, b = _planned(cfg)
    tf = cfg.control.tracking.tf_s
    s = np.linspace(0.0, 1.0, 401)[:, None, None]
    v = ((c[None] - qv) * septic(s)[1] + b * bump(s)[1]) / tf  # the references' velocity
    top = float(np.linalg.norm(v, axis=2).max())
    far = top * OFFBOARD_LOSS_S + top * top / (2.0 * BRAKE_M_S2)
    if far < UNSTEERED_WARN_M:
        return []
    return [f"runtime.freeze_safe_s: the references reach {top:.1f} m/s; if the agent host "
            f"stalls there, its vehicles fly about {far:.1f} m unsteered (PX4's 1 s of "
            "offboard loss, then braking), and avoidance cannot act; runtime.freeze_safe_s "
            "(1.7 s at these speeds) keeps every command safe to be frozen with, at the cost "
            "of the formation at t_f (docs/tracking.md)"]
