"""`gcs router`: a Zenoh router for a fleet that spans machines (docs/deploy.md).

    gcs router [--listen ENDPOINT ...] [--connect ENDPOINT ...] [--duration S]

A Zenoh session in router mode, in its own process: agents (`bus.mode: client`) and the
ground connect to the router of their machine or their link, and routers connect to each
other, so a beacon crosses the network once per subscribing router rather than once per
subscribing agent. Zenoh does the routing; this only opens the session with the fleet's
settings (no multicast scouting: the endpoints are given) and keeps it open until SIGTERM or
SIGINT. It prints `ROUTER_READY <endpoints>` once it listens.
"""

from __future__ import annotations

import signal
import threading

DEFAULT_LISTEN = "tcp/127.0.0.1:7448"


def router_config(listen: list[str], connect: list[str]):
    import zenoh

    from agents.bus.session import configure

    return configure(zenoh.Config(), mode="router", listen=listen, connect=connect)


def add_parser(sub) -> None:
    p = sub.add_parser("router", help="run a Zenoh router for a fleet across machines "
                       "(docs/deploy.md)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"where agents and other routers reach it (default {DEFAULT_LISTEN}; "
                   "repeatable; tcp/0.0.0.0:PORT for every interface)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to join (repeatable)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")


def router_command(args, console) -> int:
    import zenoh

    listen = args.listen or [DEFAULT_LISTEN]
    try:
        session = zenoh.open(router_config(listen, args.connect))
    except zenoh.ZError as exc:
        console.print(f"[bold red]router not started[/]: {exc}", highlight=False)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    console.print(f"Zenoh router listening on {', '.join(listen)}"
                  + (f", joined to {', '.join(args.connect)}" if args.connect else ""),
                  highlight=False)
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
