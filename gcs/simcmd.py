"""`gcs sim` (one run, or a Monte Carlo study) and the run summaries that `gcs sim` and
`gcs launch` print: the argument handling over `gcs.sim`, `gcs.simrun` and `gcs.figures`."""

from __future__ import annotations

import argparse
import logging
import shutil
import time
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from agents.checks import feasibility_report
from agents.config import ConfigError, FleetConfig
from gcs.trajectory import save_trajectory

log = logging.getLogger("gcs")
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _progress(console: Console) -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(),
                    TextColumn("{task.completed:.1f}/{task.total:.1f}"), TimeElapsedColumn(),
                    console=console, transient=True)


def with_avoidance(cfg: FleetConfig, scheme: str, clear_slots: bool | None = None
                   ) -> FleetConfig:
    """`cfg` with `control.avoidance` set to `scheme` (same starts, seeds and world), and
    `control.clear_slots` to `clear_slots` unless None."""
    update: dict = {"avoidance": scheme}
    if clear_slots is not None:
        update["clear_slots"] = clear_slots
    flown = cfg.model_copy(update={"control": cfg.control.model_copy(update=update)})
    if clear_slots:  # checked as the file would be (law predefined, no static agents)
        from agents.config import parse

        parse(flown.model_dump(by_alias=True, mode="json"), "--clear-slots on")
    return flown


def _clear_flag(args: argparse.Namespace) -> bool | None:
    return None if args.clear_slots is None else args.clear_slots == "on"


def _losses(specs: list[str]) -> dict[int, float]:
    """`--lose ID@T` (repeatable): agent ID lost T seconds after t0."""
    out = {}
    for spec in specs:
        aid, _, at = spec.partition("@")
        try:
            k = int(aid)
            if k in out:
                raise ValueError
            out[k] = float(at)
        except ValueError:
            raise ValueError(f"--lose {spec!r}: ID@T, e.g. 3@23 (agent 3, 23 s after t0), "
                             "each agent once") \
                from None
    return out


def stress_of(args: argparse.Namespace):
    """The `gcs.sim.Stress` of `--late`, `--delay`, `--jitter`, `--no-degrade` (None if none is
    given); ValueError with the CLI's wording on a bad value."""
    if not (args.late or args.delay or args.jitter is not None or args.no_degrade):
        return None
    from gcs.sim import Stress

    return Stress.parse(args.late, args.delay, not args.no_degrade, args.stress_seed,
                        args.jitter)


def _stress_flags(stress: dict | None, seed: int | None) -> str:
    """The CLI flags that replay Monte-Carlo run `seed`'s stress (`simrun.run_stress`); with
    seed None, the stress without its seed (a study's title)."""
    if not stress:
        return ""
    out = ""
    if stress["late_p"] > 0:
        out += f" --late {stress['late_p']!r}:{stress['late_s']!r}"
    kind, *vals = stress["delay"]
    if kind != "fixed" or vals[0] > 0:
        out += " --delay " + ":".join([kind, *(repr(float(v)) for v in vals)])
    # always: a stress that sets nothing else is still the stressed path (`gcs.sim`)
    out += f" --jitter {stress['jitter']!r}"
    if not stress["degrade"]:
        out += " --no-degrade"
    return out if seed is None else out + f" --stress-seed {stress['seed'] + seed}"


