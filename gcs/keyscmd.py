"""The fleet's keys from the ground's side: `gcs keys init CONFIG`, and the operator's signing
key for `gcs launch` and the commands from a terminal (`agents.keys` has the layout)."""

from __future__ import annotations

import logging
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from rich.console import Console

from agents.beaconseal import BeaconVerifier
from agents.bus.tls import (
    GROUND,
    add_host_option,
    init_tls,
    member_name,
    parse_hosts,
    router_name,
)
from agents.config import ConfigError, FleetConfig, load
from agents.keys import (
    KeyFileError,
    init_keys,
    load_agent_pubs,
    load_mavlink_key,
    load_private,
)

log = logging.getLogger(__name__)
INSECURE_WARNING = ("SECURITY OFF (bus.insecure: true): fleet commands go unsigned, and anyone "
                    "who reaches the bus can steer the fleet")


def add_parser(sub) -> None:
    k = sub.add_parser("keys", help="the fleet's keys (operator, MAVLink signing)")
    ks = k.add_subparsers(dest="keys_command", required=True)
    i = ks.add_parser("init", help="make the fleet's keys where missing (none is replaced)")
    i.add_argument("config", type=Path, help="the fleet file")
    i.add_argument("--dir", type=Path, help="the key directory (default: the fleet file's "
                   "security.keys_dir, else $FLEETGCS_KEYS/<fleet>, else "
                   "~/.local/share/fleetgcs/keys/<fleet>)")
    add_host_option(i, "also the TLS certificate of an agent host")
    i.add_argument("--router", action="append", default=[], metavar="NAME",
                   help="also the TLS certificate of an agent machine's `gcs router --name "
                   "NAME` (repeatable)")


def keys_command(args, console: Console) -> int:
    try:
        cfg = load(args.config)
    except ConfigError as exc:
        console.print(f"[bold red]invalid config[/] {exc}", highlight=False)
        return 2
    return keys_init(cfg, args.dir, console, args.host, args.router)


def keys_init(cfg: FleetConfig, directory: Path | None, console: Console,
              hosts: list[str] = (), routers: list[str] = ()) -> int:
    d = (directory.expanduser().resolve() if directory else None) or cfg.keys_dir()
    try:
        groups = [member_name(g) for g in parse_hosts(hosts, cfg.ids) if len(g) > 1] + \
            [router_name(r) for r in routers]
    except ValueError as exc:
        console.print(f"[red]keys: {exc}[/]")
        return 2
    try:
        made = init_keys(d, cfg.ids, cfg.ids)
        if cfg.bus.launch_tls() or groups:
            made += init_tls(d, [*tls_names(cfg), *groups])
    except (KeyFileError, OSError) as exc:
        console.print(f"[red]keys: {exc}[/]")
        return 1
    if made:
        console.print(f"made in {d}: " + ", ".join(p.name for p in made))
    else:
        console.print(f"{d} holds every key of fleet {cfg.fleet.name!r} already (none replaced)")
    if d != cfg.keys_dir():
        console.print(f"name it in the fleet file: security: {{keys_dir: {d}}}")
    return 0


def tls_names(cfg: FleetConfig) -> list[str]:
    """The bus members a fleet file implies: the ground and an agent host per agent (hosts of
    several agents are made by `gcs launch` as it splits them, or by `gcs keys init --host`;
    agent machines' routers by `gcs keys init --router`)."""
    return [GROUND, *(member_name([a]) for a in cfg.ids)]


def operator_signer(cfg: FleetConfig, data: dict | None = None, *, make: bool = True,
                    link: str | None = None) -> Ed25519PrivateKey | None:
    """The operator's key; None with security off. With `make`, the fleet's keys are made
    first where missing (also with security off where the vehicles sign MAVLink: `link`, the
    link in use), and, in `data` (a run's config), their directory is named absolutely for
    its agents. Raises KeyFileError."""
    keys = cfg.keys_dir()
    if make and (not cfg.bus.insecure or cfg.signs_mavlink(link)):
        try:  # vehicle keys only for the mock's vehicles: a PX4 has to be given its key
            # (docs/security.md), so a key made here would only lock the agent out of it
            made = init_keys(keys, cfg.ids if cfg.vehicles.backend == "mock" else [], cfg.ids)
            if cfg.bus.launch_tls():
                made += init_tls(keys, tls_names(cfg))
        except OSError as exc:
            raise KeyFileError(f"{keys}: {exc.strerror}") from None
        if made:
            log.info("keys of fleet %r made in %s: %s", cfg.fleet.name, keys,
                     ", ".join(p.name for p in made[:4]) + (" ..." if len(made) > 4 else ""))
        if data is not None:
            data["security"] = {**data.get("security", {}), "keys_dir": str(keys)}
    if cfg.bus.insecure:
        log.warning(INSECURE_WARNING)
        return None
    return load_private(keys / "operator.key")


def vehicle_keys(cfg: FleetConfig, link: str | None = None) -> dict[int, bytes]:
    """System id → MAVLink signing key, where the vehicles sign (else empty)."""
    if not cfg.signs_mavlink(link):
        return {}
    return {cfg.vehicles.instance_of(k) + 1: load_mavlink_key(cfg.keys_dir(), aid)
            for k, aid in enumerate(cfg.ids)}


def beacon_verifier(cfg: FleetConfig, namespace: str | None = None) -> BeaconVerifier | None:
    """What checks the agents' beacon seals at the ground (`agents.beaconseal`) in the run
    whose bus namespace is `namespace` (else the fleet file's): every agent's public key; None
    with security off. Raises KeyFileError."""
    if cfg.bus.insecure:
        return None
    return BeaconVerifier(cfg.fleet.name, load_agent_pubs(cfg.keys_dir(), cfg.ids),
                          namespace or cfg.bus.namespace, cfg.control.rate_hz)
