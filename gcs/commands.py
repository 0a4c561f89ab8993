"""Fleet commands from any terminal: `gcs status | hold | land | abort | join CONFIG`, and the
amendments of a flying mission, `gcs goto | reshape | mission` (docs/missions.md)."""

from __future__ import annotations

import time
from pathlib import Path

from rich.console import Console

from agents.config import FleetConfig
from agents.keys import KeyFileError
from gcs.ground import Ground, ground_endpoints, ground_tls, session
from gcs.keyscmd import operator_signer
from gcs.view import fleet_table


def fleet_command(cfg: FleetConfig, cmd: str, connect: str | None, agents: list[int] | None,
                  console: Console, wait_s: float = 5.0, extra=None) -> int:
    """Send `cmd` (or read the status) and print what the agents answer, on stdout. A command
    goes again to the agents that have not answered (`Ground`), for at most `wait_s`."""
    out = Console(width=max(Console().width, 160))
    try:
        signer = None if cmd == "status" else operator_signer(cfg, make=False)
    except KeyFileError as exc:
        console.print(f"[red]cannot sign {cmd}: {exc}[/]")
        return 1
    endpoints = ground_endpoints(cfg, connect)
    try:
        tls = ground_tls(cfg, endpoints)
    except KeyFileError as exc:
        console.print(f"[red]bus.tls: the ground's certificate: {exc}[/]")
        return 1
    zs = session(mode="client", connect=endpoints, namespace=cfg.bus.namespace, tls=tls)
    ground = Ground(cfg.fleet.name, zs, keep_track=False, ids=agents or cfg.ids, signer=signer,
                    origin=f"gcs {cmd}")
    try:
        ids = agents or cfg.ids
        if cmd != "status":
            more = extra(ground) if callable(extra) else (extra or {})
            if more is None:
                return 1  # (said why)
            cid = ground.send(cmd, **({"agents": agents} if agents else {}), **more)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if cmd == "status" and all(s is not None for s in ground.states(ids).values()):
                break
            if cmd != "status" and {a.get("agent") for a in ground.acks_for(cid)} >= set(ids):
                break
            time.sleep(0.05)
        if cmd == "status":
            seen = [i for i, s in ground.states(ids).items() if s is not None]
            out.print(fleet_table(cfg, ground, None))
            if not seen:
                console.print(f"[red]no agent of fleet {cfg.fleet.name!r} answered on "
                              f"{endpoints}[/]" + ("" if cfg.bus.namespace else
                              " (each `gcs launch` has its own bus namespace: give its run "
                              "directory, e.g. gcs status runs/<fleet>-<time>)"))
                return 1
            return 0
        acks = ground.acks_for(cid)  # one per agent
        for a in sorted(acks, key=lambda a: a.get("agent", 0)):
            mark = "[green]ok[/]" if a.get("ok") else f"[red]refused[/] {a.get('reason')}"
            out.print(f"agent {a.get('agent')}: {cmd} {mark} (state {a.get('state')})")
        missing = sorted(set(ids) - {a.get("agent") for a in acks})
        if missing:
            console.print(f"[red]no acknowledgement from agents {missing}[/]")
            return 1
        return 0 if all(a.get("ok") for a in acks) else 1
    finally:
        ground.close()
        zs.close()


def amend_steps(cfg: FleetConfig, args) -> list[dict]:
    """The steps `gcs goto | reshape | mission` sends (the fleet file's `mission:` items), or
    ValueError."""
    if args.command == "goto":
        speed = args.speed if args.speed is not None else cfg.runtime.goto_speed_m_s
        return [{"move": {"through_enu_m": [list(args.enu)], "speed_m_s": float(speed)}}]
    if args.command == "reshape":
        tf = args.tf if args.tf is not None else cfg.control.predefined.tf_s
        return [{"reshape": {"shape": {"kind": args.formation, "spacing_m": args.spacing,
                                       "axis_enu": list(args.axis)}, "tf_s": float(tf)}}]
    import yaml

    try:
        data = yaml.safe_load(Path(args.file).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"{args.file}: {exc}") from None
    steps = data.get("mission") if isinstance(data, dict) else data
    if not isinstance(steps, list):
        raise ValueError(f"{args.file}: needs a list of steps (mission: [...])")
    return steps


