"""What an agent host hears: its drones' graph neighbours by id, whatever flies near them by a
spatial cell in the beacon's key, and everyone else once a second.

- **Cells.** Space (the fleet's ENU frame) is cut into cubes of side `cell_m`, centred on the
  multiples of `cell_m` (a fleet smaller than a cell about the datum is in one cell, and each
  host publishes one batch a period). A cell is named by its size and integer coordinates,
  ``10m_<ix>_<iy>_<iz>`` (`cell_chunk`): hosts whose fleet files give different sizes do not
  mistake each other's cells. A host publishes its beacons in one batch per cell, every
  period, under that cell's key (`agents.wire.batch_key`).
- **What a host hears every period.** The cells that meet the cube of half-side `reach_m`
  about each of its drones (`cells_near`: every drone within `reach_m` of one of them, however
  far its cell's centre), and, by id, each graph neighbour of its drones that runs on another
  host (`BusScope.neighbours`: their hosts also publish them on `agents.wire.neighbour_key`)
  while it may be out of the cells' reach. A host subscribes to a cell it newly wants before
  it drops any, and keeps one it no longer wants for CELL_LINGER_S, so that a drone wavering
  at a boundary does not make it subscribe and unsubscribe every period. A host that runs
  every drone of the fleet subscribes to nothing: nobody else flies.
- **The roster, once a second.** Every host also publishes all its drones' beacons every
  ROSTER_S on one fleet-wide key (``.../states/roster``), and every host hears every roster.
  So a drone that flew out of a host's reach (or out of hearing during a partition) is known
  where it is to within a second, not kept as a phantom where it was last heard; a drone
  whose agent died is known to everyone where it was within a second of its death (its
  vehicle then holds); a drone on a lower layer is known to one that lands above it. Far
  drones cost the controller nothing (it senses within its range only). This is the one
  traffic that grows as N² across the fleet: one beacon per drone per second to each host.
- **A neighbour heard by its cell** is not heard by id as well (it would come twice): once it
  has been heard by its cell within ID_FRESH_S and lies ID_OFF_M deep in the cubes about the
  host's drones, its id subscription is dropped; it is taken again as soon as it is less than
  ID_ON_M deep or not heard by its cell for ID_FRESH_S. ID_ON_M is what two drones close at
  their speed bound while a subscription takes RESUBSCRIBE_S to reach the routers, on data
  ID_FRESH_S old, checked every UPDATE_S. A neighbour late this way only pauses the
  formation (it waits for it).
- **reach_m** (`default_reach_m`) is the largest of what the controller looks at about
  another drone: the sensing range plus what two drones close at their speed bound over the
  1 s a silent drone's velocity is carried on and the look-ahead (what the stale-data guard
  counts as near), and what `runtime.freeze_safe_s` cuts closing speeds toward; plus
  HANDOVER_MARGIN_M. A drone that enters a host's cubes is then at least
  (reach_m − sensing range) / (2 × speed bound) ≈ 1 s of closing away from anything the
  controller acts on: the time a new subscription has to reach the routers.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

HANDOVER_MARGIN_M = 1.0  # room beyond what the controller looks at
CELL_LINGER_S = 2.0  # a cell no longer wanted stays subscribed this long
ID_FRESH_S = 0.2  # a neighbour heard by its cell this recently may go without its id
RESUBSCRIBE_S = 0.5  # what a new subscription may take to reach the routers
ROSTER_S = 1.0  # every host's whole roster of beacons, to every host
DEFAULT_CELL_M = 10.0  # a host given no scope (tools, tests)
ROSTER = "roster"  # the cell chunk of the roster's key
# the cell chunk of a host's every beacon, every period, for the observers (the ground, the
# dashboard, hosts that hear all): one payload, so one seal to check, per host per period
ALL = "all"

Cell = tuple[int, int, int]


@dataclass(frozen=True)
class BusScope:
    """What one agent host hears and publishes beyond its own drones."""

    cell_m: float = DEFAULT_CELL_M  # the side of a cell
    reach_m: float = DEFAULT_CELL_M  # every drone this near one of the host's drones is heard
    neighbours: frozenset[int] = frozenset()  # graph neighbours of its drones on other hosts
    shared: frozenset[int] = frozenset()  # its drones with a graph neighbour on another host
    hear_all: bool = True  # hear every beacon of the fleet (`bus.hear_all`); cells unused
    speed_m_s: float = 12.0  # the drones' speed bound (PX4's most, unless the limits say)
    alone: bool = False  # the host runs every drone of the fleet

    @property
    def id_on_m(self) -> float:
        """A neighbour less deep than this in the host's cubes is heard by id too."""
        return 2.0 * self.speed_m_s * (RESUBSCRIBE_S + ID_FRESH_S + UPDATE_S)

    @property
    def id_off_m(self) -> float:
        return self.id_on_m + 1.0


