"""PX4 SIH-like estimate errors: what a client sees is the truth plus a slow, seeded error.

PX4 SIH's simulated GPS makes its position estimate wander about the truth by 0.1–0.2 m (std)
horizontally and 0.2–0.6 m vertically (docs/px4-response.md, measured). PX4 controls its
*estimate*, so a vehicle commanded still drifts by its velocity estimate's error. Modelled as
first-order Gauss–Markov processes per axis, vectorised over vehicles, driven by a seeded
`numpy.random.Generator`: deterministic for a seed and a tick sequence. Pure numpy.

The velocity error's size and the position error's time constant are calibrated on what the
formation sees: `configs/px4_sitl.yaml` flown on 7 PX4 SIH instances is 0.236 and 0.251 m off at
t_f (reported positions) and holds 0.3 m from 17.0 and 19.5 s (two runs, docs/px4-sitl.md). The
offline simulator with this model (`gcs sim --noise-seed S`) gives a median of 0.22 m at t_f and
17.1 s over 10 seeds; with 0.2 m/s and 5 s (the first guess) the formation never held 0.3 m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass
class EstimateNoise:
    n: int
    seed: int = 0
    pos_std_m: tuple[float, float, float] = (0.15, 0.15, 0.4)
    vel_std_m_s: tuple[float, float, float] = (0.1, 0.1, 0.05)
    pos_tau_s: float = 25.0
    vel_tau_s: float = 2.0
    pos_err: FloatArray = field(init=False)
    vel_err: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.pos_err = self.rng.normal(size=(self.n, 3)) * np.array(self.pos_std_m)
        self.vel_err = self.rng.normal(size=(self.n, 3)) * np.array(self.vel_std_m_s)

    def step(self, dt_s: float) -> None:
        """Advance the errors by dt_s (exact discretisation of the Gauss–Markov process)."""
        for err, std, tau in ((self.pos_err, self.pos_std_m, self.pos_tau_s),
                              (self.vel_err, self.vel_std_m_s, self.vel_tau_s)):
            a = np.exp(-dt_s / tau)
            err *= a
            err += np.sqrt(1.0 - a * a) * np.array(std) * self.rng.normal(size=err.shape)
