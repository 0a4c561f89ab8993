"""How many PX4-like vehicles one sitl-mock process holds at PX4's default stream rates.

    python bench/mock_capacity.py [--counts 10 25 50 75 100] [--seconds 8]

For each fleet size: starts `python -m sitl_mock --count N` on free loopback ports, receives
every vehicle's telemetry on both links in this process (so the mock really sends to live
sockets), and prints the mock's CPU (one core = 100 %), the CPU per vehicle, and the share of
the expected messages that arrived (1.00 = every stream at its PX4 rate: the mock keeps real
time). A mock keeps up while it delivers ≥ 0.98 of the expected messages below 100 % CPU.
"""

from __future__ import annotations

import argparse
import os
import selectors
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from mockfleet import free_port_block  # noqa: E402

from sitl_mock.streams import GCS_RATES_HZ, ONBOARD_RATES_HZ  # noqa: E402

# streams that run only in some states (armed, AUTO modes) are not expected while idle
IDLE_ONLY_OFF = {"POSITION_TARGET_GLOBAL_INT"}


def expected_per_s(n: int) -> float:
    onboard = sum(hz for k, hz in ONBOARD_RATES_HZ.items() if k not in IDLE_ONLY_OFF)
    # instances ≥ 10 all send their onboard link to one port: still counted, one socket
    return n * (onboard + sum(GCS_RATES_HZ.values()))


def run(n: int, seconds: float) -> tuple[float, float, float]:
    m = max(n, 10)
    base = free_port_block(3 * m + 1)
    ob_port, ob_target, gcs_port, gcs_target = base, base + m, base + 2 * m, base + 3 * m
    sel = selectors.DefaultSelector()
    socks = []
    for port in [ob_target + i for i in range(min(n, 10))] + [gcs_target]:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.bind(("127.0.0.1", port))
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
        socks.append(s)
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_mock", "--count", str(n), "--onboard-port", str(ob_port),
         "--onboard-target", str(ob_target), "--gcs-port", str(gcs_port), "--gcs-target",
         str(gcs_target), "--log-level", "WARNING"], cwd=ROOT, start_new_session=True)
    ps = psutil.Process(proc.pid)
    received = 0
    warm = time.monotonic() + 2.0
    t_start = cpu_start = None
    end = warm + seconds
    while time.monotonic() < end:
        for key, _ in sel.select(0.05):
            while True:
                try:
                    key.fileobj.recv(2048)
                except BlockingIOError:
                    break
                if t_start is not None:
                    received += 1
        if t_start is None and time.monotonic() >= warm:
            t_start, received = time.monotonic(), 0
            c = ps.cpu_times()
            cpu_start = c.user + c.system
    c = ps.cpu_times()
    cpu = (c.user + c.system - cpu_start) / (time.monotonic() - t_start)
    share = received / (expected_per_s(n) * (time.monotonic() - t_start))
    os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=10)
    for s in socks:
        s.close()
    return cpu, cpu / n, share


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--counts", type=int, nargs="+", default=[10, 25, 50, 75, 100])
    ap.add_argument("--seconds", type=float, default=8.0)
    args = ap.parse_args()
    print(f"{'vehicles':>8} {'mock CPU %':>11} {'CPU %/vehicle':>14} {'msgs/s expected':>16}"
          f" {'delivered':>10}")
    for n in args.counts:
        cpu, per, share = run(n, args.seconds)
        print(f"{n:>8} {100 * cpu:>11.1f} {100 * per:>14.2f} {expected_per_s(n):>16,.0f}"
              f" {share:>10.2f}")


if __name__ == "__main__":
    main()