def run_sim(cfg: FleetConfig, args: argparse.Namespace, console: Console) -> int:
    from gcs import simrun
    from gcs.reach import reach_notes
    from gcs.sim import random_graph, random_starts, sim_duration, simulate

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    try:
        stress = stress_of(args)
    except ValueError as exc:
        console.print(f"[bold red]{exc}[/]")
        return EXIT_USAGE
    if stress is not None and cfg.mission is not None:
        console.print("[bold red]a mission is not simulated under --late/--delay/--jitter/"
                      "--no-degrade yet (docs/missions.md)[/]")
        return EXIT_USAGE
    if args.monte_carlo and (args.random_start is not None or args.noise_seed is not None):
        console.print("[bold red]--random-start and --noise-seed replay one run: each "
                      "Monte-Carlo run takes its own from its seed (--seed sets the first)[/]")
        return EXIT_USAGE
    if not args.monte_carlo and (args.noise or args.keep_start or args.seed is not None):
        console.print("[bold red]--noise, --keep-start and --seed are of a Monte-Carlo study: "
                      "give --monte-carlo N (one run: --noise-seed, --random-start)[/]")
        return EXIT_USAGE
    if args.clear_slots == "on":
        try:
            with_avoidance(cfg, cfg.control.avoidance, True)
        except ConfigError as exc:
            console.print(f"[bold red]invalid[/] {exc}", highlight=False)
            return EXIT_USAGE
    if args.avoidance == "both":
        if not args.monte_carlo:
            console.print("[bold red]--avoidance both compares Monte-Carlo studies: give "
                          "--monte-carlo N[/]")
            return EXIT_USAGE
        return _compare(cfg, args, console, stress)
    if args.avoidance or args.clear_slots:
        cfg = with_avoidance(cfg, args.avoidance or cfg.control.avoidance, _clear_flag(args))
    for n in feasibility_report(cfg) + reach_notes(cfg, live=False):
        log.warning(n)
    if args.monte_carlo:
        studies = _studies({cfg.control.scheme: cfg}, args, console, stress)
        if studies is None:
            return EXIT_USAGE
        simrun.write_json(next(iter(studies.values())), out / "montecarlo.json")
        _mc_table(studies, args.config, console)
        return EXIT_OK

    try:
        starts = random_starts(cfg, args.random_start) if args.random_start is not None else None
        if args.random_start is not None:
            cfg = random_graph(cfg, args.random_start)
    except (ValueError, RuntimeError) as exc:
        console.print(f"[bold red]cannot draw a random start[/]: {exc}")
        return EXIT_USAGE
    try:
        losses = _losses(args.lose or [])
        if losses:
            from gcs.sim_losses import SimLosses

            SimLosses(cfg, losses)  # said before the run, not after it
    except ValueError as exc:
        console.print(f"[bold red]{exc}[/]")
        return EXIT_USAGE
    duration = args.duration or sim_duration(cfg, losses=losses or None)
    t0 = time.perf_counter()
    with _progress(console) as prog:
        task = prog.add_task("simulating", total=duration)
        r = simulate(cfg, dynamics=args.dynamics, starts_enu_m=starts, duration_s=duration,
                     progress=lambda t: prog.update(task, completed=t),
                     noise_seed=args.noise_seed, stress=stress, losses=losses or None)
    wall = time.perf_counter() - t0
    if r.mission_flown is not None:  # amended in the run (reassign_slots): as `gcs report` reads
        import yaml

        from gcs.report import FLOWN

        (out / FLOWN).write_text(yaml.safe_dump({"mission": [
            st.model_dump(mode="json") for st in r.mission_flown]}, sort_keys=False))
    m = simrun.metrics_of(cfg, r)
    m["wall_time_s"] = wall
    if args.random_start is not None:
        m["random_start_seed"] = args.random_start
    if args.noise_seed is not None:
        m["noise_seed"] = args.noise_seed
    if stress is not None:
        m["stress"] = stress.describe()
    simrun.write_json(m, out / "metrics.json")
    save_trajectory(r, out / "trajectory.npz")
    graph = args.random_start is not None and cfg.simulation.random_graph_edges is not None
    if graph or args.avoidance or args.clear_slots:  # its own random graph, or the scheme
        _write_flown_config(args.config, cfg, out / "config.yaml", graph)  # the flags chose
    elif args.config.resolve() != (out / "config.yaml").resolve():
        shutil.copyfile(args.config, out / "config.yaml")  # for `gcs report DIR`
    if not args.no_figures:
        from gcs.figures import write_figures

        flown = cfg if r.mission_flown is None else cfg.model_copy(
            update={"mission": r.mission_flown})
        write_figures(r, flown, out, tolerance_m=m["tolerance_m"])  # as judged: noisy, 0.4 m
    from gcs.fleetlog import write_sim_recording

    write_sim_recording(cfg, r, out / "run.rrd")
    summary_table(m, out, console)
    return EXIT_OK


