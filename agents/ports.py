"""The seams of the live agent: a neighbour bus and a vehicle link, as small Protocols.

Implementations: `agents.bus.port.AgentPort` (one agent of a `ZenohHost`; the tests use
in-memory stand-ins); `agents.links.pymavlink_link.PymavlinkLink` and
`agents.links.mavsdk_link.MavsdkLink`. A plain dict maps a config word to each.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from agents.intake import FleetCommand, Refusal
from agents.wire import StateBeacon


@dataclass
class BusStats:
    received: int = 0
    dropped_garbled: int = 0  # not a beacon, bad checksum, wrong version, non-finite
    dropped_impersonating: int = 0  # the id in the payload is not the id in the key
    dropped_injected: int = 0  # dropped by a fault injector at this seam
    dropped_unknown: int = 0  # an agent id that is not in the fleet
    dropped_clock: int = 0  # stamped further in the future than the bus allows
    # beacon payloads not taken for their seal (agents.beaconseal), by cause: unsigned,
    # unknown session, not endorsed, bad signature, replayed; and endorsements not taken
    beacons_refused_by: dict[str, int] = field(default_factory=dict)
    endorsements_refused_by: dict[str, int] = field(default_factory=dict)
    cell_subscriptions: int = 0  # cells subscribed to, ever
    commands: int = 0
    commands_rejected: int = 0  # refused: malformed, unsigned, forged, stale (agents.intake)
    commands_refused_by: dict[str, int] = field(default_factory=dict)  # the same, by cause
    commands_dropped: int = 0  # more pending than an agent takes: dropped
    published: int = 0  # publisher wake-ups that put something on the bus
    outbox_dropped: int = 0  # outgoing JSON dropped (outbox full, or the session closing)


class NeighbourBus(Protocol):
    stats: BusStats

    def publish_state(self, beacon: StateBeacon) -> None: ...
    def publish_status(self, status: dict[str, Any]) -> None: ...
    def publish_ack(self, ack: dict[str, Any]) -> None: ...
    def latest(self) -> Mapping[int, tuple[StateBeacon, float]]:
        """agent id → (its newest beacon, the time.monotonic() at which it was sampled, from
        its stamp: its age is `time.monotonic()` minus that). Read-only: it may be shared by
        every agent of a host."""
        ...
    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`latest()` as arrays (`snapshot_of`)."""
        ...
    def take_commands(self, limit: int) -> list[FleetCommand | Refusal]:
        """The oldest `limit` fleet commands waiting, checked (`agents.intake`)."""
        ...
    def publish_anchor(self, msg: dict[str, Any]) -> None:
        """Our table of anchors (`agents.anchor`), to the neighbours."""
        ...
    def anchors(self) -> dict[int, Any]:
        """agent id → the newest anchor table it published (parsed JSON, unchecked)."""
        ...
    def close(self) -> None: ...


def snapshot_of(latest: dict[int, tuple[StateBeacon, float]]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every agent's newest beacon as read-only arrays, by id: ids (K,), positions (K,3),
    velocities (K,3), the monotonic times they were sampled (K,)."""
    items = sorted(latest.items())
    ids = np.array([a for a, _ in items], np.int64)
    pos = np.array([b.pos_enu_m for _, (b, _) in items], float).reshape(-1, 3)
    vel = np.array([b.vel_enu_m_s for _, (b, _) in items], float).reshape(-1, 3)
    sampled = np.array([rx for _, (_, rx) in items], float)
    for a in (ids, pos, vel, sampled):
        a.flags.writeable = False
    return ids, pos, vel, sampled


@dataclass
class Telemetry:
    """The vehicle as the link last heard it, in the fleet frame."""

    connected: bool = False
    last_rx_s: float = -1.0  # time.monotonic() of the newest message
    last_position_s: float = -1.0
    position_boot_ms: int = -1  # the vehicle's own stamp of that position (-1: not known)
    system_id: int = 0
    armed: bool = False
    mode: str = ""  # "OFFBOARD", "AUTO.LOITER", ...
    custom_mode: int = 0
    landed_state: int = 0  # MAV_LANDED_STATE
    armable: bool = False
    home_set: bool = False
    pos_enu_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    vel_enu_m_s: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    texts: list[str] = field(default_factory=list)


class VehicleLink(Protocol):
    """Non-blocking: `poll` processes what arrived; commands return at once, their results
    show in `results` and in telemetry."""

    telemetry: Telemetry
    results: dict[str, int]  # command name → last MAV_RESULT

    def poll(self) -> Telemetry: ...
    def arm(self) -> None: ...
    def disarm(self) -> None: ...
    def takeoff(self, altitude_m: float | None = None) -> None: ...
    def send_velocity_enu(self, vel_enu_m_s: np.ndarray) -> None: ...
    def start_offboard(self) -> None: ...
    def hold(self) -> None: ...
    def land(self) -> None: ...
    def close(self) -> None: ...
