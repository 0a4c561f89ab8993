"""The CPU one agent host's period costs, in-process: no vehicles, no Zenoh, no other process.

    python bench/host_period.py [--count 100] [--periods 500] [--repeat 3]

Builds a fleet of `--count` drones with `gcs new-fleet` (grid formation, 50 Hz), puts one
`AgentRuntime` per drone in FORMATION on an in-memory vehicle link (its position and velocity
given, every period fresh) and an in-memory bus (a host's shared beacon map, its snapshot
built once per change as `ZenohHost.snapshot` does), and runs the host's period
(`agents.host._period`: read and decide, the batched controller, setpoints and beacons) back
to back. It prints the CPU time per period (`time.process_time`, so that what else the machine
runs counts less than in wall time) by stage, the best of `--repeat` runs. This is the agent
host's share of a live launch (bench/fleet_scale.py) without its system calls: compare
revisions with it, in one sitting (`git stash` and run again), not with a live flight's figures.
"""

from __future__ import annotations

import agents as _threads  # noqa: F401  (before numpy: its BLAS threads, agents/__init__.py)

# isort: split

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.config import load  # noqa: E402
from agents.host import HostWork, _period  # noqa: E402
from agents.ports import BusStats, Telemetry, snapshot_of  # noqa: E402
from agents.runtime import AgentRuntime  # noqa: E402
from agents.wire import Lifecycle  # noqa: E402
from gcs.newfleet import generate  # noqa: E402


class Bus:
    """One host's beacons in memory; the snapshot rebuilt once per change, as ZenohHost's."""

    stats = BusStats()

    def __init__(self) -> None:
        self.latest_: dict = {}
        self.version, self.snap = 0, None

    def publish_state(self, b) -> None:
        self.latest_[b.agent_id] = (b, time.monotonic())
        self.version += 1

    def publish_status(self, d) -> None:
        pass

    def publish_ack(self, d) -> None:
        pass

    def latest(self):
        return self.latest_

    def snapshot(self):
        if self.snap is None or self.snap[0] != self.version:
            self.snap = (self.version, snapshot_of(dict(self.latest_)))
        return self.snap[1]

    def take_commands(self, limit):
        return []

    def publish_anchor(self, msg) -> None:
        pass

    def anchors(self):
        return {}

    def flush(self) -> None:
        pass


class Link:
    failsafe_confirmed = True

    def __init__(self, pos) -> None:
        self.telemetry = Telemetry(connected=True, armed=True, mode="OFFBOARD", armable=True,
                                   home_set=True, pos_enu_m=np.array(pos, float),
                                   vel_enu_m_s=np.array([0.3, -0.2, 0.0]))

    def poll(self):
        self.telemetry.last_position_s = time.monotonic()
        return self.telemetry

    def send_velocity_enu(self, u) -> None:
        self.telemetry.vel_enu_m_s = np.asarray(u, float)

    def configure_failsafe(self, action) -> None:
        pass


def host(count: int, where: Path) -> list[AgentRuntime]:
    args = SimpleNamespace(count=count, formation="grid", shape=None, spacing=None,
                           graph="random:6", starts="grid", start_spacing=None, altitude=3.0,
                           law="predefined", tf=None, tolerance=0.1, name=f"host-{count}",
                           out=where / f"fleet-{count}.yaml")
    args.out.write_text(generate(args, ["--count", str(count)]).text)
    cfg = load(args.out)
    bus = Bus()
    agents = [AgentRuntime(cfg, a.id, bus, Link(a.start_enu_m)) for a in cfg.agents]
    t0 = time.time()
    for a in agents:
        a.state, a.t0, a.was_offboard = Lifecycle.FORMATION, t0, True
    return agents


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--periods", type=int, default=500)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    logging.disable(logging.WARNING)  # the first period's pauses: no one heard yet
    best = None
    with tempfile.TemporaryDirectory() as d:
        for _ in range(args.repeat):
            agents = host(args.count, Path(d))
            for _ in range(20):  # everyone heard, the states batched
                _period(agents, None)
            work = HostWork()
            c0 = time.process_time()
            for _ in range(args.periods):
                _period(agents, None, work)
            cpu = (time.process_time() - c0) / args.periods
            if best is None or cpu < best[0]:
                best = (cpu, work)
    cpu, work = best
    stages = "; ".join(f"{name} p50 {np.percentile(r.values[:len(r)] * 1e3, 50):.2f} ms"
                       for name, r in zip(HostWork.STAGES, work.stages, strict=True))
    print(f"{args.count} agents in FORMATION: {cpu * 1e3:.2f} ms of CPU per period "
          f"({cpu * 1e6 / args.count:.0f} us per agent, best of {args.repeat}); {stages}")


if __name__ == "__main__":
    main()
