"""`gcs report DIR`: the seed-style figures of a run, simulated or flown.

`gcs launch` and `gcs sim` both leave DIR/trajectory.npz (`gcs.trajectory`) and DIR/config.yaml;
this draws the six figures of `gcs.figures` from them: paths in 3-D and from above with the
obstacles, the virtual agents' consensus per axis, the commanded velocities, the formation
error against the tolerance (a flight's: the live tolerance, `vehicles.tolerance_floor_m`),
and h(t). A flight's positions are the ones the vehicles reported.
"""

from __future__ import annotations

from pathlib import Path

from rich.console import Console

from agents.config import ConfigError, load
from gcs.trajectory import load_trajectory

EXIT_OK, EXIT_USAGE = 0, 2


FLOWN = "mission_flown.yaml"  # a launch's mission as flown (amended in flight), in its DIR


def report(run_dir: Path, config: Path | None, out: Path | None, console: Console) -> int:
    traj = run_dir / "trajectory.npz"
    if not traj.is_file():
        console.print(f"[red]no trajectory in {run_dir}[/]: `gcs launch` and `gcs sim` write "
                      "DIR/trajectory.npz (a launch that never started its formation has "
                      "none)", highlight=False)
        return EXIT_USAGE
    cfg_path = config or run_dir / "config.yaml"
    if not cfg_path.is_file():
        console.print(f"[red]no {cfg_path}[/]: give the run's fleet file with --config",
                      highlight=False)
        return EXIT_USAGE
    try:
        cfg = load(cfg_path)
        r = load_trajectory(traj)
        flown = run_dir / FLOWN
        if cfg.mission is not None and flown.is_file():  # as amended in flight
            import yaml

            from agents.mission_amend import parse_steps

            cfg = cfg.model_copy(update={"mission": parse_steps(
                yaml.safe_load(flown.read_text())["mission"])})
    except (ConfigError, ValueError, OSError, KeyError, TypeError) as exc:
        console.print(f"[bold red]cannot read the run[/] {exc}", highlight=False)
        return EXIT_USAGE
    if [int(i) for i in r.ids] != cfg.ids:
        console.print(f"[red]{traj} is of agents {[int(i) for i in r.ids]}, {cfg_path} of "
                      f"{cfg.ids}[/]: give the run's own fleet file", highlight=False)
        return EXIT_USAGE
    tol = cfg.simulation.tolerance_m
    if r.live:
        tol = cfg.vehicles.live_tolerance_m(tol)
    elif r.dynamics.endswith("+noise"):  # `gcs sim` with estimate noise, judged as it was
        tol = cfg.vehicles.live_tolerance_m(tol, noisy=True)
    from gcs.figures import write_figures

    paths = write_figures(r, cfg, out or run_dir, tolerance_m=tol)
    Console().print(f"wrote {', '.join(p.name for p in paths)} in {out or run_dir} "
                    f"({r.dynamics}, {r.t[-1]:.1f} s from t0)", highlight=False)  # stdout
    return EXIT_OK
