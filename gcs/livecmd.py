"""The handlers of `gcs launch` and `gcs dashboard` (parsed in `gcs.cli`)."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from rich.console import Console

from agents.checks import feasibility_report
from agents.config import FleetConfig
from gcs.cli import EXIT_OK, EXIT_USAGE

log = logging.getLogger("gcs")


def launch_command(cfg: FleetConfig, args: argparse.Namespace, console: Console) -> int:
    """`gcs launch CONFIG`: refuse what cannot form, fly it (`gcs.launch.launch`), the live
    view, then the figures and the metrics table."""
    from agents.checks import shift_summary, tracking_refusal
    from gcs.launch import launch
    from gcs.reach import reach_findings, too_late
    from gcs.starts import takeoff_refusal
    from gcs.supervise import formation_wait_s
    from gcs.view import LiveView

    out = args.out or Path("runs") / f"{cfg.fleet.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    found = reach_findings(cfg, sim=False, fixes=False)
    for n in feasibility_report(cfg) + [text for text, _, _ in found]:
        log.warning(n)
    limit = formation_wait_s(cfg, args.duration)  # the launcher's own wait for the formation
    why = tracking_refusal(cfg) or takeoff_refusal(cfg, args.random_start)
    if why:
        console.print(f"[bold red]refused[/]: {why}; nothing was started", highlight=False)
        return EXIT_USAGE
    line = shift_summary(cfg)
    if line:
        console.print(line, highlight=False)
    if any(r.diverges or (not args.duration and too_late(r, limit)) for _, _, r in found):
        console.print(f"[bold red]refused[/]: on the live vehicles this plan does not form "
                      f"within the launcher's {limit:g} s (see the warning above; `gcs check "
                      f"{args.config}` names a k_f or t_f that does); nothing was started",
                      highlight=False)
        return EXIT_USAGE
    dash = None if args.no_dashboard else {
        "web": args.web, "viewer": args.viewer, "web_port": args.web_port,
        "grpc_port": args.grpc_port}
    if args.agent_processes < 1:
        console.print("[red]--agent-processes must be at least 1[/]")
        return 2
    kw = {"duration_s": args.duration, "no_land": args.no_land, "dashboard": dash,
          "link": args.link, "agent_processes": args.agent_processes,
          "random_start": args.random_start, "remote_agents": args.remote_agents}
    if args.headless:
        code = launch(args.config, out, **kw)
    else:
        with LiveView(cfg, console) as view:  # the log handler's console: logs scroll above
            code = launch(args.config, out, view=view, **kw)
    if not args.no_figures and (out / "trajectory.npz").exists():
        # every process of the fleet is down by now: the figures cost nothing in flight
        from gcs.report import report

        try:
            report(out, None, None, console)
        except Exception as exc:  # the flight's outcome stands without its figures
            log.warning("figures not drawn (%s); `gcs report %s` draws them", exc, out)
    mfile = out / "metrics.json"
    if mfile.exists():
        import json

        from gcs.simcmd import summary_table

        m = json.loads(mfile.read_text())
        m.setdefault("wall_time_s", None)
        summary_table(m, out, console)
    result = (out / "result.txt").read_text().strip() if (out / "result.txt").exists() else ""
    colour = "green" if code == 0 else "red"
    console.print(f"[{colour}]{result}[/] — run directory {out}")
    return code


def dashboard_command(cfg: FleetConfig, args: argparse.Namespace, console: Console) -> int:
    """`gcs dashboard`: the fleet live in Rerun until stopped; its figures on stdout."""
    import json
    import signal

    from gcs.dashboard import run_dashboard
    from gcs.ground import ground_endpoints

    endpoints = ground_endpoints(cfg, args.connect)
    rrd = args.rrd or Path("runs") / f"{cfg.fleet.name}-{time.strftime('%Y%m%d-%H%M%S')}" / \
        "run.rrd"
    stopping: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    signal.signal(signal.SIGINT, lambda *_: stopping.append(1))

    def url(u: str) -> None:
        console.print(f"web viewer: [bold]{u}[/]", highlight=False)
        print(f"WEB_VIEWER_URL {u}", flush=True)

    console.print(f"dashboard of fleet {cfg.fleet.name!r} on {endpoints}, recording {rrd}")
    from agents.keys import KeyFileError

    try:
        stats = run_dashboard(cfg, endpoints, rrd, web=args.web, web_port=args.web_port,
                              grpc_port=args.grpc_port, viewer=args.viewer,
                              duration_s=args.duration, stop=lambda: bool(stopping),
                              on_url=url)
    except KeyFileError as exc:
        console.print(f"[bold red]bus.tls[/]: the ground's certificate: {exc}")
        return EXIT_USAGE
    lag = stats.lag_quantiles_ms()
    console.print(f"dashboard stopped: {stats.beacons} beacons, {stats.rows} rows, "
                  f"{stats.garbled} garbled and {stats.unsealed} unsealed dropped; beacon "
                  f"stamp to logged p50 "
                  f"{lag[0]:.0f} ms, p99 {lag[1]:.0f} ms; wrote {rrd}")
    figures = {"beacons": stats.beacons, "rows": stats.rows, "garbled": stats.garbled,
               "unsealed": stats.unsealed,
               "lag_p50_ms": float(lag[0]), "lag_p99_ms": float(lag[1])}
    print("DASHBOARD_STATS", json.dumps(figures), flush=True)
    return EXIT_OK
