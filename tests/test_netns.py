"""A fleet across hosts, through Zenoh routers, on impaired links (issue 15): three network
namespaces (a ground and two agent hosts, `tests/netns.py`), 10 % loss and 50 ms delay on
host a's link for the whole flight, and host b cut off for 3 s during the formation.

What must hold: `gcs launch --remote-agents` on the ground flies the mission over the bus and
the formation completes; no contact; during the partition exactly the agents with a graph
neighbour on the other side pause their formation motion (1, 3 on a; 4, 6 on b) and resume
after; the agents whose neighbours are all on their own host (2, 5) never pause; and the
impairments really were there (packets dropped, bytes delayed)."""

from __future__ import annotations

import datetime as dt
import json
import os
import re

import pytest
from conftest import CONFIGS
from netns import fly, unavailable

PAUSE = re.compile(r"^(\S+ \S+) agent \S+ WARNING agent (\d+): neighbour\(s\) \[[\d, ]+\] "
                   r"silent or not in formation: formation paused", re.M)
RESUME = re.compile(r"^(\S+ \S+) agent \S+ INFO agent (\d+): neighbours back", re.M)


def _events(pattern: re.Pattern, text: str) -> list[tuple[float, int]]:
    """(unix time, agent id) of each matching log line (the logs' local times)."""
    return [(dt.datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S,%f").timestamp(), int(aid))
            for stamp, aid in pattern.findall(text)]


@pytest.fixture
def namespaces() -> None:
    why = unavailable()  # (probed here, not at collection: it makes a namespace)
    if why is not None:
        if os.environ.get("CI"):
            pytest.fail(f"namespace test in CI: {why} (.ci/run installs iproute2, iptables)")
        pytest.skip(f"namespace test: {why}")


@pytest.mark.slow
@pytest.mark.xdist_group("heavy")
def test_a_fleet_across_two_hosts_forms_through_loss_delay_and_a_partition(
        tmp_path, namespaces) -> None:
    seen = fly(tmp_path, CONFIGS / "two_hosts.yaml", loss=0.10, delay_s=0.05,
               partition=(3.0, 3.0))
    run = tmp_path / "run"
    result = (run / "result.txt").read_text()
    assert seen["launch_rc"] == 0, result + (tmp_path / "launch.log").read_text()[-3000:]
    m = json.loads((run / "metrics.json").read_text())
    assert m["collisions"] == [] and m["agent_processes"] == "remote", m
    assert m["convergence_time_s"] is not None, m

    # the impairments were real
    assert seen["dropped_a"] > 0, seen
    up, down = seen["delayed_bytes"]
    assert up > 0 and down > 0, seen

    cut, healed = seen["partition_wall_s"]
    logs = "".join((tmp_path / f"agents-{h}.log").read_text() for h in ("a", "b"))
    paused, resumed = _events(PAUSE, logs), _events(RESUME, logs)
    in_cut = {aid for w, aid in paused if cut - 0.1 <= w <= healed + 0.5}
    assert in_cut == {1, 3, 4, 6}, (cut, healed, paused)
    # 2 and 5 go on forming: their graph neighbours are on their own host
    assert not {aid for w, aid in paused if cut <= w <= healed + 0.5} & {2, 5}, paused
    back = {aid for w, aid in resumed if w > healed - 0.5}
    assert back >= {1, 3, 4, 6}, (healed, resumed)
