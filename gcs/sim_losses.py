"""Agents lost in a simulated mission (`gcs sim --lose`): what their vehicles fly once their
agents stop, the graph the others repair around them, and the launcher's slot reassignment, as
the live fleet does them (`gcs.sim.simulate(losses=...)`)."""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import NDArray

from agents.config import FleetConfig
from agents.control.consensus import consensus_error
from agents.control.mission import regraph_step, repaired_weights

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]


DOWN_M = 0.05  # `SimLosses`: a landing vehicle this low is down (held at z = 0)
GAIN_1_S = 2.0  # and the position hold that keeps it where it lands


def _rows_changed(old: tuple, new: tuple) -> NDArray[np.bool_]:
    """(N,) the rows whose neighbour table (idx, w) differs."""
    (i0, w0), (i1, w1) = old, new
    m = max(i0.shape[1], i1.shape[1])

    def pad(i, w):
        k = m - i.shape[1]
        return (np.pad(i, ((0, 0), (0, k)), constant_values=-1),
                np.pad(w, ((0, 0), (0, k))))

    (i0, w0), (i1, w1) = pad(i0, w0), pad(i1, w1)
    i0, i1 = np.where(w0 > 0, i0, -1), np.where(w1 > 0, i1, -1)
    return (i0 != i1).any(axis=1) | (w0 != w1).any(axis=1)