def _write_flown_config(src: Path, cfg: FleetConfig, dst: Path, graph: bool) -> None:
    """The config file `src` with the avoidance `cfg` flew (`--avoidance`, `--clear-slots`)
    and, if `graph`, its graph (a random start's own), for `gcs report`."""
    import yaml

    data = yaml.safe_load(src.read_text())
    if graph:
        data["graph"] = {"edges": [[int(a), int(b), float(w)] for a, b, w in cfg.graph.edges]}
    data["control"] = {**data.get("control", {}), "avoidance": cfg.control.avoidance,
                       "clear_slots": cfg.control.clear_slots}
    dst.write_text(yaml.safe_dump(data, sort_keys=False))


def _studies(cfgs: dict[str, FleetConfig], args: argparse.Namespace, console: Console,
             stress) -> dict[str, dict] | None:
    """The Monte-Carlo study of `args` (starts, seeds, noise, stress, duration) for each config,
    by name; None (said) on a bad combination."""
    from gcs import simrun

    first = next(iter(cfgs.values()))
    seed = first.simulation.seed if args.seed is None else args.seed
    studies = {}
    for name, cfg in cfgs.items():
        with _progress(console) as prog:
            task = prog.add_task(f"monte carlo, {name}", total=args.monte_carlo)
            try:
                studies[name] = simrun.monte_carlo(
                    cfg, args.monte_carlo, seed, args.dynamics, jobs=max(1, args.jobs),
                    progress=lambda k, task=task: prog.update(task, completed=k),
                    noise=args.noise, keep_start=args.keep_start, duration_s=args.duration,
                    stress=stress)
            except ValueError as exc:
                console.print(f"[bold red]{exc}[/]")
                return None
    return studies


def _compare(cfg: FleetConfig, args: argparse.Namespace, console: Console, stress) -> int:
    """The same Monte-Carlo study (starts, seeds, noise) with the seed's avoidance and with
    the barrier scheme: DIR/montecarlo-<scheme>.json each, one table, closest_approach.png."""
    from gcs import simrun

    # the seed's scheme as it is (no shift unless --clear-slots on); the barriers with the
    # config's clear_slots unless --clear-slots says otherwise
    clear = _clear_flag(args)
    studies = _studies({"seed": with_avoidance(cfg, "seed", bool(clear)),
                        "barrier": with_avoidance(cfg, "barrier", clear)}, args, console, stress)
    if studies is None:
        return EXIT_USAGE
    for scheme, study in studies.items():
        simrun.write_json(study, args.out / f"montecarlo-{scheme}.json")
    _mc_table(studies, args.config, console)
    if not args.no_figures:
        from gcs.figures import closest_approach_figure

        closest_approach_figure(studies, cfg, args.out / "closest_approach.png")
    return EXIT_OK


MC_ROWS = ("converged", "convergence_rate", "collisions", "deadlocks", "convergence_time_p50_s",
           "convergence_time_p95_s", "convergence_time_max_s", "min_agent_distance_m",
           "min_obstacle_clearance_m", "max_accel_p99_m_s2", "max_accel_m_s2",
           "switches_per_encounter_p50", "switches_per_encounter_max", "runs_with_blocked_slots",
           "failed_with_blocked_slots", "runs_shifted", "runs_pinned")


