"""The live terminal view of a flying fleet, and the summary table at the end (rich).

The view draws on the console the log handler writes to, so that log lines scroll above the
table instead of through it; it says which phase the mission is in (healthy, take-off, start
positions, formation, hold, landing), and in the formation the time from t0 against t_f and
the formation error against the tolerance; under the table, a pane of the fleet's events
(each agent's lifecycle transitions, a fault with its reason, the answers to commands). It
is redrawn through the landing too, and leaves no table behind when it ends (`transient`):
the launcher's summary follows it.
"""

from __future__ import annotations

import collections
import time

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from agents.config import FleetConfig
from gcs.ground import Ground
from gcs.supervise import current_error

PHASES = ("vehicles healthy", "take-off", "start positions", "formation", "landing")


def refusals(bus: dict) -> str:
    """What an agent's host refused, by cause (docs/security.md): `commands unsigned 6,
    malformed 1; beacons bad signature 2`, or ""."""
    parts = []
    for what, key in (("commands", "commands_refused_by"), ("beacons", "beacons_refused_by"),
                      ("endorsements", "endorsements_refused_by")):
        by = bus.get(key)
        if isinstance(by, dict) and by:
            parts.append(what + " " + ", ".join(f"{c} {n}" for c, n in sorted(by.items())))
    return "; ".join(parts)


def fleet_table(cfg: FleetConfig, ground: Ground, t0: float | None) -> Table:
    with ground.lock:
        status = {i: dict(ground.status.get(i, {})) for i in cfg.ids}
    t = Table(title=f"fleet {cfg.fleet.name}", title_justify="left")
    for col in ("agent", "state", "mode", "armed", "position ENU (m)", "neighbours",
                "avoiding"):  # never broken across lines: a narrow terminal wraps the note
        t.add_column(col, no_wrap=True)
    t.add_column("note", overflow="fold")
    for i in cfg.ids:
        s = status[i]
        ages = s.get("neighbour_age_s") or {}
        fresh = sum(1 for a in ages.values() if a is not None and a < cfg.bus.neighbour_timeout_s)
        pos = s.get("pos_enu_m")
        state = s.get("state", "—")
        notes = []
        if s.get("paused"):
            notes.append("formation paused by " + ", ".join(map(str, s.get("paused_by") or []))
                         if s.get("paused_by") else "formation paused")
        if s.get("speed_cap_m_s") is not None:
            notes.append(f"stale data: speed ≤ {s['speed_cap_m_s']:.2f} m/s")
        if refused := refusals(s.get("bus") or {}):
            notes.append(f"[yellow]refused {refused}[/]")
        if state == "FAULT" and s.get("reason"):  # a fault's reason; a landing is a state
            notes.append(f"[red]{s['reason']}[/]")
        t.add_row(str(i), f"[red]{state}[/]" if state == "FAULT" else state, s.get("mode", ""),
                  "yes" if s.get("armed") else "no",
                  "—" if not pos else "[" + ", ".join(f"{x:6.2f}" for x in pos) + "]",
                  f"{fresh}/{len(ages)}", "yes" if (s.get("h") or 0) > 0 else "",
                  "; ".join(notes))
    return t


def phase_line(cfg: FleetConfig, ground: Ground, t0: float | None, phase: str) -> Text:
    """`phase k/5: name`, and in the formation t − t0 against t_f and the error against the
    tolerance."""
    k = PHASES.index(phase) + 1 if phase in PHASES else None
    line = Text(f"phase {k}/{len(PHASES)}: " if k else "", style="bold")
    line.append(phase, style="bold cyan")
    if t0 is not None and phase in ("formation", "landing"):
        dt = time.time() - t0
        tf = cfg.control.tf_s
        line.append(f"   t − t0 = {dt:6.1f} s" + (f" (t_f = {tf:g} s)" if tf else ""))
    err = current_error(cfg, ground)
    if err is not None and phase in ("formation", "start positions"):
        tol = cfg.vehicles.live_tolerance_m(cfg.simulation.tolerance_m)
        line.append(f"   formation error {err:.3f} m ", style="green" if err <= tol else "")
        line.append(f"(tolerance {tol:g} m)")
    return line


class Events:
    """The fleet's events for the view's pane: each agent's lifecycle transitions (a fault
    with its reason) and every answer to a command, newest last, at most `keep`."""

    def __init__(self, ids: list[int], keep: int = 8):
        self.lines: collections.deque[Text] = collections.deque(maxlen=keep)
        self.states: dict[int, str] = {}
        self.acks_seen = 0
        self.ids = ids

    def update(self, ground: Ground) -> None:
        clock = time.strftime("%H:%M:%S")
        with ground.lock:
            status = {i: dict(ground.status.get(i, {})) for i in self.ids}
            new = min(ground.ack_count - self.acks_seen, len(ground.acks))
            acks = list(ground.acks)[len(ground.acks) - new:] if new > 0 else []
            self.acks_seen = ground.ack_count
        for i, st in status.items():
            state, old = st.get("state"), self.states.get(i)
            if not state or state == old:
                continue
            self.states[i] = state
            if old is not None:
                fault = state == "FAULT"
                self.lines.append(Text(f"{clock} agent {i}: {old} → {state}" + (
                    f" ({st.get('reason')})" if fault and st.get("reason") else ""),
                    style="red" if fault else ""))
        # the answers of this redraw, one line per command (Ground keeps one per agent)
        oks: dict[tuple, list] = {}
        for a in acks:
            cmd = (a.get("id"), a.get("cmd"))
            if a.get("ok"):
                oks.setdefault(cmd, []).append(a.get("agent"))
            else:
                self.lines.append(Text(f"{clock} agent {a.get('agent')}: {a.get('cmd')} "
                                       f"refused ({a.get('reason')})", style="yellow"))
        for (_, name), who in oks.items():
            self.lines.append(Text(f"{clock} {name} ok: agent{'s' if len(who) > 1 else ''} "
                                   + ", ".join(map(str, sorted(who, key=str)))))


class LiveView:
    """Redraws the phase, the fleet table and the events pane a few times a second while the
    mission runs, on `console` (the one the log handler writes to)."""

    def __init__(self, cfg: FleetConfig, console: Console | None = None):
        self.cfg = cfg
        self.phase = PHASES[0]
        self.events = Events(cfg.ids)
        self.live = Live(console=console or Console(stderr=True), refresh_per_second=4,
                         transient=True)
        self._last = 0.0

    def __enter__(self) -> LiveView:
        self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.live.__exit__(*exc)

    def __call__(self, ground: Ground, t0: float | None, phase: str | None = None) -> None:
        if phase:
            self.phase = phase
        now = time.monotonic()
        if now - self._last >= 0.25:
            self._last = now
            self.events.update(ground)
            pane = Text("events", style="bold")
            for line in self.events.lines:
                pane.append("\n")
                pane.append_text(line)
            self.live.update(Group(phase_line(self.cfg, ground, t0, self.phase),
                                   fleet_table(self.cfg, ground, t0), pane))
