"""Vehicle links: one interface (agents.ports.VehicleLink), two MAVLink backends."""

from __future__ import annotations


def make_link(kind: str, url: str, datum: tuple[float, float, float], system_id: int):
    """The link for a config word ("pymavlink" | "mavsdk")."""
    if kind == "pymavlink":
        from agents.links.pymavlink_link import PymavlinkLink

        return PymavlinkLink(url, datum, system_id)
    if kind == "mavsdk":
        from agents.links.mavsdk_link import MavsdkLink

        return MavsdkLink(url, datum, system_id)
    raise ValueError(f"unknown vehicle link {kind!r}: use pymavlink or mavsdk")
