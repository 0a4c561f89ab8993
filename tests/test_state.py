"""`gcs.state`: the per-user registry of running launches."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from gcs import state


def test_running_launches_are_found_and_dead_ones_forgotten(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "st"))
    run = tmp_path / "run"
    run.mkdir()
    mine = state.register("alpha", run, "tcp/127.0.0.1:7450", "run-ab12")
    assert mine is not None and mine.is_file()
    # a launcher that died without unregistering: its pid is gone
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    stale = state.state_dir() / f"alpha-{dead}.json"
    stale.write_text(json.dumps({"fleet": "alpha", "run_dir": str(run), "endpoint": "x",
                                 "namespace": None, "pid": int(dead)}))
    (state.state_dir() / "garbled.json").write_text("{not json")
    found = state.running()
    assert [e["pid"] for e in found] == [os.getpid()]
    assert found[0]["endpoint"] == "tcp/127.0.0.1:7450" and found[0]["namespace"] == "run-ab12"
    assert not stale.exists()  # forgotten when seen
    assert state.running("alpha") and state.running("beta") == []
    state.unregister(mine)
    assert state.running() == []
