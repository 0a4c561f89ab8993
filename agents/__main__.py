"""fleet-agent: the agent process of one drone, or the host of several.

    fleet-agent --config FLEET.yaml --id N [--id M ...] [--link pymavlink|mavsdk] [--url URL]

Reads its part of the fleet file, connects to each agent's vehicle (vehicles.url for its
instance) and to the neighbour bus (bus.*: one Zenoh session for the process), then runs the
agents in one loop (`agents.host`) until SIGTERM/SIGINT, when each leaves its vehicle in
runtime.on_exit. One `--id` is a companion computer's agent; several are an agent host for the
drones that share a machine (their beacons are exchanged in memory and published as one
batch). Exit: 0 after a clean stop, 1 after a fault, 2 for a bad config or id.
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
    p.add_argument("--id", type=int, required=True, action="append", dest="ids",
                   help="agent id in the fleet file (repeat for an agent host of several)")
    p.add_argument("--link", choices=["pymavlink", "mavsdk"],
                   help="vehicle link backend (default: vehicles.link)")
    p.add_argument("--url", help="vehicle URL (default: from vehicles.url for this agent; "
                   "with one --id only)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (replaces bus.listen; repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (added to bus.connect; repeatable)")
    p.add_argument("--drop-state", type=float, default=0.0, metavar="FRACTION",
                   help="fault injection: drop this share of incoming neighbour beacons")
    p.add_argument("--log-level", default="INFO",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from agents.wire import id_ranges

    who = id_ranges(args.ids)
    logging.basicConfig(level=args.log_level,
                        format=f"%(asctime)s agent {who} %(levelname)s %(message)s")
    log = logging.getLogger("fleet-agent")
    from agents.config import ConfigError, load

    try:
        cfg = load(args.config)
    except ConfigError as exc:
        print(f"fleet-agent: invalid config {exc}", file=sys.stderr)
        return 2
    unknown = [i for i in args.ids if i not in cfg.ids]
    if unknown or len(set(args.ids)) != len(args.ids):
        print(f"fleet-agent: agent(s) {unknown or args.ids} not in {args.config} or repeated "
              f"(ids {cfg.ids})", file=sys.stderr)
        return 2
    if args.url and len(args.ids) > 1:
        print("fleet-agent: --url names one vehicle; give one --id with it", file=sys.stderr)
        return 2
    if len(args.ids) > 1 and (args.link or cfg.vehicles.link) == "mavsdk":
        print("fleet-agent: the MAVSDK link needs one process per vehicle (two MAVSDK instances "
              "in one process interfere): give one --id", file=sys.stderr)
        return 2
    if not 0.0 <= args.drop_state < 1.0:
        print("fleet-agent: --drop-state must be in [0, 1)", file=sys.stderr)
        return 2
    from agents.bus.cells import scope_of
    from agents.bus.zenoh_bus import ZenohHost
    from agents.host import run_agents
    from agents.links import make_link
    from agents.runtime import AgentRuntime

    d = cfg.fleet.datum
    rng = random.Random(args.ids[0])
    drop = (lambda: rng.random() < args.drop_state) if args.drop_state > 0 else None
    stopping: list[int] = []

    def _stop(signum, _frame) -> None:
        stopping.append(signum)

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    bus = cfg.bus
    if args.listen or args.connect:
        bus = bus.model_copy(update={"listen": args.listen or bus.listen,
                                     "connect": [*bus.connect, *args.connect]})
    signer = verifier = None
    if cfg.bus.insecure:
        operator = None
        log.warning("SECURITY OFF (bus.insecure: true): this agent takes unsigned fleet "
                    "commands; anyone who reaches the bus can steer the fleet")
    else:
        from agents.keys import KeyFileError, load_public

        try:
            operator = load_public(cfg.keys_dir() / "operator.pub")
        except KeyFileError as exc:
            print(f"fleet-agent: the operator's key: {exc}", file=sys.stderr)
            return 2
        from agents.beaconseal import BeaconVerifier, HostSigner
        from agents.keys import load_agent_keys, load_agent_pubs

        try:  # its agents' private keys, every agent's public one
            signer = HostSigner(cfg.fleet.name, load_agent_keys(cfg.keys_dir(), args.ids),
                                cfg.bus.namespace)
            verifier = BeaconVerifier(cfg.fleet.name, load_agent_pubs(cfg.keys_dir(), cfg.ids),
                                      cfg.bus.namespace, cfg.control.rate_hz)
        except KeyFileError as exc:
            print(f"fleet-agent: the agents' beacon keys: {exc}", file=sys.stderr)
            return 2
    tls = None
    if cfg.bus.tls:
        from agents.bus.tls import member_name, tls_block
        from agents.keys import KeyFileError

        try:
            tls = tls_block(cfg.keys_dir(), member_name(args.ids))
        except KeyFileError as exc:
            print(f"fleet-agent: bus.tls: its certificate: {exc}", file=sys.stderr)
            return 2
    keys = {}
    if cfg.vehicles.mavlink_signing == "on" and (args.link or cfg.vehicles.link) == "mavsdk":
        print("fleet-agent: vehicles.mavlink_signing: on, but MAVSDK cannot sign MAVLink "
              "(--link pymavlink, or mavlink_signing: off)", file=sys.stderr)
        return 2
    if cfg.signs_mavlink(args.link):
        from agents.keys import KeyFileError, load_mavlink_key

        try:
            keys = {aid: load_mavlink_key(cfg.keys_dir(), aid) for aid in args.ids}
        except KeyFileError as exc:
            print(f"fleet-agent: MAVLink signing (vehicles.mavlink_signing): {exc}",
                  file=sys.stderr)
            return 2
    host = ZenohHost(cfg.fleet.name, args.ids, bus, fleet_ids=cfg.ids, inbound_drop=drop,
                     scope=scope_of(cfg, args.ids), operator=operator,
                     signer=signer, verifier=verifier, tls=tls)
    links, agents = [], []
    c = cfg.control
    log.info("controller: law %s, avoidance %s, %g Hz", c.law, c.scheme, c.rate_hz)
    try:
        for aid in args.ids:
            index = cfg.index_of(aid)
            url = args.url or cfg.vehicles.url_for(index)
            system_id = cfg.vehicles.instance_of(index) + 1
            link = make_link(args.link or cfg.vehicles.link, url,
                             (d.lat_deg, d.lon_deg, d.alt_m), system_id,
                             position_hz=cfg.control.rate_hz, signing_key=keys.get(aid))
            links.append(link)
            log.info("agent %d: vehicle %s (system %d), fleet %r", aid, url, system_id,
                     cfg.fleet.name)
            agents.append(AgentRuntime(cfg, aid, host.ports[aid], link))
        return run_agents(agents, lambda: bool(stopping), flush=host.flush)
    finally:
        for link in links:
            link.close()
        log.info("bus totals: %s", " ".join(f"{k}={v}" for k, v in vars(host.stats).items()))
        host.close()


if __name__ == "__main__":
    sys.exit(main())
