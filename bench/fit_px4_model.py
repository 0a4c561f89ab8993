"""Replay real PX4 SITL velocity steps through the mock's dynamics models and report the fit.

    python bench/fit_px4_model.py                  # RMS per model, file and axis
    python bench/fit_px4_model.py --refit          # also refit px4's plant (tau_accel_s,
                                                   # drag_1_s) on file A, score on held-out B
    python bench/fit_px4_model.py --refit --refit-params kp_xy_1_s,ki_xy_1_s2,kd_xy,tau_accel_s
    python bench/fit_px4_model.py --plot fit.png   # measured against the models, per axis

The reference CSVs (``px4-sih-velocity-steps*.csv``, NED) are read from ``--ref``, else from
beside the repository (``<repo>/../shared/reference``), else from ``$FLEET_REFERENCE_DIR``.
Only the offboard velocity phases are replayed: from the first ``hold0`` sample (offboard engaged;
``ob_pre`` is the setpoint pre-stream before the mode switch, still in AUTO) up to, not
including, ``land``, as one continuous segment per file. Each model starts at the measured
velocity of the first sample and is stepped with the recorded command held (zero-order hold)
from one sample to the next; its velocity is compared with PX4's estimate at every sample.
"""

from __future__ import annotations

import agents as _threads  # noqa: F401  (before numpy: its BLAS threads, agents/__init__.py)

# isort: split

import argparse
import os
import sys
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl_mock.dynamics import (
    DynamicsModel,
    FirstOrderVelocity,
    Px4VelocityModel,
    simulate,
)

FILES = ("px4-sih-velocity-steps.csv", "px4-sih-velocity-steps-run-b.csv")
AXES = ("north", "east", "up")
ENU_COLUMN = {"north": 1, "east": 0, "up": 2}
FIRST_PHASE, END_PHASE = "hold0", "land"
# PX4's gains (MPC_XY_VEL_P_ACC, _I_ACC, _D_ACC) are parameters we know; the plant is what we fit.
REFIT_PARAMS = ("tau_accel_s", "drag_1_s")
Z_PARAMS = ("tau_z_s", "dead_time_z_s")


@dataclass(frozen=True)
class Segment:
    """One file's offboard segment, converted to ENU.

    t_s (T,) PX4 time since boot; cmd_enu_m_s and vel_enu_m_s (T, 3) commanded and estimated
    velocity, m/s, ENU.
    """

    name: str
    t_s: NDArray[np.float64]
    cmd_enu_m_s: NDArray[np.float64]
    vel_enu_m_s: NDArray[np.float64]


def reference_dir(cli: str | None) -> Path:
    """The directory holding the reference CSVs: --ref, beside the repo, $FLEET_REFERENCE_DIR."""
    if cli:
        return Path(cli)
    beside = Path(__file__).resolve().parents[2] / "shared" / "reference"
    env = os.environ.get("FLEET_REFERENCE_DIR")
    if env and not all((beside / f).is_file() for f in FILES):
        return Path(env)
    return beside


def load_segment(path: Path) -> Segment:
    """The offboard segment of one reference CSV (NED columns), in ENU."""
    d = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8")
    phase = d["phase"]
    i0 = int(np.flatnonzero(phase == FIRST_PHASE)[0])
    i1 = int(np.flatnonzero(phase == END_PHASE)[0])
    d = d[i0:i1]
    cmd = np.column_stack([d["cmd_ve"], d["cmd_vn"], -d["cmd_vd"]]).astype(np.float64)
    vel = np.column_stack([d["ve"], d["vn"], -d["vd"]]).astype(np.float64)
    return Segment(path.name, d["t_s"].astype(np.float64), cmd, vel)


def replay(model: DynamicsModel, seg: Segment) -> NDArray[np.float64]:
    """The model's velocity (T, 3) m/s ENU at the segment's sample times."""
    state = model.init(np.zeros((1, 3)), seg.vel_enu_m_s[:1])
    _, vel = simulate(model, state, seg.cmd_enu_m_s[:-1, None, :], np.diff(seg.t_s))
    return vel[:, 0, :]


def rms_per_axis(sim: NDArray, seg: Segment) -> dict[str, float]:
    """RMS (m/s) of simulated minus measured velocity per axis name."""
    err = sim - seg.vel_enu_m_s
    return {ax: float(np.sqrt(np.mean(err[:, ENU_COLUMN[ax]] ** 2))) for ax in AXES}


def noise_floor(seg: Segment) -> dict[str, float]:
    """RMS (m/s) of the measured velocity on axes commanded 0 for the whole segment, else NaN.

    No model driven by the command can follow the estimator's drift there, so this is a floor.
    """
    out = {}
    for ax in AXES:
        c = ENU_COLUMN[ax]
        quiet = not np.any(seg.cmd_enu_m_s[:, c])
        out[ax] = float(np.sqrt(np.mean(seg.vel_enu_m_s[:, c] ** 2))) if quiet else float("nan")
    return out


