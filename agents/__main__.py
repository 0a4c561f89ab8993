"""fleet-agent: one drone's agent process.

    fleet-agent --config FLEET.yaml --id N [--link pymavlink|mavsdk] [--url URL]

Reads its part of the fleet file, connects to its vehicle (vehicles.url for its instance) and
to the neighbour bus (bus.*), then runs until SIGTERM/SIGINT, when it leaves the vehicle in
runtime.on_exit. Exit: 0 after a clean stop, 1 after a fault, 2 for a bad config or id.
"""

from __future__ import annotations

import argparse
import logging
import random
import signal
import sys


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet-agent", description="One drone's agent process.")
    p.add_argument("--config", required=True)
    p.add_argument("--id", type=int, required=True, help="agent id in the fleet file")
    p.add_argument("--link", choices=["pymavlink", "mavsdk"],
                   help="vehicle link backend (default: vehicles.link)")
    p.add_argument("--url", help="vehicle URL (default: from vehicles.url for this agent)")
    p.add_argument("--drop-state", type=float, default=0.0, metavar="FRACTION",
                   help="fault injection: drop this share of incoming neighbour beacons")
    p.add_argument("--log-level", default="INFO",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=args.log_level,
                        format=f"%(asctime)s agent {args.id} %(levelname)s %(message)s")
    log = logging.getLogger("fleet-agent")
    from agents.config import ConfigError, load

    try:
        cfg = load(args.config)
    except ConfigError as exc:
        print(f"fleet-agent: invalid config {exc}", file=sys.stderr)
        return 2
    if args.id not in cfg.ids:
        print(f"fleet-agent: agent {args.id} is not in {args.config} (ids {cfg.ids})",
              file=sys.stderr)
        return 2
    if not 0.0 <= args.drop_state < 1.0:
        print("fleet-agent: --drop-state must be in [0, 1)", file=sys.stderr)
        return 2
    from agents.bus.zenoh_bus import ZenohBus
    from agents.links import make_link
    from agents.runtime import AgentRuntime

    index = cfg.index_of(args.id)
    url = args.url or cfg.vehicles.url_for(index)
    d = cfg.fleet.datum
    system_id = cfg.vehicles.instance_of(index) + 1
    rng = random.Random(args.id)
    drop = (lambda: rng.random() < args.drop_state) if args.drop_state > 0 else None
    link = make_link(args.link or cfg.vehicles.link, url, (d.lat_deg, d.lon_deg, d.alt_m),
                     system_id)
    bus = ZenohBus(cfg.fleet.name, args.id, cfg.bus, inbound_drop=drop)
    stopping: list[int] = []

    def _stop(signum, _frame) -> None:
        stopping.append(signum)

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    log.info("agent %d: vehicle %s (system %d), fleet %r", args.id, url, system_id,
             cfg.fleet.name)
    rt = AgentRuntime(cfg, args.id, bus, link)
    try:
        return rt.run(lambda: bool(stopping))
    finally:
        link.close()
        bus.close()


if __name__ == "__main__":
    sys.exit(main())
