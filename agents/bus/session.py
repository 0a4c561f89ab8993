"""Opening a Zenoh session with the fleet's settings: its endpoints (never Zenoh's default of
a listener on every interface), namespace, scouting, and with `bus.tls` TLS with client
certificates and access control (`agents.bus.tls`). One place for every process's session:
the agent hosts (`zenoh_config`), the ground's tools (`gcs.ground.session`), `gcs router`."""

from __future__ import annotations

import json

import zenoh

from agents.config import BusConfig


def listen_endpoints(mode: str, listen, proto: str = "tcp") -> list[str]:
    """Where a session listens: `listen`, else for a peer a free port on loopback (where the
    peers of one machine meet, as the router tells them of each other) and for a client
    nowhere. Never Zenoh's own default where none is named: a listener on every interface
    (tcp/[::]:0 for a peer) that nobody asked for (docs/security.md, "Ports")."""
    return list(listen) or ([f"{proto}/127.0.0.1:0"] if mode == "peer" else [])


def configure(c: zenoh.Config, *, mode: str, listen=(), connect=(), namespace=None,
              multicast: bool = False, tls: dict | None = None,
              acl: dict | None = None) -> zenoh.Config:
    """A session's Zenoh configuration; with `tls` (`agents.bus.tls.tls_block`), TLS with
    client certificates, its default listener a TLS one; with `acl`, access control."""
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    c.insert_json5("listen/endpoints", json.dumps(
        listen_endpoints(mode, listen, "tls" if tls else "tcp")))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if namespace:
        c.insert_json5("namespace", json.dumps(namespace))
    if tls:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    if acl:
        c.insert_json5("access_control", json.dumps(acl))
    return c


def zenoh_config(bus: BusConfig, tls: dict | None = None) -> zenoh.Config:
    """An agent host's session. With `tls` always a client of its router, listening nowhere:
    the router's access control holds it to its own keys, and a peer link between two hosts
    would go around it."""
    if tls:
        return configure(zenoh.Config(), mode="client", connect=bus.connect,
                         namespace=bus.namespace, tls=tls)
    return configure(zenoh.Config(), mode=bus.mode, listen=bus.listen, connect=bus.connect,
                     namespace=bus.namespace, multicast=bus.multicast_scouting, tls=tls)


def undeclare_all(entities) -> None:
    """Undeclare Zenoh subscribers or publishers; one already gone with its session is fine."""
    for e in entities:
        try:
            e.undeclare()
        except zenoh.ZError:
            pass
