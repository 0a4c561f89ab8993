"""Fleet commands on real Zenoh: delivered at least once (`gcs.ground.Ground` sends again),
acted on once by each agent (`agents.commands`), and never a motion after a stop."""

from __future__ import annotations

import time
import uuid

from test_host import CFG, FakeLink, MemBus, _host, _wait

from agents.runtime import AgentRuntime
from agents.wire import Lifecycle
from gcs.ground import free_tcp_port


def test_a_command_reaches_an_agent_that_missed_it_and_is_acted_on_once() -> None:
    """At least once on the wire, once in the agent: the ground sends a command again, with
    its id, to the agents that have not answered (here agent 2, whose host was not on the bus
    yet when it went out); an agent answers every copy and acts on the first alone. A command
    whose `agents` is not a list of ids is refused with an answer that says why, never an
    exception in the agent's step."""
    from gcs.ground import Ground, session

    class HoldLink(FakeLink):
        holds = 0

        def hold(self) -> None:
            self.holds += 1

    def step(a: AgentRuntime) -> None:
        a.begin_step()
        a.pending = None
        a.end_step()
        a.bus.flush()

    fleet = f"resend-{uuid.uuid4().hex[:6]}"
    port = free_tcp_port()
    router = session(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    g = Ground(fleet, router, keep_track=False, ids=[1, 2])
    h1 = _host(fleet, [1], port, False)
    h2 = None
    a1 = AgentRuntime(CFG, 1, h1.ports[1], HoldLink(CFG.agents[0].start_enu_m))
    a1.state, a1.was_offboard = Lifecycle.HOLD, True
    try:
        time.sleep(0.7)
        cid = g.send("hold")
        assert _wait(lambda: len(h1.ports[1].commands) == 1)
        # stepped while waited for, as its loop would: an answer a loaded machine's queue
        # drops (statuses and answers go CongestionControl.DROP) is asked for again by the
        # ground's resend, and the copy answered (CI once saw none within 5 s)
        assert _wait(lambda: (step(a1), {a["agent"] for a in g.acks_for(cid)} == {1})[-1],
                     10.0)
        assert g.unanswered(cid)  # agent 2 is not there
        h2 = _host(fleet, [2], port, False)
        a2 = AgentRuntime(CFG, 2, h2.ports[2], HoldLink(CFG.agents[1].start_enu_m))
        a2.state, a2.was_offboard = Lifecycle.FORMATION, True
        assert _wait(lambda: len(h2.ports[2].commands) >= 1)  # a copy, sent again
        # stepped while waited for, as agent 1 above (its answer can be dropped too: CI saw
        # one missed, and the ground's next copy is then answered from memory)
        assert _wait(lambda: (step(a2), not g.unanswered(cid))[-1], 10.0)
        assert a2.state is Lifecycle.HOLD and a2.link.holds == 1
        copy = {"cmd": "hold", "id": cid}
        answered = []
        publish = a1.bus.publish_ack
        a1.bus.publish_ack = lambda ack: (answered.append(ack), publish(ack))
        a1._on_command(copy, time.time())  # a late copy: answered, not acted on again
        assert a1.link.holds == 1
        assert [a["id"] for a in answered] == [cid] and answered[0]["ok"]
        a1._on_command({"cmd": "land", "id": "bad1", "agents": 5}, time.time())
        a1.bus.flush()
        assert _wait(lambda: len(g.acks_for("bad1")) == 1)
        bad = g.acks_for("bad1")[0]
        assert not bad["ok"] and bad["reason"].startswith("agents:"), bad
        assert a1.state is Lifecycle.HOLD
        a1.bus.flush()  # the late copy's answer reaches the ground, which keeps one per agent
        time.sleep(0.3)
        assert sorted(a["agent"] for a in g.acks_for(cid)) == [1, 2]
    finally:
        g.close()
        for h in (h1, h2):
            if h is not None:
                h.close()
        router.close()


def test_a_stop_ends_every_resend_and_an_older_motion_command_is_refused() -> None:
    """After a hold, land or abort — the ground's own or an operator's — no takeoff or
    goto_start is sent again (an agent that missed the takeoff must not take off while the
    fleet lands); an agent refuses a motion command first sent before a stop it acted on; a
    command for no agent (`agents=[]`) is never sent again to all."""
    import json

    from agents.wire import cmd_key
    from gcs.ground import Ground, session

    class HoldLink(FakeLink):
        def hold(self) -> None:
            pass

        def arm(self) -> None:
            raise AssertionError("armed by a takeoff sent before the stop")

    fleet = f"stop-{uuid.uuid4().hex[:6]}"
    port = free_tcp_port()
    router = session(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    client = session(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    g = Ground(fleet, router, keep_track=False, ids=[1, 2])
    try:
        time.sleep(0.5)
        takeoff = g.send("takeoff")  # agent 2 (and 1) silent: it would be sent again
        assert g.unanswered(takeoff)
        land = g.send("land", agents=[1])
        assert not g.unanswered(takeoff) and g.unanswered(land)
        goto = g.send("goto_start")
        client.put(cmd_key(fleet), json.dumps({"cmd": "hold", "id": "op1"}))  # an operator
        assert _wait(lambda: not g.unanswered(goto) and not g.unanswered(land))
        nobody = g.send("hold", agents=[])
        assert not g.unanswered(nobody)
    finally:
        g.close()
        client.close()
        router.close()
    a = AgentRuntime(CFG, 1, MemBus(), HoldLink(CFG.agents[0].start_enu_m))
    a.state = Lifecycle.HEALTHY
    acks = []
    a.bus.publish_ack = acks.append
    a._on_command({"cmd": "land", "id": "L", "sent_s": 100.0}, time.time())
    a._on_command({"cmd": "takeoff", "id": "T", "sent_s": 99.5}, time.time())
    assert a.state is Lifecycle.HEALTHY
    assert not acks[-1]["ok"] and "before a later hold, land or abort" in acks[-1]["reason"]
    a._on_command({"cmd": "goto_start", "id": "G", "sent_s": 99.9}, time.time())
    assert not acks[-1]["ok"]
