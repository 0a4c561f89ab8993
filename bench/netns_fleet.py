"""A fleet across hosts, with and without impaired links: the formation error over time.

    python bench/netns_fleet.py [--config configs/two_hosts.yaml] [--step 1]

Flies the fleet of tests/test_netns.py twice through three network namespaces (a ground,
two agent hosts; `tests/netns.py`): once on clean links, once with 10 % loss and 50 ms delay
on host a's link and host b cut off for 3 s from t0 + 3 s. Prints, for each flight, the
formation error of the live positions every `--step` seconds from t0, then the outcome
(exit, convergence, least distance between drones, neighbour data age, missed deadlines) and
the CPU each process took (cores: CPU seconds over the run's wall time). Needs root.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from netns import fly, unavailable  # noqa: E402

from gcs.metrics import formation_error  # noqa: E402
from gcs.trajectory import load_trajectory  # noqa: E402

FLIGHTS = {"clean": {}, "impaired": {"loss": 0.10, "delay_s": 0.05, "partition": (3.0, 3.0)}}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "two_hosts.yaml")
    p.add_argument("--step", type=float, default=1.0, help="seconds between printed errors")
    args = p.parse_args()
    why = unavailable()
    if why:
        print(f"netns_fleet: {why}", file=sys.stderr)
        return 2
    curves, outcome = {}, {}
    with tempfile.TemporaryDirectory(prefix="netns-bench-") as tmp:
        for name, impair in FLIGHTS.items():
            out = Path(tmp) / name
            seen = fly(out, args.config, **impair)
            run = out / "run"
            m = json.loads((run / "metrics.json").read_text()) \
                if (run / "metrics.json").exists() else {}
            if (run / "trajectory.npz").exists():
                r = load_trajectory(run / "trajectory.npz")
                curves[name] = (r.t, formation_error(r.q_v))
            cut = seen["partition_wall_s"]
            t0 = m.get("t0_unix_s")
            outcome[name] = {
                "exit": seen.get("launch_rc"), "converged_s": m.get("convergence_time_s"),
                "error_at_tf_m": m.get("formation_error_at_tf_m"),
                "min_distance_m": m.get("min_agent_distance_m"),
                "contacts": len(m.get("collisions", [])),
                "neighbour_age_ms": m.get("neighbour_age_ms"),
                "missed_deadline_share": m.get("missed_deadline_share"),
                "partition_from_t0_s": None if cut is None or t0 is None else
                [round(c - t0, 2) for c in cut],
                "dropped_packets_a": seen.get("dropped_a"),
                "cores": {k: round(v / seen["wall_s"], 3) for k, v in seen["cpu_s"].items()}}
    print("formation error (m) from t0, live positions")
    names = list(curves)
    print("   t/s " + "".join(f"{n:>12}" for n in names))
    end = max(t[-1] for t, _ in curves.values()) if curves else 0.0
    for when in np.arange(0.0, end + 1e-9, args.step):
        row = []
        for n in names:
            t, e = curves[n]
            row.append(f"{np.interp(when, t, e):12.3f}" if when <= t[-1] else " " * 12)
        print(f"{when:6.1f} " + "".join(row))
    for n, o in outcome.items():
        print(f"\n{n}: " + json.dumps(o))
    return 0


if __name__ == "__main__":
    sys.exit(main())