def amend_command(cfg: FleetConfig, args, console: Console) -> int:
    """Send the amendment, signed as every command, to take over at the first step boundary
    `--in` seconds from now; print each agent's answer (`fleet_command`)."""
    import json

    from agents.intake import MAX_COMMAND_BYTES
    from agents.mission_amend import AmendRefused, parse_steps

    try:
        steps = amend_steps(cfg, args)
        parse_steps(steps)  # the schema here; the agents check the whole amended mission
    except (ValueError, AmendRefused) as exc:
        console.print(f"[red]{args.command}: {exc}[/]", highlight=False)
        return 2
    if args.lead_s < 1.0:
        console.print("[red]--in must be at least 1 s (every agent must have it in time)[/]")
        return 2
    if len(json.dumps(steps)) > MAX_COMMAND_BYTES - 512:
        console.print(f"[red]{args.command}: the steps are too long for one command "
                      f"({MAX_COMMAND_BYTES} bytes with its signature)[/]")
        return 2
    def fields(ground) -> dict | None:
        """The command's fields, once the bus is up: the mission it amends (every agent's
        status names the same one, or nothing is sent) and not_before, from now."""
        deadline = time.monotonic() + 3.0
        said: dict = {}
        while time.monotonic() < deadline:
            with ground.lock:
                said = {i: (ground.status.get(i) or {}).get("mission", {}).get("digest")
                        for i in cfg.ids if ground.status.get(i)}
            if len(said) == len(cfg.ids):
                break
            time.sleep(0.05)
        flying = {d for d in said.values() if d}
        if not flying:
            console.print(f"[red]{args.command}: no agent reports flying a mission[/]")
            return None
        if len(flying) > 1:
            console.print(f"[red]{args.command}: the agents fly different missions "
                          f"({', '.join(sorted(flying))}): not amended[/]")
            return None
        return {"steps": steps, "base": flying.pop(), "not_before": time.time() + args.lead_s}

    return fleet_command(cfg, "mission", args.connect, None, console, extra=fields)


def add_parsers(sub) -> None:
    """`gcs status | hold | land | abort | join` and the amendments `gcs goto | reshape |
    mission`: the fleet commands from any terminal."""
    for name, what, agents_help in (
            ("status", "print every agent's status", "only these agents"),
            ("hold", "hold the fleet", "only these agents"),
            ("land", "land the fleet", "only these agents"),
            ("abort", "abort: land now", "only these agents"),
            ("join", "take a mission's reserve (agents[i].reserve) off the ground into the "
             "flying formation", "the reserves to join")):
        cp = sub.add_parser(name, help=what)
        cp.add_argument("config", type=Path, nargs="?", help="the launch's run directory, or "
                        "a fleet file (its running launch); none: the one launch that runs")
        cp.add_argument("--connect", help="Zenoh endpoint of the fleet (default: the "
                        "launcher's, tcp/127.0.0.1:7447, or the config's bus.connect)")
        cp.add_argument("--agents", type=int, nargs="+", required=name == "join",
                        help=agents_help)
    _amend_parsers(sub)


def _amend_parsers(sub) -> None:
    """`gcs goto | reshape | mission`: a flying mission amended (docs/missions.md)."""
    def common(cp, config_optional: bool = True) -> None:
        cp.add_argument("config", type=Path, **({"nargs": "?"} if config_optional else {}),
                        help="the launch's run directory, or a fleet file (its running launch)")
        cp.add_argument("--connect", help="Zenoh endpoint of the fleet (default: the "
                        "launcher's)")
        cp.add_argument("--in", dest="lead_s", type=float, default=2.0, metavar="S",
                        help="take over at the first step boundary at least S seconds from "
                             "now (default 2)")

    cp = sub.add_parser("goto", help="move the flying formation to a point (then it holds)")
    common(cp)
    cp.add_argument("--enu", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"),
                    help="the formation's point, fleet ENU metres")
    cp.add_argument("--speed", type=float, help="the leg's peak speed, m/s (default: "
                    "runtime.goto_speed_m_s)")
    cp = sub.add_parser("reshape", help="change the flying formation's shape")
    common(cp)
    cp.add_argument("--formation", required=True, choices=["line", "ring", "grid"])
    cp.add_argument("--spacing", type=float, default=2.0, help="between slots, m (default 2)")
    cp.add_argument("--axis", type=float, nargs=3, default=[1.0, 0.0, 0.0],
                    metavar=("X", "Y", "Z"), help="a line's direction (default x)")
    cp.add_argument("--tf", type=float, help="its predefined time, s (default: "
                    "control.predefined.tf_s)")
    cp = sub.add_parser("mission", help="fly new mission steps (a YAML file: mission: [...]) "
                        "after the step in flight")
    common(cp, config_optional=False)
    cp.add_argument("file", type=Path, help="YAML: `mission:` and its steps, or the list")
