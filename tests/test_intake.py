"""Fleet commands off the bus (`agents.intake`): the schema, the rate, the queue, the answers —
the issue-16 probe's commands (wrong types, a flood) on real Zenoh."""

from __future__ import annotations

import json
import time
import uuid

import pytest
from test_host import CFG, FakeLink, MemBus, _host, _wait

from agents.intake import (
    BURST,
    MAX_COMMAND_BYTES,
    MAX_PER_STEP,
    RATE_PER_S,
    READ_PER_S,
    REFUSALS_ANSWERED_PER_S,
    CommandIntake,
    FleetCommand,
    Refusal,
)
from agents.runtime import AgentRuntime
from agents.wire import Lifecycle, cmd_key
from gcs.ground import free_tcp_port, session


@pytest.mark.parametrize(("payload", "field"), [
    ({"cmd": "hold", "id": "a", "agents": 5}, "agents"),  # the probe's: TypeError in every agent
    ({"cmd": "hold", "id": "a", "agents": "5"}, "agents"),
    ({"cmd": "hold", "id": "a", "agents": [True]}, "agents.0"),
    ({"cmd": "hold", "id": "a", "agents": [-1]}, "agents.0"),
    ({"cmd": "hold", "id": "a", "agents": list(range(600))}, "agents"),
    ({"cmd": "fly", "id": "a"}, "cmd"),
    ({"cmd": "hold", "id": 7}, "id"),
    ({"cmd": "hold"}, "id"),
    ({"cmd": "start_formation", "id": "a", "t0": "soon"}, "t0"),
    ({"cmd": "hold", "id": "a", "sent_s": [1]}, "sent_s"),
    ({"cmd": "hold", "id": "a", "go": "faster"}, "go"),
])
def test_a_malformed_command_is_refused_naming_its_field(payload, field) -> None:
    intake = CommandIntake()
    r = intake.take(json.dumps(payload).encode(), 0.0)
    assert intake.refused == 1 and intake.last_reason.split(":")[0] == field, intake.last_reason
    if isinstance(payload.get("id"), str):  # answered: the agents it was for say why
        assert isinstance(r, Refusal) and r.reason == intake.last_reason and r.id == "a"
    else:
        assert r is None  # nothing to answer it by


def test_non_finite_oversized_and_garbage_payloads_are_refused() -> None:
    intake = CommandIntake()
    nan = b'{"cmd": "start_formation", "id": "n", "t0": NaN}'
    r = intake.take(nan, 0.0)
    assert isinstance(r, Refusal) and r.reason.startswith("t0"), r
    big = json.dumps({"cmd": "hold", "id": "b", "pad": "x" * MAX_COMMAND_BYTES}).encode()
    assert intake.take(big, 0.0) is None  # refused unread: no id to answer
    for junk in (b"", b"\xff\xfe", b"[1, 2]", b'"hold"', b"{" * 10000):
        assert intake.take(junk, 0.0) is None
    assert intake.refused == 7 and intake.dropped == 0
    ok = intake.take(b'{"cmd": "start_formation", "id": "s", "t0": 12.5, "sent_s": 3}', 0.0)
    assert ok == FleetCommand(cmd="start_formation", id="s", t0=12.5, sent_s=3.0)


def test_the_rate_is_bounded_and_refusals_answered_at_most_a_few_a_second() -> None:
    """4,000 commands in a second: READ_PER_S read, at most the rate taken; then 4,000 bad
    ones: read as many, refused, a few answered; every payload counted once."""
    intake = CommandIntake()
    good = [intake.take(json.dumps({"cmd": "hold", "id": f"c{k}"}).encode(), k / 4000)
            for k in range(4000)]
    taken = sum(isinstance(g, FleetCommand) for g in good)
    assert BURST <= taken <= BURST + RATE_PER_S + 1, taken
    assert intake.dropped == 4000 - taken
    bad = [intake.take(b'{"cmd": "hold", "id": "x", "agents": 5}', 2 + k / 4000)
           for k in range(4000)]
    assert 2 * READ_PER_S - 1 <= intake.refused <= 2 * READ_PER_S + 1, intake.refused
    assert intake.refused + intake.dropped == 8000 - taken
    assert 1 <= sum(b is not None for b in bad) <= 2 * REFUSALS_ANSWERED_PER_S + 1


def test_a_flood_on_real_zenoh_leaves_each_agent_a_few_commands_a_period() -> None:
    """4,000 commands a second for a second, and 400 malformed, on the command key of a
    three-agent host: each agent's queue holds copies of one id once, never more than the rate
    lets through; each period takes MAX_PER_STEP; every payload is counted (taken, refused or
    dropped); the runtime answers a refusal with its reason and stays put."""
    fleet = f"flood-{uuid.uuid4().hex[:6]}"
    port = free_tcp_port()
    router = session(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    rogue = session(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    h = _host(fleet, [1, 2, 3], port, False)
    try:
        time.sleep(0.7)
        pub = rogue.declare_publisher(cmd_key(fleet))
        for _ in range(30):  # copies of one command: queued once
            pub.put(json.dumps({"cmd": "hold", "id": "same"}))
        assert _wait(lambda: h.stats.commands == 30)
        assert [c.id for c in h.ports[1].commands] == ["same"]
        for p in h.ports.values():
            p.commands.clear()
        t0 = time.monotonic()
        for k in range(4000):
            pub.put(json.dumps({"cmd": "hold", "id": f"f{k}", "agents": [1, 3]}))
            if k % 40 == 39:
                time.sleep(max(0.0, t0 + (k + 1) / 4000 - time.monotonic()))
            if k % 10 == 0:
                pub.put(b'{"cmd": "hold", "id": "bad", "agents": 5}')
        stats, intake = h.stats, h.intake
        assert _wait(lambda: stats.commands + intake.refused + intake.dropped == 4430)
        el = time.monotonic() - t0
        taken = stats.commands - 30
        assert taken <= BURST + RATE_PER_S * el + 1, taken
        assert 1 <= stats.commands_rejected <= READ_PER_S * (1 + el) + 1
        assert stats.commands_dropped >= 4400 - taken - stats.commands_rejected
        # the holds were not for agent 2; the refusal's copies wait once
        assert [(type(c), c.id) for c in h.ports[2].commands] == [(Refusal, "bad")]
        first = h.ports[1].take_commands(MAX_PER_STEP)
        assert len(first) == MAX_PER_STEP
    finally:
        h.close()
        rogue.close()
        router.close()
    a = AgentRuntime(CFG, 1, MemBus(), FakeLink(CFG.agents[0].start_enu_m))
    a.state = Lifecycle.FORMATION
    acks = []
    a.bus.publish_ack = acks.append
    a._on_command(Refusal("agents: Input should be a valid array", "bad", "hold", None), 0.0)
    assert a.state is Lifecycle.FORMATION
    assert acks == [{"agent": 1, "cmd": "hold", "id": "bad", "ok": False,
                     "reason": "agents: Input should be a valid array", "state": "FORMATION"}]