def _floor_cells(x: np.ndarray, cell_m: float) -> np.ndarray:
    return np.floor(np.asarray(x, float) / cell_m + 0.5).astype(np.int64)


def cell_of(pos: np.ndarray, cell_m: float) -> Cell | None:
    """The cell holding `pos`, None for a position that is not finite (plain Python: once per
    beacon, where numpy's call overhead is most of the cost)."""
    x, y, z = (float(v) for v in pos)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return None
    return (math.floor(x / cell_m + 0.5), math.floor(y / cell_m + 0.5),
            math.floor(z / cell_m + 0.5))


def cell_chunk(cell: Cell, cell_m: float) -> str:
    return f"{cell_m:g}m_{cell[0]}_{cell[1]}_{cell[2]}"


def boxes(positions: np.ndarray, reach_m: float, cell_m: float) -> np.ndarray:
    """(N,6) the lowest and highest cell coordinates that the cube of half-side `reach_m`
    about each position meets (rows of a non-finite position: zeros, flagged by `finite`)."""
    p = np.asarray(positions, float).reshape(-1, 3)
    p = np.where(np.isfinite(p), p, 0.0)
    return np.hstack([_floor_cells(p - reach_m, cell_m), _floor_cells(p + reach_m, cell_m)])


def cells_near(positions: Iterable[np.ndarray], reach_m: float, cell_m: float) -> set[Cell]:
    """The cells that meet the cube of half-side `reach_m` about any of `positions`."""
    pos = [p for p in positions if np.all(np.isfinite(p))]
    out: set[Cell] = set()
    if not pos:
        return out
    for b in boxes(np.array(pos), reach_m, cell_m).tolist():
        out.update((x, y, z) for x in range(b[0], b[3] + 1)
                   for y in range(b[1], b[4] + 1) for z in range(b[2], b[5] + 1))
    return out


def _speed_bound(cfg) -> float:
    """The fastest any command can be along any axis (m/s)."""
    from agents.assemble import control_params

    lim = control_params(cfg).limits
    along = lim.speed_bound(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0, 0, -1.0]]))
    return float(min(np.max(along), 12.0))


def default_reach_m(cfg) -> float:
    """`reach_m` for a fleet file (see the module's docstring)."""
    from agents.assemble import control_params
    from agents.formation import SILENT_DRIFT_S

    params = control_params(cfg)
    v = _speed_bound(cfg)
    looked_at = params.sensing_range_m + 2.0 * v * (SILENT_DRIFT_S + params.lookahead_s)
    frozen = 2.0 * v * cfg.runtime.freeze_safe_s + 2.0 * max(a.body_radius_m for a in cfg.agents)
    return max(looked_at, frozen) + HANDOVER_MARGIN_M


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
                    shared=frozenset(shared), hear_all=cfg.bus.hear_all,
                    speed_m_s=_speed_bound(cfg), alone=local >= set(cfg.ids))


def depth_m(p: np.ndarray, positions: list[np.ndarray], reach_m: float) -> float:
    """How deep `p` lies in the cubes of half-side `reach_m` about `positions` (negative:
    outside them all; -inf: nowhere to be)."""
    if not positions or not np.all(np.isfinite(p)):
        return -math.inf
    cheb = np.abs(np.asarray(positions) - p).max(axis=1)
    cheb = cheb[np.isfinite(cheb)]
    return float(reach_m - cheb.min()) if cheb.size else -math.inf


UPDATE_S = 0.1  # how often a host works out its cells and neighbour ids again


