"""The live terminal view of a flying fleet, and the summary table at the end (rich)."""

from __future__ import annotations

import time

import numpy as np
from rich.console import Console
from rich.live import Live
from rich.table import Table

from agents.config import FleetConfig
from gcs.ground import Ground


def fleet_table(cfg: FleetConfig, ground: Ground, t0: float | None) -> Table:
    with ground.lock:
        status = {i: dict(ground.status.get(i, {})) for i in cfg.ids}
    beacons = ground.beacons
    err = None
    if len(beacons) == len(cfg.ids):
        qv = np.array([beacons[i].pos_enu_m for i in cfg.ids]) + cfg.offsets_enu_m()
        err = float(np.linalg.norm(qv - qv.mean(axis=0), axis=1).max())
    title = f"fleet {cfg.fleet.name}"
    if t0 is not None:
        title += f"   t − t0 = {time.time() - t0:6.1f} s"
    if err is not None:
        title += f"   formation error {err:.3f} m"
    t = Table(title=title)
    for col in ("agent", "state", "mode", "armed", "position ENU (m)", "neighbours",
                "avoiding", "note"):
        t.add_column(col)
    for i in cfg.ids:
        s = status[i]
        ages = s.get("neighbour_age_s") or {}
        fresh = sum(1 for a in ages.values() if a is not None and a < cfg.bus.neighbour_timeout_s)
        pos = s.get("pos_enu_m")
        t.add_row(str(i), s.get("state", "—"), s.get("mode", ""),
                  "yes" if s.get("armed") else "no",
                  "—" if not pos else "[" + ", ".join(f"{x:6.2f}" for x in pos) + "]",
                  f"{fresh}/{len(ages)}", "yes" if (s.get("h") or 0) > 0 else "",
                  ("paused " if s.get("paused") else "") + (s.get("reason") or ""))
    return t


class LiveView:
    """Redraws the fleet table a few times a second while the mission runs."""

    def __init__(self, cfg: FleetConfig):
        self.cfg = cfg
        self.live = Live(console=Console(stderr=True), refresh_per_second=4, transient=False)
        self._last = 0.0

    def __enter__(self) -> LiveView:
        self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.live.__exit__(*exc)

    def __call__(self, ground: Ground, t0: float | None) -> None:
        now = time.monotonic()
        if now - self._last >= 0.25:
            self._last = now
            self.live.update(fleet_table(self.cfg, ground, t0))
