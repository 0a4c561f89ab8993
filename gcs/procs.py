"""The processes of a launched fleet (the mock, the agent hosts, the dashboard): started in
their own process groups, tied to the launcher's life, stopped in order."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

STOP_TIMEOUT_S = 25.0  # agents land (side-step first) or hold before they exit
DISPLAY_NICE = 10  # the dashboard's priority below the agents', the mock's and the launcher's


@dataclass
class Fleet:
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    logs: list = field(default_factory=list)
    agent_proc: dict[int, str] = field(default_factory=dict)  # agent id -> its process's name
    dashboard_lost: bool = False

    def start(self, name: str, cmd: list[str], log_path: Path,
              nice: int = 0) -> subprocess.Popen:
        """`nice`: how much lower than ours the process's CPU priority is (the dashboard's is
        DISPLAY_NICE: on a busy machine what it draws may lag, the control loops may not)."""
        fh = open(log_path, "w")  # closed in stop()
        self.logs.append(fh)
        p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True,
                             preexec_fn=lambda: _child_setup(nice))
        self.procs[name] = p
        return p

    def dead(self) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs.items() if p.poll() is not None]

    def stop(self, names: list[str] | None = None, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """SIGTERM each process group, then SIGKILL whatever is left after the timeout. The
        vehicles (the mock) stop last, once the agents have left them safe."""
        chosen = names or list(self.procs)
        if names is None and "mock" in chosen and len(chosen) > 1:
            self.stop([n for n in chosen if n != "mock"], timeout_s)
            chosen = ["mock"]
        targets = [self.procs[n] for n in chosen]
        for p in targets:
            if p.poll() is None:
                _signal_group(p, signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for p in targets:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(p, signal.SIGKILL)
                p.wait(timeout=5)
        if names is None:
            for fh in self.logs:
                fh.close()


def _child_setup(nice: int) -> None:
    die_with_parent()
    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass  # then it runs at our priority, as before


def die_with_parent() -> None:
    """preexec_fn: the child gets SIGTERM if the launcher dies (Linux), so even a launcher
    killed with -9 leaves agents that hand their vehicles back and a mock that stops."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _signal_group(p: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass
