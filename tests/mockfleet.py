"""Start a real `sitl-mock` process on free loopback ports, for integration tests."""

from __future__ import annotations

import atexit
import os
import random
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from gcs.launch import die_with_parent
from gcs.portclaim import PortClaims

ROOT = Path(__file__).resolve().parents[1]


_CLAIMS = PortClaims()  # claimed as `gcs launch` claims its ports: tests in parallel workers
atexit.register(_CLAIMS.release)  # and launches never pick the same block


def free_port_block(count: int, tries: int = 200) -> int:
    """A base port b such that b .. b+count-1 are free UDP ports on loopback, claimed for
    this test process (`gcs.portclaim`)."""
    rng = random.Random(os.getpid() ^ time.time_ns())
    return _CLAIMS.udp_block(count, [rng.randrange(20000, 60000 - count) for _ in range(tries)])


@dataclass(frozen=True)
class MockPorts:
    onboard_port: int  # vehicle side, instance 0
    onboard_target: int  # client side, instance 0 (MAVSDK / pymavlink listen here)
    gcs_port: int
    gcs_target: int
    count: int

    def client_url(self, i: int, scheme: str = "udpin://") -> str:
        return f"{scheme}127.0.0.1:{self.onboard_target + min(i, 9)}"


@contextmanager
def running_mock(count: int = 1, *extra: str, boot_time: float = 1.0):
    """Yield MockPorts for a `python -m sitl_mock` process; stop it (and check it) after."""
    n = max(count, 10)
    base = free_port_block(3 * n + 1)
    ports = MockPorts(base, base + n, base + 2 * n, base + 3 * n, count)
    cmd = [sys.executable, "-m", "sitl_mock", "--count", str(count),
           "--onboard-port", str(ports.onboard_port), "--onboard-target",
           str(ports.onboard_target), "--gcs-port", str(ports.gcs_port), "--gcs-target",
           str(ports.gcs_target), "--boot-time", str(boot_time), *extra]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True, preexec_fn=die_with_parent)
    try:
        yield ports, proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)


class _Instances:
    """The PX4 instances of one `gcs.px4sitl.start`, looking like one process to a test."""

    def __init__(self, rows: list[dict]):
        self.rows = rows
        self.pid = rows[0]["pid"]

    def poll(self) -> int | None:
        from gcs.px4sitl import _alive

        return None if all(_alive(r) for r in self.rows) else 1


@contextmanager
def running_px4(count: int, cfg=None):
    """Yield MockPorts-like ports for `count` PX4 SITL SIH instances (PX4's fixed ports: the
    offboard links 14540+i, the GCS link 14550), homes under `cfg`'s starts or 3 m apart."""
    import tempfile

    from gcs import px4sitl

    work = Path(tempfile.mkdtemp(prefix="px4-sitl-"))
    rows = px4sitl.start(count, work, cfg=cfg)
    try:
        yield MockPorts(14580, 14540, 18570, 14550, count), _Instances(rows)
    finally:
        px4sitl.stop(work)


@contextmanager
def running_vehicles(count: int, backend: str = "mock", *extra: str, config=None):
    """The mock (`extra` are its arguments) or PX4 SITL, behind one interface."""
    if backend == "px4":
        from agents.config import load

        with running_px4(count, load(config) if config else None) as got:
            yield got
    else:
        args = ("--config", str(config), *extra) if config else extra
        with running_mock(count, *args) as got:
            yield got


def backends():
    """Test parameters: the mock always; PX4 SITL marked `px4` (skipped without PX4_BIN)."""
    import pytest

    return ["mock", pytest.param("px4", marks=pytest.mark.px4)]
