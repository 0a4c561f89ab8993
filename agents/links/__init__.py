"""Vehicle links: one interface (agents.ports.VehicleLink), two MAVLink backends."""

from __future__ import annotations


def make_link(kind: str, url: str, datum: tuple[float, float, float], system_id: int, *,
              position_hz: float = 50.0, signing_key: bytes | None = None):
    """The link for a config word ("pymavlink" | "mavsdk"); `position_hz`: the rate the
    agent reads positions at (its control rate), asked of the autopilot."""
    if kind == "pymavlink":
        from agents.links.pymavlink_link import PymavlinkLink

        return PymavlinkLink(url, datum, system_id, position_hz=position_hz,
                             signing_key=signing_key)
    if kind == "mavsdk":
        if signing_key is not None:
            raise ValueError("MAVSDK cannot sign MAVLink (vehicles.mavlink_signing)")
        from agents.links.mavsdk_link import MavsdkLink

        return MavsdkLink(url, datum, system_id, position_hz=position_hz)
    raise ValueError(f"unknown vehicle link {kind!r}: use pymavlink or mavsdk")
