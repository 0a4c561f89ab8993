"""`gcs px4-sitl start|status|stop`: PX4 SITL instances for a fleet (gcs/px4sitl.py)."""

from __future__ import annotations

import argparse

from rich.console import Console
from rich.table import Table

from agents.config import ConfigError, load
from gcs.cli import EXIT_FAILED, EXIT_OK, EXIT_USAGE


def px4_sitl_command(args: argparse.Namespace, console: Console) -> int:
    from gcs import px4sitl

    if args.action == "stop":
        n = px4sitl.stop(args.workdir)
        console.print(f"stopped {n} PX4 instance(s) from {args.workdir}")
        return EXIT_OK
    if args.action == "status":
        rows = px4sitl.status(args.workdir)
        px4_table(rows, f"PX4 SITL instances in {args.workdir}")
        return EXIT_OK if rows and all(r["running"] for r in rows) else 1
    cfg = None
    if args.config is not None:
        try:
            cfg = load(args.config)
        except ConfigError as exc:
            console.print(f"[bold red]invalid config[/] {exc}", highlight=False)
            return EXIT_USAGE
    if cfg is not None:
        from gcs.starts import touching_columns

        pairs = touching_columns(cfg)  # the homes go below the starts
        if pairs:
            console.print(f"[bold red]refused[/]: agents {pairs}: starts closer across than "
                          "their bodies; their instances' homes (below the starts) would "
                          "touch; nothing was started", highlight=False)
            return EXIT_USAGE
    count = args.count or (len(cfg.agents) if cfg else None)
    if not count or count < 1:
        console.print("[red]how many instances? `gcs px4-sitl start N` or --config FLEET[/]")
        return EXIT_USAGE
    first = args.first_instance if args.first_instance is not None else \
        (cfg.vehicles.first_instance if cfg else 0)
    try:
        with console.status(f"starting {count} PX4 SITL instance(s), waiting until ready"):
            rows = px4sitl.start(count, args.workdir, first_instance=first, cfg=cfg,
                                 px4_bin=args.px4_bin, timeout_s=args.timeout)
    except px4sitl.Px4Error as exc:
        console.print(f"[bold red]PX4 SITL[/]: {exc}", highlight=False)
        return EXIT_FAILED
    px4_table([{**r, "running": True} for r in rows], "PX4 SITL ready")
    console.print(f"stop them with: gcs px4-sitl stop --workdir {args.workdir}")
    return EXIT_OK


def px4_table(rows: list[dict], title: str) -> None:
    t = Table(title=title)
    for c in ("instance", "system id", "offboard link", "pid", "running", "home (lat, lon, alt)",
              "dir"):
        t.add_column(c)
    for r in rows:
        t.add_row(str(r["instance"]), str(r["sysid"]), f"udpin://127.0.0.1:{r['offboard_port']}",
                  str(r["pid"]), "yes" if r["running"] else "[red]no[/]",
                  ", ".join(f"{v:.6f}" for v in r["home"][:2]) + f", {r['home'][2]:.1f}",
                  r["dir"])
    Console().print(t)
