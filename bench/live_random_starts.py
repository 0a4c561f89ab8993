"""Fly a config live from many random starts (`gcs launch --random-start S`, several launches at
once) and judge each flight by issue 14's bar.

    python bench/live_random_starts.py configs/paper_tracking_live.yaml --starts 50 --at-once 3

Each start S is the one `gcs sim CONFIG --random-start S` flies. A start that `gcs launch`
refuses before take-off (vehicles that would stand in contact, or a t_f the limits do not
allow: exit 2) is counted as refused, with its reason. A flown start meets the bar if the
formation error (reported positions, `DIR/trajectory.npz`) is within 0.10 m at t_f + 0.5 s,
within 0.05 m from t_f + 2 s on (as far as the flight goes), and `metrics.json` counts no
contact. Prints one line per start and a summary, and writes DIR/summary.json.
"""

from __future__ import annotations

import agents as _threads  # noqa: F401  (before numpy: its BLAS threads, agents/__init__.py)

# isort: split

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from agents.config import load
from gcs.metrics import formation_error
from gcs.trajectory import load_trajectory

AT_TF_HALF_M, FROM_TF_2_M = 0.10, 0.05


def judge(out: Path, tf: float) -> dict:
    """One flown start's numbers and whether it meets the bar."""
    m = json.loads((out / "metrics.json").read_text())
    row = {"contacts": len(m["collisions"]), "converged_s": m["convergence_time_s"],
           "closest_m": m["min_agent_distance_m"], "clearance_m": m["min_obstacle_clearance_m"]}
    try:
        r = load_trajectory(out / "trajectory.npz")
    except (OSError, KeyError, ValueError):
        return {**row, "meets": False, "why": "no trajectory"}
    err = formation_error(r.q_v)
    half = float(np.interp(tf + 0.5, r.t, err)) if r.t[-1] >= tf + 0.5 else None
    late = err[r.t >= tf + 2.0]
    row |= {"err_tf_m": float(np.interp(tf, r.t, err)), "err_tf_half_m": half,
            "max_from_tf_2_m": float(late.max()) if late.size else None,
            "responses": sum(1 for v in (m.get("vehicle_response") or {}).values()
                             if v and v.get("source") == "identified")}
    meets = row["contacts"] == 0 and half is not None and half <= AT_TF_HALF_M and \
        late.size > 0 and float(late.max()) <= FROM_TF_2_M
    return {**row, "meets": bool(meets)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("config", type=Path)
    ap.add_argument("--starts", type=int, default=50)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--at-once", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("runs/live-random-starts"))
    args = ap.parse_args()
    cfg = load(args.config)
    tf = cfg.control.tf_s
    args.out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.first, args.first + args.starts))
    running: dict[int, tuple[subprocess.Popen, Path]] = {}
    rows: dict[int, dict] = {}
    began = time.monotonic()
    while seeds or running:
        while seeds and len(running) < args.at_once:
            s = seeds.pop(0)
            out = args.out / f"start-{s:03d}"
            p = subprocess.Popen([sys.executable, "-m", "gcs", "launch", str(args.config),
                                  "--random-start", str(s), "--headless", "--no-dashboard",
                                  "--no-figures", "--out", str(out)],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            running[s] = (p, out)
        time.sleep(0.5)
        for s, (p, out) in list(running.items()):
            if p.poll() is None:
                continue
            del running[s]
            err = p.stderr.read() if p.stderr else ""
            if p.returncode == 2:
                last = [ln for ln in err.strip().splitlines() if ln.strip()]
                rows[s] = {"refused": last[-1][:160] if last else "exit 2"}
            elif (out / "metrics.json").exists():
                rows[s] = {"exit": p.returncode, **judge(out, tf)}
            else:
                result = (out / "result.txt").read_text().strip() if \
                    (out / "result.txt").exists() else err[-300:]
                rows[s] = {"exit": p.returncode, "meets": False, "why": result[:200]}
            print(s, json.dumps(rows[s]), flush=True)
    flown = {s: r for s, r in rows.items() if "refused" not in r}
    met = sorted(s for s, r in flown.items() if r.get("meets"))
    summary = {"config": str(args.config), "starts": len(rows), "refused": len(rows) - len(flown),
               "flown": len(flown), "met": len(met),
               "not_met": sorted(s for s in flown if s not in met),
               "contacts": sum(r.get("contacts", 0) for r in flown.values()),
               "wall_s": round(time.monotonic() - began, 1), "rows": rows}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"{len(rows)} starts: {summary['refused']} refused before take-off, {len(flown)} "
          f"flown, {len(met)} met the bar (≤ {AT_TF_HALF_M} m at t_f + 0.5 s, ≤ {FROM_TF_2_M} m "
          f"from t_f + 2 s, no contact); contacts {summary['contacts']}; not met "
          f"{summary['not_met']}; {summary['wall_s']} s")


if __name__ == "__main__":
    main()
