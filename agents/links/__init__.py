"""Vehicle links: one interface (agents.ports.VehicleLink), two MAVLink backends."""

from __future__ import annotations


def make_link(kind: str, url: str, datum: tuple[float, float, float], system_id: int, *,
              position_hz: float = 50.0):
    """The link for a config word ("pymavlink" | "mavsdk"); `position_hz`: the rate the
    agent reads positions at (its control rate), asked of the autopilot."""
    if kind == "pymavlink":
        from agents.links.pymavlink_link import PymavlinkLink

        return PymavlinkLink(url, datum, system_id, position_hz=position_hz)
    if kind == "mavsdk":
        from agents.links.mavsdk_link import MavsdkLink

        return MavsdkLink(url, datum, system_id, position_hz=position_hz)
    raise ValueError(f"unknown vehicle link {kind!r}: use pymavlink or mavsdk")
