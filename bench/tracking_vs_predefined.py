"""The tracking law against the seed's predefined-time law, same starts, on PX4's response.

    python bench/tracking_vs_predefined.py [CONFIG] [--runs 50] [--noise] [--kf 1.0]
                                           [--freeze S]

CONFIG (default configs/paper_tracking_live.yaml, law tracking) is flown from its own start and
from `--runs` random starts (`gcs.sim.random_starts`, seeds 0..runs-1) twice: as it is, and with
the seed's law (32) at the same t_f and k_f = `--kf` (the best stable gain on PX4's response:
k_f·λ_max ≲ 6 1/s, docs/px4-response.md). Per start and law: the formation error at t_f,
t_f + 0.5 s and its largest value from t_f + 2 s on, contacts (centres closer than the sum of
body radii, or a centre closer than its radius to an obstacle's surface), the command at t = 0
and its largest change per control period. With `--noise` each start gets PX4 SIH-like estimate
noise (seed = start seed) and the error is judged on the reported positions, as a live run is.

Bar of issue 14 (noise off): error ≤ 0.10 m at t_f + 0.5 s and ≤ 0.05 m from t_f + 2 s on,
0 contacts. Starts whose feedforward needs more than the limits allow at this t_f are refused
before take-off by `gcs check` / `gcs launch` (the column "refused"); they are flown here
anyway and counted apart.
"""

from __future__ import annotations

import agents as _threads  # noqa: F401  (before numpy: its BLAS threads, agents/__init__.py)

# isort: split

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.checks import tracking_min_tf  # noqa: E402
from agents.config import FleetConfig, load  # noqa: E402
from gcs.metrics import formation_error  # noqa: E402
from gcs.sim import random_starts, simulate  # noqa: E402
from gcs.simrun import metrics_of  # noqa: E402


def with_starts(cfg: FleetConfig, q: np.ndarray) -> FleetConfig:
    agents = [a.model_copy(update={"start_enu_m": tuple(map(float, p))})
              for a, p in zip(cfg.agents, q, strict=True)]
    return cfg.model_copy(update={"agents": agents})


def as_predefined(cfg: FleetConfig, k_f: float) -> FleetConfig:
    c = cfg.control
    pre = c.predefined.model_copy(update={"k_f": k_f, "tf_s": c.tracking.tf_s})
    return cfg.model_copy(update={"control": c.model_copy(update={"law": "predefined",
                                                                   "predefined": pre})})


def one(args: tuple) -> dict:
    path, seed, law, k_f, noise, freeze = args
    cfg = load(path)
    if freeze is not None:
        rt = cfg.runtime.model_copy(update={"freeze_safe_s": freeze})
        cfg = cfg.model_copy(update={"runtime": rt})
    if seed >= 0:
        cfg = with_starts(cfg, random_starts(cfg, seed))
    min_tf = tracking_min_tf(cfg)[0]
    if law == "predefined":
        cfg = as_predefined(cfg, k_f)
    tf = cfg.control.tf_s
    r = simulate(cfg, noise_seed=(max(seed, 0) if noise else None))
    m = metrics_of(cfg, r)
    q = r.q_est if r.q_est is not None else r.q
    err = formation_error(q + r.offsets[None])
    t = r.t

    def at(x: float) -> float:
        return float(err[min(np.searchsorted(t, x - 1e-9), len(t) - 1)])

    du = np.abs(np.diff(r.u, axis=0)).max() if len(t) > 1 else 0.0
    return {"seed": seed, "law": law, "refused": bool(min_tf > tf + 1e-9), "min_tf": min_tf,
            "e_tf": at(tf), "e_tf05": at(tf + 0.5), "e_tf1": at(tf + 1.0),
            "e_after2": float(err[t >= tf + 2.0 - 1e-9].max()),
            "contacts": len(m["collisions"]), "closest": float(m["min_agent_distance_m"]),
            "clearance": float(m["min_obstacle_clearance_m"] or np.inf),
            "u0": float(np.abs(r.u[0]).max()), "du_max": float(du),
            "accel_max": float(m["max_accel_m_s2"]), "tol": float(m["tolerance_m"])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs/paper_tracking_live.yaml"))
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--kf", type=float, default=1.0)
    ap.add_argument("--noise", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--freeze", type=float, default=None,
                    help="runtime.freeze_safe_s for every run (default: the config's)")
    a = ap.parse_args()
    jobs = [(a.config, s, law, a.kf, a.noise, a.freeze) for s in range(-1, a.runs)
            for law in ("tracking", "predefined")]
    with ProcessPoolExecutor(a.workers) as ex:
        rows = list(ex.map(one, jobs))
    tol = rows[0]["tol"]
    freeze = a.freeze if a.freeze is not None else load(a.config).runtime.freeze_safe_s
    print(f"{a.config}: own start (seed -1) and {a.runs} random starts, noise "
          f"{'on' if a.noise else 'off'}, freeze_safe_s {freeze:g}, judged at tolerance "
          f"{tol:g} m")
    for law in ("tracking", "predefined"):
        mine = [r for r in rows if r["law"] == law]
        rand = [r for r in mine if r["seed"] >= 0]
        ok = [r for r in rand if r["e_tf05"] <= 0.10 and r["e_after2"] <= max(0.05, tol)
              and r["contacts"] == 0]
        ok_feasible = [r for r in ok if not r["refused"]]
        feasible = [r for r in rand if not r["refused"]]
        own = next(r for r in mine if r["seed"] == -1)
        e05 = np.array([r["e_tf05"] for r in rand])
        print(f"\n{law}{f' (k_f = {a.kf:g})' if law == 'predefined' else ''}")
        print(f"  own start: error at t_f {own['e_tf']:.4f} m, t_f+0.5 {own['e_tf05']:.4f}, "
              f"t_f+1 {own['e_tf1']:.4f}, max from t_f+2 {own['e_after2']:.4f}; contacts "
              f"{own['contacts']}; closest {own['closest']:.3f} m, clearance "
              f"{own['clearance']:.3f} m; |u(0)| {own['u0']:.2g} m/s; largest change per "
              f"step {own['du_max']:.3f} m/s; accel max {own['accel_max']:.1f} m/s²")
        print(f"  random starts meeting the bar: {len(ok)}/{len(rand)} "
              f"({len(ok_feasible)}/{len(feasible)} of those the limits allow at this t_f)")
        print(f"  error at t_f+0.5 s p50 / p95 / max: {np.percentile(e05, 50):.4f} / "
              f"{np.percentile(e05, 95):.4f} / {e05.max():.4f} m; runs with contacts: "
              f"{sum(r['contacts'] > 0 for r in rand)}; closest pair "
              f"{min(r['closest'] for r in rand):.3f} m; clearance "
              f"{min(r['clearance'] for r in rand):.3f} m")
        bad = [r for r in rand if r not in ok]
        for r in bad[:12]:
            print(f"    seed {r['seed']}: refused={r['refused']} (min t_f {r['min_tf']:.2f} s), "
                  f"e(t_f+0.5) {r['e_tf05']:.3f}, max after t_f+2 {r['e_after2']:.3f}, "
                  f"contacts {r['contacts']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
