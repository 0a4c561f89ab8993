"""The dashboard's CPU and its lag behind the fleet at 7, 50 and 100 drones.

    python bench/dashboard_load.py [--sizes 7 50 100] [--seconds 20] [--rate 50]

For each size: a Zenoh router here; a publisher process standing in for N agents (each drone's
88-byte beacon at `--rate` Hz, moving on a circle, every field filled); and `gcs dashboard` as
its own process, recording to a temporary run.rrd. Prints per size the dashboard's CPU (share
of one core, psutil, over the steady part of the run), its lag behind the newest beacon when it
logs (p50, p99: the tick period is 100 ms, so ~50 ms is the floor), beacons and rows logged, and
the .rrd's size per minute.
"""

from __future__ import annotations

import agents as _threads  # noqa: F401  (before numpy: its BLAS threads, agents/__init__.py)

# isort: split

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil
import yaml

ROOT = Path(__file__).resolve().parents[1]


def fleet_yaml(n: int, name: str) -> dict:
    side = int(np.ceil(np.sqrt(n)))
    agents = []
    for k in range(n):
        x, y = 3.0 * (k % side), 3.0 * (k // side)
        agents.append({"id": k + 1, "start_enu_m": [x, y, 2.0],
                       "offset_enu_m": [-x * 0.5, -y * 0.5, 0.0]})
    edges = [[k + 1, (k + 1) % n + 1] for k in range(n)]
    edges += [[k + 1, (k + side) % n + 1] for k in range(0, n, 3) if (k + side) % n != k]
    seen, uniq = set(), []
    for a, b in edges:
        key = (min(a, b), max(a, b))
        if a != b and key not in seen:
            seen.add(key)
            uniq.append([a, b])
    return {"version": 1, "fleet": {"name": name, "datum": {"lat_deg": 47.397742,
                                                           "lon_deg": 8.545594, "alt_m": 488.0}},
            "agents": agents, "graph": {"edges": uniq},
            "control": {"law": "predefined", "predefined": {"k_f": 0.5, "tf_s": 20.0},
                        "finite": {"k": 0.3}, "rate_hz": 50,
                        "agent_ellipsoid": {"a_m": 0.3, "b_m": 0.3, "c_m": 0.6, "security": 1.0},
                        "velocity_limits": {"max_horizontal_m_s": 3.0, "max_up_m_s": 2.0,
                                            "max_down_m_s": 1.0}},
            "simulation": {"dt_s": 0.01, "duration_s": 30.0, "dynamics": "ideal"},
            # the stand-ins publish single unsealed beacons (agents/beaconseal.py): the
            # dashboard's own cost, without the check of seals (one per payload, ~0.1 ms)
            "bus": {"insecure": True}}


def publish(n: int, endpoint: str, fleet: str, seconds: float, rate: float) -> None:
    """Stand-in agents: n beacons per period, until `seconds` have passed."""
    from agents.wire import Lifecycle, StateBeacon, encode_state, state_key
    from gcs.ground import session

    zs = session(mode="client", connect=[endpoint])
    pubs = [zs.declare_publisher(state_key(fleet, k + 1)) for k in range(n)]
    side = int(np.ceil(np.sqrt(n)))
    base = np.array([[3.0 * (k % side), 3.0 * (k // side), 2.0] for k in range(n)])
    period, seq = 1.0 / rate, 0
    end = time.monotonic() + seconds
    nxt = time.monotonic()
    while time.monotonic() < end:
        seq += 1
        now = time.time()
        a = 0.5 * now
        for k, pub in enumerate(pubs):
            p = base[k] + [np.cos(a + k), np.sin(a + k), 0.1 * np.sin(a)]
            v = np.array([-0.5 * np.sin(a + k), 0.5 * np.cos(a + k), 0.0])
            pub.put(encode_state(StateBeacon(
                k + 1, seq, now, Lifecycle.FORMATION, p, v, p, 1 if k % 7 == 0 else 0, v,
                0.5 if k % 7 == 0 else 0.0, 0.012, 0)))
        nxt += period
        time.sleep(max(0.0, nxt - time.monotonic()))
    zs.close()


def run(n: int, seconds: float, rate: float) -> dict:
    from gcs.ground import free_tcp_port, session

    tmp = Path(tempfile.mkdtemp(prefix=f"dash{n}-"))
    name = f"bench-dash-{n}"
    cfg = tmp / "fleet.yaml"
    cfg.write_text(yaml.safe_dump(fleet_yaml(n, name), sort_keys=False))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = session(mode="router", listen=[endpoint])
    dash = subprocess.Popen([sys.executable, "-m", "gcs", "dashboard", str(cfg), "--connect",
                             endpoint, "--rrd", str(tmp / "run.rrd"), "--duration",
                             str(seconds + 1.0)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    time.sleep(1.5)
    pub = subprocess.Popen([sys.executable, __file__, "--publish", str(n), "--connect", endpoint,
                            "--fleet", name, "--seconds", str(seconds), "--rate", str(rate)],
                           cwd=ROOT)
    ps = psutil.Process(dash.pid)
    time.sleep(min(5.0, seconds / 4))
    c0, w0 = sum(ps.cpu_times()[:2]), time.monotonic()
    time.sleep(seconds * 0.6)
    cpu = (sum(ps.cpu_times()[:2]) - c0) / (time.monotonic() - w0)
    pub.wait()
    out, _ = dash.communicate(timeout=60)
    router.close()
    stats = next(json.loads(line.split(" ", 1)[1]) for line in out.splitlines()
                 if line.startswith("DASHBOARD_STATS "))
    size = (tmp / "run.rrd").stat().st_size
    return {"drones": n, "cpu_core": cpu, **stats,
            "rrd_mb_per_min": size / 1e6 / (seconds / 60.0)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[7, 50, 100])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--publish", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--connect", help=argparse.SUPPRESS)
    ap.add_argument("--fleet", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.publish:
        publish(args.publish, args.connect, args.fleet, args.seconds, args.rate)
        return
    print(f"{'drones':>6} {'CPU (core)':>10} {'lag p50':>8} {'lag p99':>8} {'beacons':>8} "
          f"{'rows':>6} {'rrd MB/min':>10}")
    for n in args.sizes:
        r = run(n, args.seconds, args.rate)
        print(f"{r['drones']:>6} {r['cpu_core']:>10.0%} {r['lag_p50_ms']:>6.0f}ms "
              f"{r['lag_p99_ms']:>6.0f}ms {r['beacons']:>8} {r['rows']:>6} "
              f"{r['rrd_mb_per_min']:>10.1f}", flush=True)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
