"""How many drones this machine flies live: generated fleets of growing size on the mock.

    python bench/fleet_scale.py [--sizes 10 20 40 60 80 100] [--busy N] [--no-dashboard]
                                [--formation grid] [--agent-processes K] [--out DIR]

For each size N it writes a fleet with `gcs new-fleet --count N` (a pad of starts spreading
into a grid, 50 Hz control), flies it with `gcs launch` (dashboard on, as users run it;
bench/fleet_cpu.py's sampling of every process), and judges the flight by issue 15's bar:
- at most 1 % of control periods late (`missed_deadline_share`, the worst agent, over the
  formation);
- the oldest neighbour datum used below 50 ms at p99 (`neighbour_age_ms`);
- formed (within the tolerance, `convergence_time_s`) with no contact.
It prints one row per size with CPU per component and per drone, then the largest N that held
every bar. The machine's speed drifts (shared hosts): compare sizes within one run.
"""

from __future__ import annotations

import agents as _threads  # noqa: F401  (before numpy: its BLAS threads, agents/__init__.py)

# isort: split

import argparse
import json
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.fleet_cpu import fly  # noqa: E402
from gcs.newfleet import generate  # noqa: E402

MAX_MISSED = 0.01
MAX_AGE_P99_MS = 50.0


def fleet_file(n: int, formation: str, where: Path) -> Path:
    args = SimpleNamespace(count=n, formation=formation, shape=None, spacing=None, graph="random:6",
                           starts="grid", start_spacing=None, altitude=3.0, law="predefined",
                           tf=None, tolerance=0.1, name=f"scale-{n}", out=where / f"fleet-{n}.yaml")
    got = generate(args, ["--count", str(n), "--formation", formation])
    args.out.write_text(got.text)
    return args.out


def judge(m: dict) -> tuple[bool, str]:
    missed = (m.get("missed_deadline_share") or {}).get("max")
    age = (m.get("neighbour_age_ms") or {}).get("p99")
    formed = m.get("convergence_time_s") is not None
    contacts = len(m.get("collisions") or [])
    why = []
    if missed is None or missed > MAX_MISSED:
        why.append(f"late periods {missed}")
    if age is None or age >= MAX_AGE_P99_MS:
        why.append(f"neighbour age p99 {age} ms")
    if not formed:
        why.append("not formed")
    if contacts:
        why.append(f"{contacts} contacts")
    return not why, "; ".join(why) or "ok"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 40, 60, 80, 100])
    ap.add_argument("--busy", type=int, default=0)
    ap.add_argument("--no-dashboard", action="store_true")
    ap.add_argument("--formation", default="grid", choices=["grid", "ring", "sphere"])
    ap.add_argument("--out", type=Path)
    ap.add_argument("--agent-processes", type=int, default=None,
                    help="agent hosts the fleet is split into (gcs launch's default if unset)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="fleet_scale_"))
    out.mkdir(parents=True, exist_ok=True)
    fly_args = SimpleNamespace(no_dashboard=args.no_dashboard, busy=args.busy, stop=[])
    print(f"{'N':>4} {'exit':>4} {'late max':>9} {'age p99':>8} {'formed s':>9} {'contacts':>8}"
          f" {'launcher':>9} {'mock':>6} {'agents':>7} {'dash':>6} {'total':>6}"
          f" {'per drone':>10}  verdict", flush=True)
    largest = None
    for n in args.sizes:
        cfg = fleet_file(n, args.formation, out)
        run = out / f"run-{n}"
        extra = [] if args.agent_processes is None else ["--agent-processes",
                                                         str(args.agent_processes)]
        r = fly(str(cfg), run, fly_args, extra)
        mfile = run / "metrics.json"
        m = json.loads(mfile.read_text()) if mfile.exists() else {}
        ok, why = judge(m) if r["code"] == 0 else (False, f"launch exit {r['code']}")
        cores = {k: r["cpu_s"].get(k, 0.0) / r["wall_s"] for k in
                 ("launcher", "mock", "agents", "dashboard")}
        total = sum(cores.values())
        missed = (m.get("missed_deadline_share") or {}).get("max")
        age = (m.get("neighbour_age_ms") or {}).get("p99")
        conv = m.get("convergence_time_s")
        print(f"{n:>4} {r['code']:>4} {missed if missed is not None else '-':>9} "
              f"{age if age is not None else '-':>8} {conv if conv is not None else '-':>9} "
              f"{len(m.get('collisions') or []):>8} {cores['launcher']:>9.3f} {cores['mock']:>6.3f}"
              f" {cores['agents']:>7.3f} {cores['dashboard']:>6.3f} {total:>6.3f}"
              f" {100 * total / n:>9.2f}%  {why}", flush=True)
        if ok:
            largest = n
    print(f"largest N that held every bar (late ≤ {MAX_MISSED:.0%}, neighbour age p99 < "
          f"{MAX_AGE_P99_MS:g} ms, formed, no contact), busy {args.busy}: {largest}; "
          f"runs in {out}")


if __name__ == "__main__":
    main()