class CellBook:
    """An agent host's cells: where each of its agents is (`moved`, `puts`: under the host's
    lock), the cells and neighbour ids it subscribes to (`update`, `update_ids`: the publisher
    thread), and when each neighbour was last heard by its cell (Zenoh's callbacks, under
    the host's lock)."""

    def __init__(self, fleet: str, scope: BusScope, host_ids: Iterable[int] = ()) -> None:
        self.fleet, self.scope = fleet, scope
        # every batch key names all of the host's agents, whichever the payload holds: one
        # key space per host (`host/<ids>/**`), which the router's rules can hold it to
        self.chunk = "-".join(map(str, sorted(host_ids))) or None
        self.cell: dict[int, Cell | None] = {}
        self.pos: dict[int, np.ndarray] = {}
        self.wanted: frozenset[Cell] = frozenset()
        self.subs: dict[Cell, list] = {}  # cell -> [its subscriber, unwanted since or None]
        self.subscribed = 0  # cells ever subscribed to
        self.by_id: dict[int, object] = {}  # neighbour -> its id subscription
        self.by_cell_m: dict[int, float] = {}  # neighbour -> when last heard by its cell
        self.roster_due = -math.inf
        self.update_due = -math.inf
        self._boxes: np.ndarray | None = None

    def due(self, now_m: float) -> bool:
        """Time to work out the cells and neighbour ids again (every UPDATE_S)."""
        if self.scope.hear_all or self.scope.alone or now_m < self.update_due:
            return False
        self.update_due = now_m + UPDATE_S
        return True

    def moved(self, aid: int, pos: np.ndarray) -> None:
        self.cell[aid] = cell_of(pos, self.scope.cell_m)
        self.pos[aid] = pos

    def puts(self, batch: dict[int, bytes], now_m: float) -> list[tuple[str, bytes]]:
        """(key, payload) of this period's beacons: a batch per cell, each shared agent's own,
        every ROSTER_S the roster of all of them, and all of them for the observers (`ALL`;
        for a host that runs the whole fleet, that alone)."""
        from agents.wire import batch_key, neighbour_key

        every = sorted(batch)
        chunk = self.chunk or every
        whole = (batch_key(self.fleet, chunk, ALL), b"".join(batch[a] for a in every))
        if self.scope.alone:
            return [whole]  # nobody but the observers hears this host
        by_cell: dict[Cell | None, list[int]] = {}
        for aid in sorted(batch):
            by_cell.setdefault(self.cell.get(aid), []).append(aid)
        out = [(batch_key(self.fleet, chunk, "nan" if cell is None else
                          cell_chunk(cell, self.scope.cell_m)),
                b"".join(batch[a] for a in ids)) for cell, ids in by_cell.items()]
        out += [(neighbour_key(self.fleet, a), batch[a]) for a in batch if a in self.scope.shared]
        if now_m >= self.roster_due:
            self.roster_due = now_m + ROSTER_S
            out.append((batch_key(self.fleet, chunk, ROSTER), whole[1]))
        out.append(whole)
        return out

    def update(self, positions: list[np.ndarray], subscribe, now_m: float) -> None:
        """Subscribe (`subscribe(cell)` returns the subscriber) to every cell wanted near
        `positions` before dropping any; drop a cell unwanted for CELL_LINGER_S. The cells are
        worked out again only when one of the cubes meets other cells."""
        b = boxes(np.array(positions), self.scope.reach_m, self.scope.cell_m) if positions \
            else np.zeros((0, 6), np.int64)
        if self._boxes is None or b.shape != self._boxes.shape or \
                not np.array_equal(b, self._boxes):
            self.wanted = frozenset(cells_near(positions, self.scope.reach_m,
                                               self.scope.cell_m))
            for cell in self.wanted:
                got = self.subs.get(cell)
                if got is None:
                    self.subs[cell] = [subscribe(cell), None]
                    self.subscribed += 1
                else:
                    got[1] = None
            self._boxes = b  # only once every wanted cell is subscribed (else: next time)
        for cell, got in list(self.subs.items()):
            if cell in self.wanted:
                continue
            if got[1] is None:
                got[1] = now_m
            elif now_m - got[1] >= CELL_LINGER_S:
                got[0].undeclare()
                del self.subs[cell]

    def update_ids(self, positions: list[np.ndarray], heard: dict[int, np.ndarray],
                   subscribe, now_m: float) -> None:
        """Drop the id subscription of a neighbour heard by its cell deep in the cubes about
        `positions`; take it again (`subscribe(id)`) when it is shallow or not heard so.
        `heard`: each neighbour's newest position, `by_cell_m`: a copy taken with it."""
        for j in self.scope.neighbours:
            p = heard.get(j)
            fresh = now_m - self.by_cell_m.get(j, -math.inf) < ID_FRESH_S
            deep = depth_m(p, positions, self.scope.reach_m) if p is not None else -math.inf
            if j in self.by_id and fresh and deep >= self.scope.id_off_m:
                self.by_id.pop(j).undeclare()
            elif j not in self.by_id and not (fresh and deep >= self.scope.id_on_m):
                self.by_id[j] = subscribe(j)

    def close(self) -> None:
        """Undeclare every subscription (the publisher thread, as it ends)."""
        for sub in [s for s, _ in self.subs.values()] + list(self.by_id.values()):
            try:
                sub.undeclare()
            except Exception:  # already gone with its session
                pass
        self.subs.clear()
        self.by_id.clear()
