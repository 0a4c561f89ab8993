"""What the seed's predefined-time law does on PX4's velocity response: a gain and t_f scan.

    python bench/px4_gain_scan.py [--config configs/paper_predefined.yaml] [--rate 50]

Runs the config without obstacles (the formation law alone, as the PX4 SIH flights of
docs/px4-response.md) on the `px4` vehicle model at the given control rate, for k_f in a
range and t_f in {4, 20}, and prints the formation error at t_f, the final error after
t_f + 4 s, the convergence time (tolerance 0.05 m) and the largest commanded speed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from agents.config import parse
from gcs.sim import simulate
from gcs.simrun import metrics_of

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=str(ROOT / "configs/paper_predefined.yaml"))
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--dynamics", default="px4")
    ap.add_argument("--kf", type=float, nargs="+", default=[20, 10, 5, 2, 1, 0.5])
    ap.add_argument("--tf", type=float, nargs="+", default=[4.0, 20.0])
    args = ap.parse_args()
    data = yaml.safe_load(Path(args.config).read_text())
    data["obstacles"] = []
    data["control"]["sensing_range_m"] = 0.01
    data["control"]["rate_hz"] = args.rate
    data["simulation"]["dt_s"] = min(0.005, 1.0 / args.rate)
    print(f"{args.dynamics} dynamics, {args.rate:g} Hz control, no obstacles")
    print(f"{'t_f s':>6} {'k_f':>6} {'err@t_f m':>10} {'err end m':>10} {'conv s':>8}"
          f" {'max |u| m/s':>12} {'final z m':>10}")
    for tf in args.tf:
        for kf in args.kf:
            data["control"]["predefined"] = {"k_f": kf, "tf_s": tf}
            cfg = parse(data)
            r = simulate(cfg, dynamics=args.dynamics, duration_s=tf + 4.0)
            m = metrics_of(cfg, r)
            conv = m["convergence_time_s"]
            print(f"{tf:>6g} {kf:>6g} {m['formation_error_at_tf_m']:>10.3f} "
                  f"{m['formation_error_final_m']:>10.3f} "
                  f"{conv if conv is not None else float('nan'):>8.2f} {m['max_speed_m_s']:>12.2f}"
                  f" {m['consensus_point_m'][2]:>10.2f}")


if __name__ == "__main__":
    main()