def _mc_table(studies: dict[str, dict], config: Path, console: Console) -> None:
    """One table of one or more Monte-Carlo studies (named by their avoidance scheme), a column
    each, and the replay command of each one's first failure."""
    first = next(iter(studies.values()))
    starts = "config starts" if first["starts"] == "config" else "random starts"
    noise = ", estimate noise" if first["noise"] else ""
    stress = first.get("stress")
    if stress:
        noise += ", stress" + _stress_flags(stress, None)
    t = Table(title=f"Monte Carlo: {first['runs']} runs (seeds {first['first_seed']}–"
                    f"{first['first_seed'] + first['runs'] - 1}), {starts}{noise}, "
                    f"{first['law']} law, {first['dynamics']} dynamics, "
                    f"{first['duration_s']:g} s each")
    t.add_column("metric")
    for name in studies:
        shifted = " + clear slots" if studies[name].get("clear_slots") else ""
        t.add_column(f"avoidance {name}{shifted}", justify="right")
    for k in MC_ROWS:
        t.add_row(k, *(_fmt(s[k]) for s in studies.values()))
    t.add_row("failed runs", *(str(len(s["failed_seeds"])) for s in studies.values()))
    Console().print(t)
    for name, s in studies.items():
        if s["failed_seeds"]:
            k = s["failed_seeds"][0]
            how = ("" if s["starts"] == "config" else f" --random-start {k}") + (
                f" --noise-seed {k}" if s["noise"] else "") + _stress_flags(s.get("stress"), k)
            how += f" --dynamics {s['dynamics']} --duration {float(s['duration_s'])!r}"
            scheme = f" --avoidance {name}"  # always: the config's own may be another
            scheme += " --clear-slots " + ("on" if s.get("clear_slots") else "off")
            Console().print(f"replay a failure{f' of {name}' if len(studies) > 1 else ''}: "
                            f"gcs sim {config}{how}{scheme} --out DIR", highlight=False)


def _fmt(x, unit: str = "", nd: int = 3) -> str:
    if x is None:
        return "—"
    if isinstance(x, float):
        return f"{x:.{nd}g}{unit}" if abs(x) < 1e-3 and x != 0 else f"{x:.{nd}f}{unit}"
    return f"{x}{unit}"


def summary_table(m: dict, out: Path, console: Console) -> None:
    t = Table(title=f"{m['law']} law, {m['agents']} agents, {m['dynamics']} dynamics")
    t.add_column("metric")
    t.add_column("value", justify="right")
    rows = [
        ("convergence time", _fmt(m["convergence_time_s"], " s")),
        ("t_f", _fmt(m["tf_s"], " s")),
        ("formation error: start / t_f / end",
         f"{_fmt(m['formation_error_initial_m'])} / {_fmt(m['formation_error_at_tf_m'])} / "
         f"{_fmt(m['formation_error_final_m'])} m"),
        ("consensus point", "[" + ", ".join(f"{x:.2f}" for x in m["consensus_point_m"]) + "] m"),
        ("min agent distance", _fmt(m["min_agent_distance_m"], " m")),
        ("min obstacle clearance", _fmt(m["min_obstacle_clearance_m"], " m")),
        ("collisions", str(len(m["collisions"]))),
        ("max speed / accel (command)",
         f"{_fmt(m['max_speed_m_s'])} m/s / {_fmt(m['max_accel_m_s2'], nd=1)} m/s²"),
        ("avoidance activations", str(m["avoidance_activations"])),
        ("avoidance switch-ons per encounter", _fmt(m.get("avoidance_switches_per_encounter"))),
        ("deadlocked", str(m["deadlocked"])),
        ("wall time", _fmt(m.get("wall_time_s"), " s")),
    ]
    for k, v in rows:
        t.add_row(k, v)
    Console().print(t)
    written = [f.name for f in (out / "metrics.json", out / "trajectory.npz", out / "run.rrd")
               if f.exists()]
    if (out / "formation_error.png").exists():
        written.append("figures")
    Console().print(f"wrote {', '.join(written)} in {out}")
    if (out / "trajectory.npz").exists() and not (out / "formation_error.png").exists():
        Console().print(f"figures: gcs report {out}", highlight=False)
