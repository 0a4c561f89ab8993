"""Where the running launches are: one small file per `gcs launch`, per user.

`gcs launch` writes `$XDG_STATE_HOME/fleetgcs/launches/<fleet>-<pid>.json` (default
`~/.local/state/...`) when its bus is up — the fleet's name, the run directory, the Zenoh
endpoint and namespace — and removes it when it ends. `gcs status | hold | land | abort |
dashboard` look here when they are given no run directory: with no argument, the one launch
that runs; with a fleet file, the launch of that fleet. A file whose launcher is gone (killed,
crashed) is not a running launch and is removed when seen.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from gcs.portclaim import process_alive


def state_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "fleetgcs" / "launches"


def register(fleet: str, run_dir: Path, endpoint: str, namespace: str | None) -> Path | None:
    """Say that this process runs a launch of `fleet`; returns the file (None if the state
    directory cannot be written: the launch flies anyway, found by its run directory)."""
    d = state_dir()
    path = d / f"{fleet}-{os.getpid()}.json"
    entry = {"fleet": fleet, "run_dir": str(Path(run_dir).resolve()), "endpoint": endpoint,
             "namespace": namespace, "pid": os.getpid()}
    try:
        d.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(entry) + "\n")
        tmp.replace(path)  # whole or not at all
    except OSError:
        return None
    return path


def unregister(path: Path | None) -> None:
    if path is not None:
        try:
            path.unlink()
        except OSError:
            pass


def running(fleet: str | None = None) -> list[dict[str, Any]]:
    """The running launches (of `fleet`, if given), newest first."""
    out = []
    try:
        files = list(state_dir().glob("*.json"))
    except OSError:
        return []
    for f in files:
        try:
            entry = json.loads(f.read_text())
            pid = int(entry["pid"])
            run_dir = Path(entry["run_dir"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if not process_alive(pid) or not run_dir.is_dir():
            unregister(f)  # its launcher is gone
            continue
        if fleet is None or entry.get("fleet") == fleet:
            try:
                entry["mtime"] = f.stat().st_mtime
            except OSError:  # unregistered just now: it has ended
                continue
            out.append(entry)
    return sorted(out, key=lambda e: -e["mtime"])
