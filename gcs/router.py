"""`gcs router`: a Zenoh router for a fleet that spans machines (docs/deploy.md).

    gcs router [--listen ENDPOINT ...] [--connect ENDPOINT ...] [--config FLEET.yaml
               [--name NAME] [--host IDS ...] [--router NAME=IDS ...]] [--duration S]

A Zenoh session in router mode, in its own process: agents (`bus.mode: client`) and the
ground connect to the router of their machine or their link, and routers connect to each
other, so a beacon crosses the network once per subscribing router rather than once per
subscribing agent. Zenoh does the routing; this only opens the session with the fleet's
settings (no multicast scouting: the endpoints are given) and keeps it open until SIGTERM or
SIGINT. It prints `ROUTER_READY <endpoints>` once it listens.

With `--config` of a fleet whose `bus.tls` is true: TLS with client certificates from the
fleet's CA and the fleet's access control (`agents.bus.tls.access_control`). On the ground
station (no `--name`) it presents the ground's certificate; on an agent machine, `--name
NAME` its own (`tls-router-NAME`, `gcs keys init --router NAME`). Only the ground may put
anything; an agent host only its own agents' keys; an agent machine's router, joined to this
one and named by `--router NAME=1,2,3`, only what the agents behind it may. `--host 1,2,3`
names the agents of one agent host that runs several (its certificate `tls-host-1-3`,
`gcs keys init --host 1,2,3`); every other agent is taken to run alone (`tls-agent-<id>`,
one per companion computer).
"""

from __future__ import annotations

import signal
import threading
from pathlib import Path

DEFAULT_LISTEN = "tcp/127.0.0.1:7448"


def router_config(listen: list[str], connect: list[str], tls: dict | None = None,
                  acl: dict | None = None):
    import zenoh

    from agents.bus.session import configure

    return configure(zenoh.Config(), mode="router", listen=listen, connect=connect, tls=tls,
                     acl=acl)


def add_parser(sub) -> None:
    p = sub.add_parser("router", help="run a Zenoh router for a fleet across machines "
                       "(docs/deploy.md)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"where agents and other routers reach it (default {DEFAULT_LISTEN}; "
                   "repeatable; tcp/0.0.0.0:PORT for every interface)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to join (repeatable)")
    p.add_argument("--config", type=Path, metavar="FLEET",
                   help="the fleet file: with its bus.tls, TLS and the fleet's access control")
    p.add_argument("--name", help="with --config: this agent machine's router name (its "
                   "certificate tls-router-NAME); none on the ground station (tls-ground)")
    from agents.bus.tls import add_host_option

    add_host_option(p, "with --config, the rules for it")
    p.add_argument("--router", action="append", default=[], metavar="NAME=IDS",
                   help="with --config: an agent machine's router that joins this one and "
                   "the agents behind it, e.g. a=1,2,3 (repeatable)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")


def _secured(args) -> tuple[dict | None, dict | None, str | None]:
    """(tls block, access control, problem) of `--config`'s fleet: (None, None, None) for a
    plain router."""
    if args.config is None:
        return None, None, ("--name, --host and --router need --config"
                            if args.host or args.router or args.name else None)
    from agents.bus.tls import (
        GROUND,
        access_control,
        hosts_of,
        parse_hosts,
        parse_routers,
        router_name,
        tls_block,
    )
    from agents.config import ConfigError, load
    from agents.keys import KeyFileError

    try:
        cfg = load(args.config)
    except ConfigError as exc:
        return None, None, f"invalid config {exc}"
    if not cfg.bus.tls:
        return None, None, ("--name, --host, --router: the fleet's bus is not TLS "
                            "(bus.tls: true)" if args.host or args.router or args.name else None)
    endpoints = [*(args.listen or []), *args.connect]
    if not args.listen or not all(e.startswith("tls/") for e in endpoints):
        return None, None, "bus.tls: every --listen and --connect is tls/HOST:PORT"
    try:
        groups = parse_hosts(args.host, cfg.ids)
        routers = parse_routers(args.router, cfg.ids)
        me = router_name(args.name) if args.name else GROUND
        return (tls_block(cfg.keys_dir(), me),
                access_control(cfg.fleet.name, cfg.bus.namespace, hosts_of(groups), routers),
                None)
    except (ValueError, KeyFileError) as exc:
        return None, None, str(exc)


def router_command(args, console) -> int:
    import zenoh

    tls, acl, problem = _secured(args)
    if problem:
        console.print(f"[bold red]router not started[/]: {problem}", highlight=False)
        return 2
    listen = args.listen or [DEFAULT_LISTEN]
    try:
        session = zenoh.open(router_config(listen, args.connect, tls, acl))
    except zenoh.ZError as exc:
        console.print(f"[bold red]router not started[/]: {exc}", highlight=False)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    console.print(f"Zenoh router listening on {', '.join(listen)}"
                  + (f", joined to {', '.join(args.connect)}" if args.connect else "")
                  + (" (mTLS, the fleet's access control)" if tls else ""), highlight=False)
    print("ROUTER_READY " + " ".join(listen), flush=True)
    import time

    end = None if args.duration is None else time.monotonic() + args.duration
    try:
        # waited in slices: a signal may be delivered to one of Zenoh's own threads, and an
        # untimed wait would then never see it (a router once ignored SIGTERM that way)
        while not stop.wait(0.25):
            if end is not None and time.monotonic() >= end:
                break
    finally:
        session.close()
    return 0