class SimLosses:
    """Agents lost in a simulated mission (`simulate(losses=...)`), as a killed agent is live:
    from its time its controller stops; its vehicle holds for PX4's offboard-loss time
    (COM_OF_LOSS_T, 1 s) and is then landed by the ground (down at LAND_SPEED_M_S); the others
    take it for lost once it has been silent for `bus.neighbour_timeout_s` and fly on, their
    graph repaired (`agents.control.mission.repaired_weights`, the live agents' rule), a change
    in the middle of a form or reshape latched as the live agents latch it
    (`agents.mission_inputs._graph_changed`). Avoidance senses its true position (the live agents:
    its last beacon, carried on for 1 s and then held)."""

    HOLD_S = 1.0
    LAND_SPEED_M_S = 0.7
    CRAWL_M_S, CRAWL_BELOW_M = 0.3, 1.0

    def __init__(self, cfg: FleetConfig, losses: dict[int, float], grounded=()):
        """`grounded`: reserves on the ground all along (lost at −inf: out of the graph from
        the start, their vehicles at rest)."""
        from agents.assemble import graph_by_id

        unknown = sorted(set(losses) - set(cfg.ids))
        if unknown:
            raise ValueError(f"--lose: agents {unknown} are not in the fleet")
        bad = [j for j, at in losses.items() if not (math.isfinite(at) and at >= 0.0)]
        if bad:
            raise ValueError(f"--lose: agent {bad[0]}'s time is not a time after t0")
        if cfg.mission is None or cfg.on_agent_loss != "continue":
            raise ValueError("--lose flies a mission on without the lost agents: it needs a "
                             "mission: and on_agent_loss: continue")
        self.cfg, self.losses = cfg, {**dict(losses), **dict.fromkeys(grounded, -math.inf)}
        losses = self.losses
        # id -> when lost (s since t0; −inf: a reserve on the ground), what the run's figures
        # leave out
        self.lost_at_s = dict(self.losses)
        # reassign_slots: the mission as the launcher amends it once it finds agents lost
        self.steps, self.flown = cfg.mission, None
        self._reassigned: set[int] = set()
        self._lost_pos: dict[int, FloatArray] = {}  # row -> where it was when lost
        self.ids = cfg.ids
        self.index = {j: k for k, j in enumerate(self.ids)}
        self.by_id = graph_by_id(cfg)
        self.timeout = cfg.bus.neighbour_timeout_s
        self.rows = np.array([self.index[j] for j in losses], np.int64)
        self.at = np.array([losses[j] for j in losses])
        self._key: frozenset | None = None
        self._table = None
        self._e_v: FloatArray | None = None
        self._last: dict[int, FloatArray] = {}  # a lost vehicle's last setpoint
        self._held: dict[int, FloatArray] = {}  # where it lands (x, y)

    def graph(self, t: float, plan, k: int, ctrl, qv: FloatArray):
        """(neighbour table, weights, controller state) for the period at t."""
        lost = frozenset(j for j, at in self.losses.items() if t >= at + self.timeout)
        if lost != self._key:
            rows = [[] if j in lost else
                    [(self.index[y], w) for y, w in repaired_weights(self.by_id, j, set(lost))
                     if y not in lost] for j in self.ids]
            m = max(1, max(len(r) for r in rows))
            idx = np.tile(np.arange(len(self.ids))[:, None], (1, m))
            wt = np.zeros((len(self.ids), m))
            for i, r in enumerate(rows):
                for c, (y, w) in enumerate(r):
                    idx[i, c], wt[i, c] = y, w
            old = self._table
            self._key, self._table = lost, (idx, wt)
            if old is not None and self._e_v is not None and ctrl.step_k[0] == k:
                # the rows whose edges changed take it up, as each live agent does
                e_v = consensus_error(qv, qv[idx], wt)
                ctrl = regraph_step(ctrl, _rows_changed(old, (idx, wt)), plan, k, t,
                                    e_v - self._e_v)
        idx, wt = self._table
        self._e_v = consensus_error(qv, qv[idx], wt)
        return idx, wt, ctrl

    def replan(self, t: float, pos: FloatArray | None = None):
        """`reassign_slots`: the plan amended at t, when the launcher would amend it (agents
        lost by now that it has not reassigned yet, every one's vehicle down: on the ground in
        `pos` (N,3); `gcs.mission_watch.SlotReassignment`, its not_before REASSIGN_LEAD_S on, and
        no new slot near where a lost agent was lost, where live agents' avoidance keeps its
        last beacon), or None. Without `pos` (`sim_duration`'s estimate) it does not wait."""
        if not self.cfg.reassign_slots:
            return None
        lost = {j for j, at in self.losses.items() if math.isfinite(at) and t >= at}
        if not lost - self._reassigned:
            return None
        from agents.checks_mission import keep_out_problems
        from agents.mission_amend import REASSIGN_LEAD_S, AmendRefused, amend, reassigned

        rows = [self.index[j] for j in sorted(lost)]
        if pos is not None and (pos[rows, 2] > DOWN_M).any():
            return None  # not yet down
        self._reassigned |= lost
        nb = t + REASSIGN_LEAD_S
        new = reassigned(self.cfg, self.steps, 0.0, nb, lost)
        if new is None:
            return None
        try:
            steps, plan = amend(self.cfg, self.steps, 0.0, nb, new, t)
        except AmendRefused as exc:  # as the live agents refuse it: flown on unamended
            log.warning("reassign_slots at %.1f s: refused: %s", t, exc)
            return None
        seen = [self._lost_pos[r] for r in rows if r in self._lost_pos]
        if seen and keep_out_problems(self.cfg, plan, len(steps) - len(new) - 1,
                                      np.array(seen)):
            return None
        self.steps = self.flown = steps
        return plan

    def vehicles(self, t: float, u: FloatArray, pos: FloatArray) -> FloatArray:
        """The commands the lost agents' vehicles fly, as PX4 (and the mock) fly them: the
        last setpoint for COM_OF_LOSS_T (HOLD_S), then landed where they are (the ground's
        land: down at LAND_SPEED_M_S, CRAWL_M_S below CRAWL_BELOW_M, horizontally held), at
        rest on the ground (z = 0) once down."""
        gone = t >= self.at
        for r in self.rows[~gone].tolist():  # what each sends, while it does
            self._last[r] = u[r].copy()
        if not gone.any():
            return u
        u = u.copy()
        for r, at in zip(self.rows[gone].tolist(), self.at[gone].tolist(), strict=True):
            if r not in self._lost_pos:
                self._lost_pos[r] = pos[r].copy()
            if t < at + self.HOLD_S:  # its last setpoint, still flown
                u[r] = self._last.get(r, np.zeros(3))
                continue
            here = self._held.setdefault(r, pos[r, :2].copy())
            z = float(pos[r, 2])
            down = z <= DOWN_M
            vz = -GAIN_1_S * z if down else \
                -(self.CRAWL_M_S if z < self.CRAWL_BELOW_M else self.LAND_SPEED_M_S)
            u[r] = (*(GAIN_1_S * (here - pos[r, :2])), vz)
        return u
