"""The `gcs` command: thin argument parsing over importable functions.

    gcs sim CONFIG --out DIR [--dynamics ideal|first-order|px4] [--duration S] [--lose ID@T]
                             [--random-start SEED] [--noise-seed SEED]
                             [--monte-carlo N --seed S --jobs J [--noise [--keep-start]]]
    gcs check CONFIG
    gcs router [--listen ENDPOINT ...] [--connect ENDPOINT ...] [--config FLEET [--name NAME]
               [--host IDS ...] [--router NAME=IDS ...]]
    gcs new-fleet --count N [--formation ring|grid|sphere|file] [--graph ring|knn:K|delaunay]
                  --out FILE
    gcs launch CONFIG [--headless] [--out DIR] [--duration S] [--no-land] [--remote-agents]
    gcs status | hold | land | abort [RUN_DIR | CONFIG] [--connect ENDPOINT] [--agents ID ...]
    gcs join [RUN_DIR | CONFIG] --agents ID ...
    gcs goto [RUN_DIR | CONFIG] --enu X Y Z [--speed S] [--in S]
    gcs reshape [RUN_DIR | CONFIG] --formation line|ring|grid [--spacing M] [--tf S] [--in S]
    gcs mission RUN_DIR|CONFIG FILE [--in S]

Exit codes: 0 done, 1 a run that could not complete, 2 bad usage or an invalid config,
130 interrupted (the fleet was landed first).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from rich.console import Console
from rich.logging import RichHandler

from agents.checks import feasibility_report
from agents.config import ConfigError, FleetConfig, load

log = logging.getLogger("gcs")
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gcs", description="Ground control for drone fleets.")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="run a fleet config in the offline simulator")
    s.add_argument("config", type=Path)
    s.add_argument("--out", type=Path, required=True,
                   help="directory for metrics, trajectory, PNGs")
    s.add_argument("--dynamics", choices=["ideal", "first-order", "px4"],
                   help="vehicle model (default: simulation.dynamics of the config)")
    s.add_argument("--duration", type=float, help="seconds to simulate (default: the config's)")
    s.add_argument("--random-start", type=int, metavar="SEED",
                   help="start from a random draw in simulation.start_box "
                   "(replays a Monte-Carlo run)")
    s.add_argument("--noise-seed", type=int, metavar="SEED",
                   help="fly with the mock's PX4 SIH-like estimate noise of this seed")
    s.add_argument("--monte-carlo", type=int, metavar="N", help="N random starts")
    s.add_argument("--noise", action="store_true",
                   help="Monte-Carlo runs with estimate noise, each seeded by its run seed")
    s.add_argument("--keep-start", action="store_true",
                   help="Monte-Carlo runs from the config's starts (with --noise: only the "
                   "noise varies)")
    s.add_argument("--seed", type=int, help="first seed of the Monte-Carlo runs "
                   "(default: simulation.seed)")
    s.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel processes")
    s.add_argument("--no-figures", action="store_true", help="skip the PNGs")
    s.add_argument("--late", metavar="P:S", help="stress: each control period starts late "
                   "with probability P, by S seconds (the last command held)")
    s.add_argument("--delay", metavar="DIST", help="stress: neighbour data this old, drawn per "
                   "pair and period: fixed:X, uniform:A:B or exp:MEAN (seconds)")
    s.add_argument("--jitter", type=float, metavar="F", help="stress: each control period "
                   "lasts up to F times its nominal length (drawn uniformly per period), as a "
                   "loop on a busy machine runs")
    s.add_argument("--no-degrade", action="store_true", help="stress: the seed's fixed gains "
                   "(no slowing of the formation as data age and lateness grow)")
    s.add_argument("--stress-seed", type=int, default=0, help="seed of the stress draws")
    s.add_argument("--lose", action="append", metavar="ID@T", help="a mission with "
                   "on_agent_loss: continue: agent ID lost T s after t0 (its controller stops, "
                   "its vehicle holds 1 s and is landed; the others fly on); repeatable")
    s.add_argument("--avoidance", choices=["seed", "one_sided", "barrier", "both"],
                   help="avoidance scheme (default: control.avoidance of the config): the "
                   "seed's, or every barrier at once (docs/barrier.md); both: a Monte-Carlo "
                   "study of seed and barrier side by side, on the same starts and seeds")
    s.add_argument("--clear-slots", choices=["on", "off"], help="law predefined: move the "
                   "formation's consensus point off obstacles that block a slot, and pin it "
                   "where obstacles are near the paths (control.clear_slots; default: the "
                   "config's, and off for the seed's scheme in --avoidance both)")

    rp = sub.add_parser("report", help="the figures of a run (gcs launch or gcs sim) from its "
                        "directory")
    rp.add_argument("run_dir", type=Path, help="the run directory (DIR/trajectory.npz)")
    rp.add_argument("--config", type=Path, help="its fleet file (default: DIR/config.yaml)")
    rp.add_argument("--out", type=Path, help="write the PNGs here (default: DIR)")

    c = sub.add_parser("check", help="validate a config and report what will not work")
    c.add_argument("config", type=Path)
    c.add_argument("--random-start", type=int, metavar="S",
                   help="check random start S (what `gcs launch --random-start S` would fly)")

    la = sub.add_parser("launch", help="fly a fleet from its config: vehicles, agents, mission")
    la.add_argument("config", type=Path)
    la.add_argument("--out", type=Path, default=None,
                    help="run directory (default: runs/<fleet>-<time>)")
    la.add_argument("--headless", action="store_true", help="no live terminal view")
    la.add_argument("--duration", type=float, help="at most this many formation seconds, "
                    "then land (default: 2 t_f + 10 s, else 50 s, and failed if not converged); "
                    "either way the fleet lands once the formation has converged and held")
    la.add_argument("--no-land", action="store_true", help="leave the fleet hovering at the end")
    la.add_argument("--no-figures", action="store_true", help="skip the PNGs drawn once the "
                    "fleet is down (`gcs report DIR` draws them later)")
    la.add_argument("--link", choices=["pymavlink", "mavsdk"],
                    help="the agents' vehicle link (default: the config's vehicles.link)")
    la.add_argument("--agent-processes", type=int, default=1, metavar="K",
                    help="agent hosts to run the agents in (default 1: one process for the "
                    "fleet, the cheapest; the fleet's size: one process per drone)")
    la.add_argument("--random-start", type=int, metavar="S",
                    help="fly random start S of simulation.start_box (and its random graph, "
                    "if the config draws them): the start `gcs sim CONFIG --random-start S` flies")
    la.add_argument("--remote-agents", action="store_true", help="the agents and vehicles "
                    "run elsewhere (docs/deploy.md): start neither; wait for them at bus.listen")
    _viewer_args(la)
    la.add_argument("--no-dashboard", action="store_true",
                    help="no Rerun dashboard and no DIR/run.rrd")

    d = sub.add_parser("dashboard", help="the fleet live in Rerun (attach to a running fleet)")
    d.add_argument("config", type=Path, nargs="?", help="the launch's run directory, or a "
                   "fleet file (its running launch); none: the one launch that runs")
    d.add_argument("--connect", help="Zenoh endpoint of the fleet (default: the launcher's, "
                   "tcp/127.0.0.1:7447, or the config's bus.connect)")
    d.add_argument("--rrd", type=Path, help="also record to this .rrd file "
                   "(default: runs/<fleet>-<time>/run.rrd)")
    d.add_argument("--duration", type=float, help="stop after this many seconds")
    _viewer_args(d)

    px = sub.add_parser("px4-sitl", help="start or stop PX4 SITL instances (SIH, no Gazebo) "
                        "from an existing PX4 build")
    px.add_argument("action", choices=["start", "stop", "status"])
    px.add_argument("count", type=int, nargs="?", help="instances to start")
    px.add_argument("--config", type=Path, help="fleet file: homes under the agents' starts, "
                    "first instance from vehicles.first_instance, count from its agents")
    px.add_argument("--px4-bin", help="the px4 binary (default: $PX4_BIN, or "
                    "$PX4_DIR/build/px4_sitl_default/bin/px4)")
    px.add_argument("--workdir", type=Path, default=Path("runs/px4-sitl"),
                    help="one working directory per instance below this (default: %(default)s)")
    px.add_argument("--first-instance", type=int, default=None)
    px.add_argument("--timeout", type=float, default=90.0, help="seconds to wait for ready")

    from gcs.commands import add_parsers as commands_parser
    from gcs.keyscmd import add_parser as keys_parser
    from gcs.newfleet import add_parser as new_fleet_parser
    from gcs.router import add_parser as router_parser

    new_fleet_parser(sub)
    router_parser(sub)
    keys_parser(sub)

    commands_parser(sub)
    return p


def _viewer_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--viewer", action="store_true", help="open Rerun's native viewer")
    p.add_argument("--web", action="store_true",
                   help="serve Rerun's web viewer on localhost and print its URL")
    p.add_argument("--web-port", type=int, help="port of the web viewer (default: 9090 or free)")
    p.add_argument("--grpc-port", type=int,
                   help="port of the viewer's data stream (default: 9876 or free)")


def _find_launch(args: argparse.Namespace) -> str | None:
    """No run directory given: the running launch (`gcs.state`) — the only one, or the one
    of the fleet file given — as args.config; an error line if there is none or several."""
    from gcs import state

    if args.config is None:
        found = state.running()
        if not found:
            return ("no running launch found (none registered in "
                    f"{state.state_dir()}): give its run directory, e.g. gcs {args.command} "
                    "runs/<fleet>-<time>")
        if len(found) > 1:
            return ("several launches run: give one run directory — " +
                    ", ".join(e["run_dir"] for e in found))
        args.config = Path(found[0]["run_dir"])
        return None
    if args.connect or Path(args.config).is_dir():
        return None
    try:  # a fleet file: the launch of that fleet, if one runs
        fleet = load(args.config).fleet.name
    except ConfigError:
        return None  # said when the config is loaded
    found = state.running(fleet)
    if len(found) == 1:
        args.config = Path(found[0]["run_dir"])
    elif len(found) > 1:
        return (f"several launches of fleet {fleet!r} run: give one run directory — " +
                ", ".join(e["run_dir"] for e in found))
    return None


def _run_directory(args: argparse.Namespace) -> None:
    """A launch's run directory given as CONFIG: its config.yaml (with the launch's bus
    namespace and endpoint) and, unless --connect says otherwise, its zenoh_endpoint.txt."""
    run = Path(args.config)
    if run.is_dir() and (run / "config.yaml").is_file():
        args.config = run / "config.yaml"
        ep = run / "zenoh_endpoint.txt"
        if not args.connect and ep.is_file():
            args.connect = ep.read_text().strip() or None


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    console = Console(stderr=True, soft_wrap=True)
    logging.basicConfig(level=args.log_level, format="%(message)s", datefmt="[%X]",
                        handlers=[RichHandler(console=console, show_path=False)])
    if args.command == "px4-sitl":
        from gcs.px4cmd import px4_sitl_command

        return px4_sitl_command(args, console)
    if args.command == "new-fleet":
        from gcs.newfleet import new_fleet_command

        words = list(sys.argv[1:] if argv is None else argv)
        return new_fleet_command(args, words[words.index("new-fleet") + 1:], console)
    if args.command in ("router", "keys"):
        from gcs.keyscmd import keys_command
        from gcs.router import router_command

        return (router_command if args.command == "router" else keys_command)(args, console)
    if args.command == "report":
        from gcs.report import report

        return report(args.run_dir, args.config, args.out, console)
    if args.command in ("dashboard", "status", "hold", "land", "abort", "join", "goto",
                        "reshape", "mission"):
        problem = _find_launch(args)
        if problem:
            console.print(f"[red]{problem}[/]", highlight=False)
            return EXIT_FAILED
        _run_directory(args)
    try:
        cfg = load(args.config)
    except ConfigError as exc:
        console.print(f"[bold red]invalid config[/] {exc}", highlight=False)
        return EXIT_USAGE
    if args.command in ("check", "launch") and args.random_start is not None:
        from gcs.starts import random_start_of_file

        try:
            cfg = random_start_of_file(cfg, args.config, args.random_start)
        except ValueError as exc:
            console.print(f"[bold red]cannot fly random start {args.random_start}[/]: {exc}; "
                          "nothing was started", highlight=False)
            return EXIT_USAGE
        console.print(f"random start {args.random_start}: the start `gcs sim {args.config} "
                      f"--random-start {args.random_start}` flies", highlight=False)
    if args.command == "check":
        return _check(cfg, console, args.random_start)
    if args.command == "sim":
        from gcs.simcmd import run_sim

        return run_sim(cfg, args, console)
    if args.command in ("launch", "dashboard"):
        from gcs.livecmd import dashboard_command, launch_command

        return (launch_command if args.command == "launch" else dashboard_command)(
            cfg, args, console)
    if args.command in ("status", "hold", "land", "abort", "join"):
        from gcs.commands import fleet_command

        return fleet_command(cfg, args.command, args.connect, args.agents, console)
    if args.command in ("goto", "reshape", "mission"):
        from gcs.commands import amend_command

        return amend_command(cfg, args, console)
    return EXIT_USAGE


def _check(cfg: FleetConfig, console: Console, random_start: int | None = None) -> int:
    from agents.checks import shift_summary, tracking_summary
    from gcs.reach import late_grace_s, reach_findings, too_late
    from gcs.starts import takeoff_refusal

    found = reach_findings(cfg)
    tf = cfg.control.predefined.tf_s
    # refused: a plan that its own simulator cannot bring in by t_f (and a little grace)
    refused = [text for text, kind, r in found if kind == "sim" and
               too_late(r, tf + late_grace_s(tf))]
    line = shift_summary(cfg)
    if line:
        console.print(line, highlight=False)
    if cfg.control.law == "tracking":  # the shortest t_f, and a refusal below it
        line, why = tracking_summary(cfg)
        console.print(line, highlight=False)
        refused += [why] if why else []
    why = takeoff_refusal(cfg, random_start)  # `gcs launch` refuses it (`gcs sim` flies it)
    refused += [f"gcs launch: {why}"] if why else []
    notes = feasibility_report(cfg) + [text for text, _, _ in found if text not in refused]
    if refused:
        console.print(f"[bold red]refused[/]: fleet {cfg.fleet.name!r} cannot be flown as "
                      "planned:", highlight=False)
        for n in refused:
            console.print(f"[red]problem[/] {n}", highlight=False)
    else:
        console.print(f"[green]valid[/]: fleet {cfg.fleet.name!r}, {len(cfg.agents)} agents, "
                      f"{len(cfg.graph.edges)} edges, {len(cfg.obstacles)} obstacles, "
                      f"law {cfg.control.law}")
    for n in notes:
        console.print(f"[yellow]warning[/] {n}", highlight=False)
    return EXIT_USAGE if refused else EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
