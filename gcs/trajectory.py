"""A run's trajectory, simulated (`gcs sim`) or flown (`gcs launch`): one type, one file.

DIR/trajectory.npz holds `t`, `q` (positions), `v`, `u` (commands), `q_v` (virtual agents),
`h` (avoidance transition), `ids`, `offsets`, `dynamics` (the vehicle model, or "live (mock)"
for a flight); ENU metres and m/s, times in seconds from the formation start. Numpy only: the
launcher writes it without importing the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
# the seed-style figures of a run (`gcs.figures.write_figures`): DIR/<name>.png
FIGURES = ("trajectories_3d", "trajectories_top", "virtual_agents", "velocities",
           "formation_error", "transition")


@dataclass(frozen=True)
class SimResult:
    """A run, sampled at every recorded step. Times in s from the formation start."""

    t: FloatArray  # (T,)
    q: FloatArray  # (T,N,3) true positions (a flight: the reported ones), ENU m
    v: FloatArray  # (T,N,3) true velocities, ENU m/s
    u: FloatArray  # (T,N,3) commanded velocities, ENU m/s
    q_v: FloatArray  # (T,N,3) virtual agents (21)
    h: FloatArray  # (T,N) transition value
    ids: NDArray[np.int64]  # (N,)
    offsets: FloatArray  # (N,3)
    dynamics: str
    q_est: FloatArray | None = None  # (T,N,3) the positions the controllers saw (with noise)
    acting: NDArray[np.bool_] | None = None  # (T,N) avoidance changing the command (sim only)
    lost_at_s: dict[int, float] | None = None  # a mission's agents lost (id -> s since t0)
    mission_flown: list | None = None  # a mission's steps as amended in the run (reassigned)

    @property
    def live(self) -> bool:
        return self.dynamics.startswith("live")


def save_trajectory(r: SimResult, path: Path) -> None:
    np.savez_compressed(path, t=r.t, q=r.q, v=r.v, u=r.u, q_v=r.q_v, h=r.h, ids=r.ids,
                        offsets=r.offsets, dynamics=np.array(r.dynamics))


def load_trajectory(path: Path) -> SimResult:
    """A trajectory.npz as `save_trajectory` wrote it (one without `dynamics`, from before
    it was kept, reads as "unknown")."""
    with np.load(path, allow_pickle=False) as z:
        keys = set(z.files)
        missing = {"t", "q", "v", "u", "q_v", "h", "ids", "offsets"} - keys
        if missing:
            raise ValueError(f"{path}: not a trajectory (missing {', '.join(sorted(missing))})")
        return SimResult(t=z["t"], q=z["q"], v=z["v"], u=z["u"], q_v=z["q_v"], h=z["h"],
                         ids=z["ids"].astype(np.int64), offsets=z["offsets"],
                         dynamics=str(z["dynamics"]) if "dynamics" in keys else "unknown")
