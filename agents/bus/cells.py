"""What an agent host hears: its drones' graph neighbours by id, and whatever flies near them by
a spatial cell in the beacon's key, so that traffic grows with the fleet, not with its square.

- **Cells.** Space (the fleet's ENU frame) is cut into cubes of side `cell_m`; a cell is named
  by its integer coordinates, ``<ix>_<iy>_<iz>`` (`cell_chunk`). A host publishes its beacons
  in one batch per cell, under that cell's key (`agents.wire.batch_key`).
- **What a host subscribes to.** The cells that meet the cube of half-side `reach_m` about
  each of its drones (`cells_near`), and, by id, each graph neighbour of its drones that runs
  on another host (`BusScope.neighbours`). Its drones whose neighbours run elsewhere are also
  published by id (`BusScope.shared`). Every drone within `reach_m` of one of the host's
  drones is then heard, however far its cell's centre.
- **reach_m** (`default_reach_m`): the sensing range, plus what two drones close at their
  speed bound over the time a silent drone's velocity is carried on and the look-ahead (so
  that the stale-data guard never counts a drone that merely flew out of hearing), plus
  HANDOVER_MARGIN_M for the moment a new subscription takes to reach the routers.
- **Hand-over.** A drone that crosses into a new cell is published in its old cell too for
  HANDOVER_S: a host that hears the old cell and does not want the new one then hears where
  the drone went and forgets it (`ZenohHost` drops it: it is farther than `reach_m` from
  every drone of that host), instead of keeping a stale phantom where it was last heard. A
  host keeps a cell it no longer wants subscribed for CELL_LINGER_S, so that a drone that
  wavers at a boundary does not make it subscribe and unsubscribe every period. A host
  subscribes to a cell it newly wants before it drops any.
- A drone that falls silent where a host still hears its cell stays an obstacle there, as
  before (`agents.formation._others`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

HANDOVER_S = 0.5  # a drone is published in the cell it left for this long
HANDOVER_MARGIN_M = 1.0  # room for a new subscription to reach the routers
CELL_LINGER_S = 2.0  # a cell no longer wanted stays subscribed this long

Cell = tuple[int, int, int]


DEFAULT_CELL_M = 10.0  # a host given no scope (tools, tests): `default_reach_m` of most fleets


@dataclass(frozen=True)
class BusScope:
    """What one agent host hears and publishes beyond its own drones."""

    cell_m: float = DEFAULT_CELL_M  # the side of a cell
    reach_m: float = DEFAULT_CELL_M  # every drone this near one of the host's drones is heard
    neighbours: frozenset[int] = frozenset()  # graph neighbours of its drones on other hosts
    shared: frozenset[int] = frozenset()  # its drones with a graph neighbour on another host
    hear_all: bool = True  # hear every beacon of the fleet (`bus.hear_all`); cells unused


def cell_of(pos: np.ndarray, cell_m: float) -> Cell | None:
    """The cell holding `pos`, None for a position that is not finite."""
    if not np.all(np.isfinite(pos)):
        return None
    return (math.floor(pos[0] / cell_m), math.floor(pos[1] / cell_m),
            math.floor(pos[2] / cell_m))


def cell_chunk(cell: Cell) -> str:
    return f"{cell[0]}_{cell[1]}_{cell[2]}"


def cells_near(positions: Iterable[np.ndarray], reach_m: float, cell_m: float) -> set[Cell]:
    """The cells that meet the cube of half-side `reach_m` about any of `positions`."""
    out: set[Cell] = set()
    for p in positions:
        if not np.all(np.isfinite(p)):
            continue
        lo = np.floor((p - reach_m) / cell_m).astype(int)
        hi = np.floor((p + reach_m) / cell_m).astype(int)
        out.update((x, y, z) for x in range(lo[0], hi[0] + 1)
                   for y in range(lo[1], hi[1] + 1) for z in range(lo[2], hi[2] + 1))
    return out


def default_reach_m(cfg) -> float:
    """`reach_m` for a fleet file (see the module's docstring)."""
    from agents.assemble import control_params
    from agents.formation import SILENT_DRIFT_S, speed_bound_of

    params = control_params(cfg)
    return (params.sensing_range_m + 2.0 * speed_bound_of(params) *
            (SILENT_DRIFT_S + params.lookahead_s) + HANDOVER_MARGIN_M)


def scope_of(cfg, ids: Iterable[int]) -> BusScope:
    """The scope of an agent host of `ids` in the fleet of `cfg`."""
    from agents.assemble import graph_csr

    local = {int(i) for i in ids}
    adj = graph_csr(cfg)
    remote: set[int] = set()
    shared: set[int] = set()
    for aid in local:
        row = cfg.index_of(aid)
        others = {cfg.ids[j] for j in adj.indices[adj.indptr[row]:adj.indptr[row + 1]]} - local
        remote |= others
        if others:
            shared.add(aid)
    reach = max(cfg.bus.reach_m or 0.0, default_reach_m(cfg))
    return BusScope(cell_m=reach, reach_m=reach, neighbours=frozenset(remote),
                    shared=frozenset(shared), hear_all=cfg.bus.hear_all)


class CellBook:
    """An agent host's cells: where each of its agents is and which cell it has just left
    (`moved`, `puts`: under the host's lock), the cells it wants and those it subscribes to
    (`update`: the publisher thread), and whom it forgets (`forgets`: Zenoh's callbacks)."""

    def __init__(self, fleet: str, scope: BusScope) -> None:
        self.fleet, self.scope = fleet, scope
        self.cell: dict[int, Cell | None] = {}
        self.left: dict[int, tuple[Cell, float]] = {}  # the cell left, published until when
        self.pos: dict[int, np.ndarray] = {}
        self.wanted: frozenset[Cell] = frozenset()
        self.subs: dict[Cell, list] = {}  # cell -> [its subscriber, unwanted since or None]
        self.subscribed = 0  # cells ever subscribed to

    def moved(self, aid: int, pos: np.ndarray, now_m: float) -> None:
        cell = cell_of(pos, self.scope.cell_m)
        was = self.cell.get(aid)
        if was != cell:
            if was is not None:
                self.left[aid] = (was, now_m + HANDOVER_S)
            self.cell[aid] = cell
        self.pos[aid] = pos

    def puts(self, batch: dict[int, bytes], now_m: float) -> list[tuple[str, bytes]]:
        """(key, payload) of this period's beacons: a batch per cell (an agent that has just
        left a cell in that one too), and each shared agent's own."""
        from agents.wire import batch_key, state_key

        by_cell: dict[Cell | None, list[int]] = {}
        for aid in sorted(batch):
            by_cell.setdefault(self.cell.get(aid), []).append(aid)
            left = self.left.get(aid)
            if left is not None:
                if left[1] > now_m:
                    by_cell.setdefault(left[0], []).append(aid)
                else:
                    del self.left[aid]
        out = [(batch_key(self.fleet, ids, "nan" if cell is None else cell_chunk(cell)),
                b"".join(batch[a] for a in ids)) for cell, ids in by_cell.items()]
        return out + [(state_key(self.fleet, a), batch[a]) for a in batch
                      if a in self.scope.shared]

    def update(self, positions: list[np.ndarray], subscribe, now_m: float) -> None:
        """Subscribe (`subscribe(cell)` returns the subscriber) to every cell wanted near
        `positions` before dropping any; drop a cell unwanted for CELL_LINGER_S."""
        wanted = frozenset(cells_near(positions, self.scope.reach_m, self.scope.cell_m))
        for cell in wanted:
            got = self.subs.get(cell)
            if got is None:
                self.subs[cell] = [subscribe(cell), None]
                self.subscribed += 1
            else:
                got[1] = None
        self.wanted = wanted  # from now on, a beacon from beyond these is forgotten
        for cell, got in list(self.subs.items()):
            if cell in wanted:
                continue
            if got[1] is None:
                got[1] = now_m
            elif now_m - got[1] >= CELL_LINGER_S:
                got[0].undeclare()
                del self.subs[cell]

    def forgets(self, aid: int, pos: np.ndarray) -> bool:
        """A beacon heard by its cell, from a drone now beyond every cell this host wants
        (it has just flown out of reach: `HANDOVER_S`), and not a graph neighbour."""
        return not self.scope.hear_all and aid not in self.scope.neighbours and \
            cell_of(pos, self.scope.cell_m) not in self.wanted
