"""The live agent's loop: compute per period, neighbour-data age, missed deadlines, CPU.

    python bench/agent_loop.py [configs/paper_predefined_live.yaml] [--seconds 20]

Flies the config on the mock (one agent process per drone, real Zenoh and UDP), runs the
formation for `--seconds`, and prints per agent, from the agents' own status reports and
psutil: control-loop compute time per period (p50, p99), the age of neighbour beacons when
used (p50, p99), missed deadlines per 10,000 periods, and CPU per agent process.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from fleet_harness import fly_to_formation, live_fleet  # noqa: E402

from agents.config import load  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs/paper_predefined_live.yaml"))
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    cfg = load(args.config)
    ids = cfg.ids
    with live_fleet(Path(args.config)) as f:
        g = f["ground"]
        procs = [psutil.Process(p.pid) for p in f["agents"]]
        fly_to_formation(g, ids)
        time.sleep(1.0)
        cpu0 = [sum(p.cpu_times()[:2]) for p in procs]
        w0 = time.monotonic()
        with g.lock:
            before = {i: dict(g.status[i]) for i in ids}
        time.sleep(args.seconds)
        wall = time.monotonic() - w0
        cpu = [(sum(p.cpu_times()[:2]) - c) / wall for p, c in zip(procs, cpu0, strict=True)]
        with g.lock:
            after = {i: dict(g.status[i]) for i in ids}
        g.send("land")
        g.wait_states(ids, "LANDED", 60)
    print(f"{cfg.control.rate_hz:g} Hz control, {len(ids)} agents, {args.seconds:g} s of "
          "formation")
    print(f"{'agent':>5} {'compute p50/p99 ms':>19} {'nbr age p50/p99 ms':>19}"
          f" {'missed /10k':>11} {'CPU %':>6}")
    for k, i in enumerate(ids):
        a, b = after[i], before[i]
        periods = a["periods"] - b["periods"]
        missed = a["missed_deadlines"] - b["missed_deadlines"]
        c, n = a["compute_ms"], a["neighbour_age_ms"]
        print(f"{i:>5} {c['p50']:>9.2f}/{c['p99']:<9.2f} {n['p50']:>9.2f}/{n['p99']:<9.2f}"
              f" {1e4 * missed / max(periods, 1):>11.1f} {100 * cpu[k]:>6.1f}")


if __name__ == "__main__":
    main()
