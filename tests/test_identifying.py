"""The agent around the fit (agents/identifying.py): at its start in GOTO_START it waits
until still, flies the manoeuvre on its position hold, fits, flies what it identified (or the
config's response, saying why), and holds the vehicle and faults where the response cannot fly
t_f; every command is recorded as it went out. The agent and its vehicle step in simulated
time, so that a loaded machine cannot change what these tests see."""

from __future__ import annotations

import numpy as np
import pytest
from test_identify import HEAVY

from agents.config import parse
from agents.control.tracking import Response
from agents.links.pymavlink_link import _cm_s
from sitl_mock.dynamics import make_dynamics


class _SimLink:
    """A vehicle for one agent: the mock's model of `airframe` stepped in real time, in 10 ms
    ticks each flying the command sent last before it (held between sends), its velocity read
    as PX4 packs it, stamped by its own clock."""

    failsafe_confirmed = True

    def __init__(self, pos, airframe: dict, clock) -> None:
        from agents.ports import Telemetry

        self.clock = clock
        self.model = make_dynamics("px4", max_substep_s=0.01, horizontal="exact", **airframe)
        self.state = self.model.init(np.array([pos], float))
        self.boot = self.last = self.clock()
        self.u = np.zeros(3)
        self.queued: list[tuple[float, np.ndarray]] = []  # (sent at, command)
        self.telemetry = Telemetry(connected=True, armed=True, mode="OFFBOARD", armable=True,
                                   home_set=True, pos_enu_m=np.array(pos, float),
                                   vel_enu_m_s=np.zeros(3))
        self.results: dict = {}
        self.sent: list[np.ndarray] = []
        self.sent_at: list[float] = []
        self.held = False
        self.path: list[np.ndarray] = []

    def poll(self):
        now = self.clock()
        while now - self.last >= 0.01:  # each tick flies the command in force at its time
            while self.queued and self.queued[0][0] <= self.last:
                self.u = self.queued.pop(0)[1]
            self.state = self.model.step(self.state, self.u[None], 0.01)
            self.last += 0.01
        tel = self.telemetry
        tel.pos_enu_m = self.state.pos_enu_m[0].copy()
        tel.vel_enu_m_s = np.array([_cm_s(int(x * 100)) for x in self.state.vel_enu_m_s[0]])
        tel.last_position_s, tel.position_boot_ms = now, round((self.last - self.boot) * 1e3)
        self.path.append(tel.pos_enu_m.copy())
        return tel

    def send_velocity_enu(self, u) -> None:
        self.queued.append((self.clock(), np.array(u, float)))
        self.sent.append(self.queued[-1][1])
        self.sent_at.append(self.queued[-1][0])

    def hold(self) -> None:
        self.held = True
        self.telemetry.mode = "AUTO.LOITER"

    def configure_failsafe(self, action) -> None:
        pass


class _Clock:
    """A clock that moves only when told: the agent's periods, and the vehicle under it, in
    simulated time, so that a loaded machine cannot change what these tests see."""

    def __init__(self) -> None:
        self.t = 1000.0

    def monotonic(self) -> float:
        return self.t

    def time(self) -> float:
        return 1.7e9 + self.t


def _identify_at_start(monkeypatch, airframe: dict, timeout_s: float = 25.0,
                       slow_poll_s: float = 0.0):
    """Agent 3 of configs/paper_tracking_live.yaml, identify on, at its start in GOTO_START, on
    a simulated vehicle, stepped at 25 Hz of simulated time until it is READY or FAULT (the fit,
    on its worker thread, is waited for in real time)."""
    import concurrent.futures

    import yaml
    from conftest import CONFIGS
    from test_host import MemBus

    import agents.runtime
    from agents.runtime import AgentRuntime
    from agents.wire import Lifecycle

    clock = _Clock()
    monkeypatch.setattr(agents.runtime, "time", clock)
    data = yaml.safe_load((CONFIGS / "paper_tracking_live.yaml").read_text())
    data["vehicles"]["response"]["identify"] = True
    cfg = parse(data)
    start = cfg.agents[cfg.index_of(3)].start_enu_m
    link = _SimLink(start, airframe, clock.monotonic)
    if slow_poll_s:  # a period whose reading takes this long: its command goes out later
        poll = link.poll

        def slow():
            got = poll()
            clock.t += slow_poll_s
            return got

        link.poll = slow
    a = AgentRuntime(cfg, 3, MemBus(), link)
    a.state, a.was_offboard = Lifecycle.GOTO_START, True
    end = clock.t + timeout_s
    while a.state is Lifecycle.GOTO_START and clock.t < end:
        a.step()
        if a.identify.future is not None and not a.identify.done:
            concurrent.futures.wait([a.identify.future], timeout=60.0)
        clock.t += 0.04
    return a, link, np.array(start, float)


def test_an_agent_identifies_its_vehicle_at_its_start_then_reports_ready(monkeypatch) -> None:
    """The lifecycle around the fit: the agent waits until still, flies the manoeuvre on its
    position hold (never further from its start than the manoeuvre's bound), fits, flies the
    identified response from then on, says so in its status, and only then is READY."""
    from agents.wire import Lifecycle

    a, link, start = _identify_at_start(monkeypatch, HEAVY)
    assert a.state is Lifecycle.READY, (a.state, a.reason, a.identify.status())
    rep = a.status(a.link.poll(), 0.0)["response"]
    assert rep["source"] == "identified", rep
    got = a.params.tracking.response
    assert got is a.identify.result.response
    for name, want in HEAVY.items():
        assert getattr(got, name) == pytest.approx(want, rel=0.1, abs=0.01), (name, rep)
    far = float(np.linalg.norm(np.array(link.path) - start, axis=1).max())
    assert far <= a.identify.excitation.excursion_m + 0.02, far
    assert not link.held


def test_a_fit_that_fails_flies_the_configs_response_and_says_why(monkeypatch) -> None:
    import agents.identifying
    from agents.wire import Lifecycle

    def broken(rec, base):
        raise RuntimeError("no")

    monkeypatch.setattr(agents.identifying, "_fit", broken)
    a, _, _ = _identify_at_start(monkeypatch, {})
    assert a.state is Lifecycle.READY
    assert a.params.tracking.response == Response()
    assert "fit failed" in a.identify.status()["reason"]


def test_a_vehicle_too_slow_for_tf_is_held_and_the_agent_faults_saying_why(monkeypatch) -> None:
    """A vehicle whose identified response cannot fly t_f = 4 s from agent 3's start within
    the limits: the agent puts it in PX4's own hold (not left to the offboard-loss failsafe)
    and faults before any formation, naming the shortest t_f."""
    from agents.wire import Lifecycle

    a, link, _ = _identify_at_start(monkeypatch, {"tau_accel_s": 1.2, "tau_z_s": 0.9})
    assert a.state is Lifecycle.FAULT, (a.state, a.identify.status())
    assert link.held and "needs t_f ≥" in a.reason, a.reason


def test_each_command_is_recorded_when_it_went_out(monkeypatch) -> None:
    """On a loaded machine a period's start and its send can be far apart (here the vehicle's
    reading takes 15 ms of each 40 ms period): the manoeuvre's commands are recorded at the
    times the vehicle got them, not at their periods' starts."""
    a, link, _ = _identify_at_start(monkeypatch, HEAVY, slow_poll_s=0.015)
    t_cmd = np.asarray(a.identify.rec.t_cmd)
    assert t_cmd.size > 50
    assert np.isin(t_cmd, np.asarray(link.sent_at)).all()
