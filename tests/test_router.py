"""`gcs router`: a fleet across machines, through Zenoh routers in their own processes. Two
routers joined to each other, an agent host on each (Zenoh clients of their own router, as an
agent on a companion computer is), and the beacons cross both ways; the routers stop cleanly."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import uuid

from conftest import ROOT
from test_host import _beacon, _wait

from agents.bus.zenoh_bus import ZenohHost
from agents.config import BusConfig
from gcs.ground import free_tcp_port


def _router(*args: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "gcs.cli", "router", *args],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    line = p.stdout.readline()
    assert line.startswith("ROUTER_READY"), (line, p.stderr.read() if p.poll() is not None
                                             else "")
    return p


def test_agent_hosts_on_two_routers_hear_each_other_and_the_routers_stop_cleanly() -> None:
    fleet = f"routed-{uuid.uuid4().hex[:6]}"
    pa, pb = free_tcp_port(), free_tcp_port()
    ra = _router("--listen", f"tcp/127.0.0.1:{pa}")
    rb = _router("--listen", f"tcp/127.0.0.1:{pb}", "--connect", f"tcp/127.0.0.1:{pa}")
    hosts = []
    try:
        def client(port: int, ids: list[int]) -> ZenohHost:
            bus = BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
            h = ZenohHost(fleet, ids, bus, fleet_ids=[1, 2, 3])
            hosts.append(h)
            return h

        a, b = client(pa, [1, 2]), client(pb, [3])

        def exchange() -> bool:
            for host, ids in ((a, (1, 2)), (b, (3,))):
                for aid in ids:
                    host.publish_state(_beacon(aid, time.time()))
                host.flush()
            return set(b.latest()) >= {1, 2, 3} and set(a.latest()) >= {1, 2, 3}

        assert _wait(exchange, timeout=10.0), (set(a.latest()), set(b.latest()))
    finally:
        for h in hosts:
            h.close()
        for r in (rb, ra):
            r.send_signal(signal.SIGTERM)
    for r in (rb, ra):
        assert r.wait(timeout=15) == 0, r.stderr.read()[-2000:]


def test_a_router_that_cannot_listen_says_so() -> None:
    p = subprocess.run([sys.executable, "-m", "gcs.cli", "router", "--listen", "tcp/nohost:1"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2 and "router not started" in p.stderr, p.stderr[-2000:]
