"""The operator's actions as the ground saw them: `operator.log` in the run directory, one JSON
object a line — who sent which command when (`origin`: user@host and the tool; `signed`: by the
operator's key), each agent's answer (accepted or refused, and why), and the commands that were
not believed (unsigned, forged, stale), those counted by cause and written at most once every
SUMMARY_EVERY_S, so that a flood cannot fill the disk.
"""

from __future__ import annotations

import collections
import json
import time
from pathlib import Path
from typing import Any

SUMMARY_EVERY_S = 5.0


class CommandJournal:
    """Callers hold one lock around its calls (the ground's)."""

    def __init__(self, path: Path, signed: bool):
        self.path, self.signed = path, signed
        self._f = open(path, "a", buffering=1)  # closed in close()
        self._refused: collections.Counter[str] = collections.Counter()
        self._reasons: dict[str, str] = {}
        self._summary_m: float | None = None

    def _write(self, event: str, **kw: Any) -> None:
        if not self._f.closed:
            self._f.write(json.dumps({"t": round(time.time(), 3), "event": event, **kw}) + "\n")

    def command(self, d: dict[str, Any], ours: bool) -> None:
        self._write("command", cmd=d.get("cmd"), id=d.get("id"), agents=d.get("agents", "all"),
                    by=d.get("origin", "unknown"), signed=self.signed,
                    sender="this launcher" if ours else "another operator tool")

    def answer(self, ack: dict[str, Any]) -> None:
        self._write("answer", agent=ack.get("agent"), cmd=ack.get("cmd"), id=ack.get("id"),
                    ok=ack.get("ok"), reason=ack.get("reason"), state=ack.get("state"),
                    **({"of": ack["of"]} if "of" in ack else {}))

    def refused(self, cause: str, reason: str) -> None:
        self._refused[cause] += 1
        self._reasons[cause] = reason
        now = time.monotonic()
        if self._summary_m is None or now - self._summary_m >= SUMMARY_EVERY_S:
            self._flush_refused(now)

    def _flush_refused(self, now_m: float) -> None:
        if self._refused:
            self._write("not believed", counts=dict(self._refused), reasons=self._reasons)
            self._refused, self._reasons = collections.Counter(), {}
        self._summary_m = now_m

    def close(self) -> None:
        self._flush_refused(time.monotonic())
        self._f.close()
