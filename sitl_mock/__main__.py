"""sitl-mock: PX4-like MAVLink SITL vehicles, many in one process.

    sitl-mock --count 3                       # instances 0..2 on a grid about the home
    sitl-mock --config configs/paper_predefined.yaml   # one vehicle per agent, at its start
    python -m sitl_mock --count 1 --home 47.397742,8.545594,488 --log-level DEBUG
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

import numpy as np

from sitl_mock.dynamics import make_dynamics
from sitl_mock.server import MockServer, Ports

log = logging.getLogger("sitl_mock")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl-mock", description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, help="number of vehicles (default: 1, or one per agent "
                   "of --config)")
    p.add_argument("--first-instance", type=int, help="instance of the first vehicle (system "
                   "id = instance + 1; default: the config's vehicles.first_instance, else 0). "
                   "With --config, the vehicles are that instance's agent and the ones after "
                   "it: a host of part of the fleet")
    p.add_argument("--config", help="fleet config: spawn each agent's vehicle below its start "
                   "position, about the config's datum")
    p.add_argument("--home", help="lat,lon,alt of the fleet frame's origin (default: the "
                   "config's datum, else PX4's default home)")
    p.add_argument("--grid-spacing", type=float, default=2.0, help="metres between vehicles "
                   "on the default spawn grid")
    p.add_argument("--dynamics", default="px4", choices=["px4", "first-order", "ideal"])
    p.add_argument("--airframe", action="append", default=[], metavar="NAME=VALUE",
                   help="a parameter of the dynamics model other than its default, e.g. "
                   "tau_accel_s=0.4 (px4: tau_accel_s, drag_1_s, tau_z_s, dead_time_z_s, ...; "
                   "first-order: tau_s)")
    p.add_argument("--boot-time", type=float, default=4.0,
                   help="seconds until preflight checks pass (PX4 SIH: 4–7)")
    p.add_argument("--onboard-port", type=int, default=14580)
    p.add_argument("--onboard-target", type=int, default=14540)
    p.add_argument("--one-port-per-vehicle", action="store_true",
                   help="every vehicle's onboard link to onboard-target + instance (PX4 SITL "
                   "sends instances from 9 on to onboard-target + 9); the default with a "
                   "--config whose vehicles.backend is mock, as its agents expect")
    p.add_argument("--gcs-port", type=int, default=18570)
    p.add_argument("--gcs-target", type=int, default=14550)
    p.add_argument("--bind", default="127.0.0.1", help="address the vehicles' sockets bind")
    p.add_argument("--target-host", default="127.0.0.1", help="where vehicles send first")
    p.add_argument("--signing-key", action="append", default=[], metavar="INSTANCE:HEX",
                   help="MAVLink 2 signing key (32 bytes, hex) for one instance; repeatable")
    p.add_argument("--keys-dir", type=Path, metavar="DIR",
                   help="with --config: each vehicle signs with, and demands, the MAVLink 2 "
                   "key of its agent in DIR (vehicle-<agent id>.mavlink, `gcs keys init`): "
                   "the keys stay off the command line")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="override a PX4 parameter on every vehicle; repeatable")
    p.add_argument("--noise-seed", type=int, metavar="SEED",
                   help="PX4 SIH-like position/velocity estimate errors, seeded (default: off)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--log-level", default="INFO",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(message)s")
    datum = (47.397742, 8.545594, 488.0)
    spawns = None
    own_ports = args.one_port_per_vehicle
    if args.config:
        from agents.config import ConfigError, load

        try:
            cfg = load(args.config)
        except ConfigError as exc:
            print(f"sitl-mock: invalid config {exc}", file=sys.stderr)
            return 2
        d = cfg.fleet.datum
        datum = (d.lat_deg, d.lon_deg, d.alt_m)
        spawns = cfg.starts_enu_m()
        if args.first_instance is None:
            args.first_instance = cfg.vehicles.first_instance
        skip = args.first_instance - cfg.vehicles.first_instance  # the agent of the first
        if not 0 <= skip < len(spawns):
            print(f"sitl-mock: --first-instance {args.first_instance}: the fleet's vehicles "
                  f"are instances {cfg.vehicles.first_instance}.."
                  f"{cfg.vehicles.first_instance + len(spawns) - 1}", file=sys.stderr)
            return 2
        spawns = spawns[skip:]
        if args.count is not None and args.count > len(spawns):
            print(f"sitl-mock: --count {args.count} from instance {args.first_instance}: the "
                  f"fleet has {len(spawns)} vehicle(s) from there", file=sys.stderr)
            return 2
        from gcs.starts import touching_columns

        pairs = touching_columns(cfg)
        if pairs:  # `gcs launch` refuses these starts; standing alone, the mock says so
            print(f"sitl-mock: warning: agents {pairs}: starts closer across than their "
                  "bodies: their vehicles stand in contact below them", file=sys.stderr)
        own_ports = own_ports or cfg.vehicles.backend == "mock"  # VehiclesConfig.agent_port
    if args.home:
        try:
            lat, lon, alt = (float(x) for x in args.home.split(","))
        except ValueError:
            print("sitl-mock: --home must be lat,lon,alt", file=sys.stderr)
            return 2
        datum = (lat, lon, alt)
    if args.first_instance is None:
        args.first_instance = 0
    n = args.count or (len(spawns) if spawns is not None else 1)
    if spawns is None or len(spawns) < n:
        side = int(np.ceil(np.sqrt(n)))
        grid = np.array([[args.grid_spacing * (k % side), args.grid_spacing * (k // side), 0.0]
                         for k in range(n)])
        spawns = grid if spawns is None else np.vstack([spawns, grid[len(spawns):]])
    spawns = np.array(spawns[:n], float)
    keys: dict[int, bytes] = {}
    for item in args.signing_key:
        try:
            inst, hexkey = item.split(":", 1)
            key = bytes.fromhex(hexkey)
            if len(key) != 32:
                raise ValueError
            keys[int(inst)] = key
        except ValueError:
            print(f"sitl-mock: --signing-key {item!r}: want INSTANCE:64-hex-digits",
                  file=sys.stderr)
            return 2
    if args.keys_dir is not None:
        if not args.config:
            print("sitl-mock: --keys-dir needs --config (which agent flies which instance)",
                  file=sys.stderr)
            return 2
        from agents.keys import KeyFileError, load_mavlink_key

        try:
            for k, aid in enumerate(cfg.ids):
                keys[cfg.vehicles.instance_of(k)] = load_mavlink_key(args.keys_dir, aid)
        except KeyFileError as exc:
            print(f"sitl-mock: --keys-dir: {exc}", file=sys.stderr)
            return 2
    params = {}
    for item in args.param:
        name, _, value = item.partition("=")
        try:
            params[name.strip().upper()] = float(value)
        except ValueError:
            print(f"sitl-mock: --param {item!r}: want NAME=NUMBER", file=sys.stderr)
            return 2
    airframe = {}
    for item in args.airframe:
        name, _, value = item.partition("=")
        try:
            airframe[name.strip()] = float(value)
        except ValueError:
            print(f"sitl-mock: --airframe {item!r}: want NAME=NUMBER", file=sys.stderr)
            return 2
    try:
        make_dynamics(args.dynamics, **airframe)
    except (TypeError, ValueError) as exc:
        print(f"sitl-mock: --airframe: {exc}", file=sys.stderr)
        return 2
    ports = Ports(args.onboard_port, args.onboard_target, args.gcs_port, args.gcs_target,
                  args.bind, args.target_host,
                  target_cap=None if own_ports else 9)
    try:
        server = MockServer(spawns, datum, first_instance=args.first_instance, ports=ports,
                            dynamics=args.dynamics, boot_time_s=args.boot_time,
                            signing_keys=keys, params=params, noise_seed=args.noise_seed,
                            airframe=airframe)
    except OSError as exc:
        print(f"sitl-mock: cannot open the vehicles' ports: {exc}", file=sys.stderr)
        return 1
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    signal.signal(signal.SIGINT, lambda *_: stopping.append(1))
    first, last = args.first_instance, args.first_instance + n - 1
    log.info("serving %d vehicle(s), instances %d..%d (system ids %d..%d); onboard link "
             "%d+i -> %d+i, GCS link %d+i -> %d", n, first, last, first + 1, last + 1,
             ports.onboard_port, ports.onboard_target, ports.gcs_port, ports.gcs_target)
    try:
        server.run(args.duration, stop=lambda: bool(stopping))
    finally:
        _log_link_totals(server)
        server.close()
    return 0


def _log_link_totals(server) -> None:
    """What each kind of link took in, and the vehicles that refused or could not parse
    any of it (unsigned or wrongly signed where they sign: `rx_rejected`)."""
    for kind in ("onboard", "gcs"):
        links = [(v.ap.system_id, lk) for v in server.vehicles for lk in v.links
                 if lk.name == kind]
        total = {k: sum(getattr(lk.stats, k) for _, lk in links)
                 for k in ("rx_datagrams", "rx_messages", "rx_bad", "rx_rejected")}
        worst = sorted(((lk.stats.rx_rejected, sysid) for sysid, lk in links
                        if lk.stats.rx_rejected), reverse=True)[:5]
        log.info("%s links: %s%s", kind, ", ".join(f"{k} {x}" for k, x in total.items()),
                 f"; most refused: {', '.join(f'system {s} {r}' for r, s in worst)}"
                 if worst else "")


if __name__ == "__main__":
    sys.exit(main())