def report(models: dict[str, DynamicsModel], segs: list[Segment]) -> dict[str, dict[str, float]]:
    """Print and return RMS per model/file/axis (plus the horizontal RMS over both axes)."""
    rows: dict[str, dict[str, float]] = {}
    print(f"{'model':<14}{'file':<36}" + "".join(f"{a:>8}" for a in (*AXES, "horiz")))
    for label, model in models.items():
        for seg in segs:
            r = rms_per_axis(replay(model, seg), seg)
            r["horiz"] = float(np.sqrt(0.5 * (r["north"] ** 2 + r["east"] ** 2)))
            rows[f"{label}/{seg.name}"] = r
            print(f"{label:<14}{seg.name:<36}" + "".join(f"{r[a]:8.4f}" for a in r))
    for seg in segs:
        fl = noise_floor(seg)
        print(f"{'(noise floor)':<14}{seg.name:<36}" + "".join(
            f"{fl[a]:8.4f}" if np.isfinite(fl[a]) else f"{'-':>8}" for a in AXES))
    return rows


def refit(base: Px4VelocityModel, train: Segment, params: tuple[str, ...]) -> Px4VelocityModel:
    """Least-squares refit of params on train: residuals on east and north for horizontal
    parameters, on up for the vertical ones (Z_PARAMS)."""
    from scipy.optimize import least_squares

    cols = sorted({2 if p in Z_PARAMS else c for p in params for c in (0, 1)})
    x0 = np.array([getattr(base, p) for p in params], dtype=np.float64)
    lo = np.where(x0 > 0, x0 * 0.2, 0.0)
    hi = np.where(x0 > 0, x0 * 5.0, 1.0)

    def residuals(x: NDArray) -> NDArray:
        model = replace(base, **dict(zip(params, x, strict=True)))
        return (replay(model, train) - train.vel_enu_m_s)[:, cols].ravel()

    fit = least_squares(residuals, x0, bounds=(lo, hi), x_scale=np.maximum(x0, 0.01),
                        diff_step=1e-3, max_nfev=80)
    print(f"refit on {train.name} ({fit.nfev} evaluations: {fit.message})")
    for p, a, b in zip(params, x0, fit.x, strict=True):
        print(f"  {p:<14} {a:8.4f} -> {b:8.4f}")
    return replace(base, **dict(zip(params, fit.x, strict=True)))


def plot(models: dict[str, DynamicsModel], segs: list[Segment], out: Path) -> None:
    """Measured against commanded and each model's velocity, one row per file and axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(segs) * 3, 1, figsize=(14, 6.5 * len(segs)))
    for i, seg in enumerate(segs):
        t = seg.t_s - seg.t_s[0]
        sims = {label: replay(m, seg) for label, m in models.items()}
        for j, ax_name in enumerate(AXES):
            c = ENU_COLUMN[ax_name]
            ax = axes[3 * i + j]
            ax.plot(t, seg.cmd_enu_m_s[:, c], "k--", lw=1, label="command")
            ax.plot(t, seg.vel_enu_m_s[:, c], "b", lw=1, label="PX4 SIH (estimate)")
            for label, sim in sims.items():
                ax.plot(t, sim[:, c], lw=1, label=label)
            ax.set_ylabel(f"v_{ax_name} m/s")
            ax.set_title(f"{seg.name}: {ax_name}", fontsize=9)
            ax.grid(True)
    axes[0].legend(fontsize=8, loc="upper left", ncol=len(models) + 2)
    axes[-1].set_xlabel(f"s since {FIRST_PHASE}")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    print(f"wrote {out}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ref", help="directory with the reference CSVs")
    parser.add_argument("--refit", action="store_true",
                        help="refit px4 parameters on file A, score on held-out file B")
    parser.add_argument("--refit-params", default=",".join(REFIT_PARAMS),
                        help="comma-separated Px4VelocityModel fields to refit "
                             "(default: %(default)s)")
    parser.add_argument("--plot", metavar="OUT.png", help="write measured vs model plot")
    args = parser.parse_args(argv)

    ref = reference_dir(args.ref)
    missing = [f for f in FILES if not (ref / f).is_file()]
    if missing:
        print(f"reference data not found in {ref}: {', '.join(missing)}", file=sys.stderr)
        return 2
    segs = [load_segment(ref / f) for f in FILES]
    px4 = Px4VelocityModel()
    models: dict[str, DynamicsModel] = {
        "px4": px4,
        "px4 kd*a": replace(px4, kd_acts_on="accel"),  # the D term on thrust accel, not v'
        "first-order": FirstOrderVelocity(),
    }
    print("RMS of simulated minus measured velocity, m/s (ENU axes; horiz = sqrt(mean(n², e²)))")
    rows = report(models, segs)
    if args.refit:
        params = tuple(p.strip() for p in args.refit_params.split(",") if p.strip())
        fitted = refit(px4, segs[0], params)
        rows |= report({"px4-refit": fitted}, segs)
        for ax in ("north", "east", "horiz", "up"):
            a, b = rows[f"px4/{FILES[1]}"][ax], rows[f"px4-refit/{FILES[1]}"][ax]
            print(f"held-out {FILES[1]} {ax}: defaults {a:.4f}, refit {b:.4f} ({b - a:+.4f})")
        models["px4-refit"] = fitted
        print("px4 defaults:", {f.name: getattr(px4, f.name) for f in fields(px4) if f.init})
    if args.plot:
        plot(models, segs, Path(args.plot))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
