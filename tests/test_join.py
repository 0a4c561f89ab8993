"""Issue 17: a reserve joins a flying mission (`agents[i].reserve`, `gcs join`, agents.join) —
its validation, the join's law (a TBG of its own from where it is onto its moving reference,
the command continuous at both ends), and the live agents' bookkeeping end to end in one
process: the reserve waits on the ground while its neighbours fly without it, takes off on
`join`, flies in pinned to its reference alone, then its neighbours take it back into their
graph, every command continuous on the way."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml
from conftest import CONFIGS
from test_host import Clock, FakeLink, MemBus

from agents.assemble import mission_plan
from agents.config import ConfigError, parse
from agents.control.mission import (
    JOIN_MIN_S,
    JOIN_SPEED_SHARE,
    join_blend,
    join_duration,
    join_row,
    mission_velocity,
)
from agents.formation import solve_formation
from agents.runtime import AgentRuntime
from agents.wire import FLAG_JOINING, Lifecycle

DATA = yaml.safe_load((CONFIGS / "mission_ring_line.yaml").read_text())
RESERVE = 6


def _reserve_cfg(**extra):
    d = copy.deepcopy(DATA)
    d["agents"][RESERVE - 1]["reserve"] = True
    d.update(extra)
    return parse(d)


def test_a_reserve_needs_a_mission_flown_on_without_it() -> None:
    _reserve_cfg()  # valid: a mission, on_agent_loss: continue
    for extra, says in (({"on_agent_loss": "land"}, "on_agent_loss: continue"),
                        ({"mission": None, "on_agent_loss": "land"}, "needs a mission")):
        with pytest.raises(ConfigError) as e:
            _reserve_cfg(**extra)
        assert any(w == f"agents[{RESERVE - 1}].reserve" and says in m
                   for w, m in e.value.problems), e.value.problems
    # an agent that hears no one on the graph repaired around the reserves (only it flies
    # from the start): refused, it would pause until a join
    d = copy.deepcopy(DATA)
    d["agents"][0]["reserve"] = d["agents"][2]["reserve"] = True
    parse(d)  # 2's neighbours 1 and 3 are reserves: repaired around them, it hears 4 and 6
    for a in d["agents"][2:]:
        a["reserve"] = True
    with pytest.raises(ConfigError) as e:
        parse(d)
    assert any(w == "graph" and "agents [2] have no neighbour but reserves" in m
               for w, m in e.value.problems), e.value.problems
    d = copy.deepcopy(DATA)
    for a in d["agents"]:
        a["reserve"] = True
    with pytest.raises(ConfigError) as e:
        parse(d)
    assert ("agents", "every agent is a reserve: none would fly the mission") in \
        e.value.problems


def test_the_join_begins_at_rest_and_ends_on_the_mission_law() -> None:
    """r_j = h_j q_j + (1 − h_j) r: the command is 0 where the joiner hovers when the join
    begins, the mission's own at its end, and no step between periods is larger than the
    TBG's own change over a period (continuous)."""
    cfg = _reserve_cfg()
    plan = mission_plan(cfg)
    k, t_join = 1, plan.steps[1].t0_s + 5.0  # 5 s into the move
    c, _ = plan.reference(t_join, k)
    q_j = c + np.array([5.0, -4.0, -1.0])  # virtual: where it hovers, off its reference
    dur = join_duration(float(np.linalg.norm(q_j - c)), cfg.runtime.goto_speed_m_s)
    # the approach's own peak (the TBG's 1.5 d / T_j) within its share of the goto speed
    assert 1.5 * np.linalg.norm(q_j - c) / dur <= \
        JOIN_SPEED_SHARE * cfg.runtime.goto_speed_m_s + 1e-9 and dur >= JOIN_MIN_S
    join = join_row(t_join, dur, q_j)[None]
    zero, step = np.zeros((1, 3)), np.full(1, k)
    k_f = cfg.control.predefined.k_f

    def u(t, qv, j=join):
        return mission_velocity(plan, k_f, t, step, zero, zero, zero, qv[None], j)[0]

    np.testing.assert_allclose(u(t_join, q_j), 0.0, atol=1e-12)
    # flown on an ideal vehicle (q̇ = u) the joiner is on its reference at the join's end,
    # every period's command close to the last
    qv, dt, last, worst = q_j.copy(), 0.01, np.zeros(3), 0.0
    for t in np.arange(t_join, t_join + dur + 1e-9, dt):
        cmd = u(t, qv)
        worst = max(worst, float(np.linalg.norm(cmd - last)))
        last = cmd
        qv = qv + dt * cmd
    end = t_join + dur
    c_end, _ = plan.reference(end, k)
    np.testing.assert_allclose(qv, c_end, atol=0.05)
    # the command's last period of the join is the mission's law's, to within what the TBG
    # has left there: ḣ_j ≈ 6 dt / T_j² times the distance it blends over
    left = 6.0 * dt / dur**2 * 2.0 * float(np.linalg.norm(q_j - c))
    assert np.linalg.norm(u(end - dt, qv) - u(end - dt, qv, None)) < left < 0.01
    assert worst < 0.02, worst  # m/s per 10 ms
    # the rows not joining are untouched
    r, r_dot = np.ones((2, 3)), np.full((2, 3), 0.5)
    rows = np.stack([join_row(0.0, 4.0, np.zeros(3)), np.full(5, np.nan)])
    got_r, _ = join_blend(rows, 1.0, r, r_dot)
    np.testing.assert_array_equal(got_r[1], r[1])
    assert not np.allclose(got_r[0], r[0])


class Vehicle(FakeLink):
    """An ideal vehicle (q̇ = the setpoint) with PX4's modes as the agents drive them."""

    def __init__(self, pos, flying: bool) -> None:
        super().__init__(pos)
        self.telemetry.vel_enu_m_s = np.zeros(3)
        self.telemetry.armed = flying
        self.telemetry.mode = "OFFBOARD" if flying else "AUTO.LOITER"
        self.u = np.zeros(3)

    def arm(self) -> None:
        self.telemetry.armed = True

    def takeoff(self, alt_m: float) -> None:  # up at once, then PX4's hover
        self.telemetry.pos_enu_m = self.telemetry.pos_enu_m * [1, 1, 0] + [0, 0, alt_m]
        self.telemetry.mode = "AUTO.LOITER"

    def start_offboard(self) -> None:
        self.telemetry.mode = "OFFBOARD"

    def hold(self) -> None:
        self.telemetry.mode = "AUTO.LOITER"

    def land(self) -> None:
        self.telemetry.mode = "AUTO.LAND"

    def send_velocity_enu(self, u) -> None:
        super().send_velocity_enu(u)
        self.u = np.array(u, float)

    def fly(self, dt: float) -> None:
        if self.telemetry.mode == "OFFBOARD":
            self.telemetry.pos_enu_m = self.telemetry.pos_enu_m + dt * self.u
            self.telemetry.vel_enu_m_s = self.u.copy()


class Flight:
    """The ring mission in one process on ideal vehicles, `t_into` s after t0, reserve 6 on
    the ground under its start, healthy, with the fleet's t0; the others in FORMATION at their
    slots. `period()` steps every agent one control period on the test's own clock."""

    def __init__(self, monkeypatch, t_into: float, home=None) -> None:
        import test_host

        import agents.commands
        import agents.join
        import agents.runtime as runtime

        self.clock = clock = Clock()
        for mod in (runtime, agents.commands, agents.join, test_host):
            monkeypatch.setattr(mod, "time", clock)
        monkeypatch.setattr(runtime, "OFFBOARD_PRESTREAM_S", 0.0)
        self.cfg = cfg = _reserve_cfg()
        self.plan = plan = mission_plan(cfg)
        bus = MemBus()
        c, _ = plan.reference(t_into)
        slots = c - plan.steps[plan.index_at(t_into)].offsets
        if home is None:
            home = np.array(cfg.agents[RESERVE - 1].start_enu_m) * [1, 1, 0]
        self.links = [Vehicle(home if a.id == RESERVE else slots[k], a.id != RESERVE)
                      for k, a in enumerate(cfg.agents)]
        self.agents = [AgentRuntime(cfg, a.id, bus, ln) for a, ln in zip(cfg.agents, self.links,
                                                                         strict=True)]
        t0 = clock.time() - t_into
        self.acks = acks = []
        bus.publish_ack = acks.append
        for a in self.agents:
            if a.reserve:  # healthy on the ground; the fleet's start_formation keeps its t0
                a.state = Lifecycle.HEALTHY
                a._on_command({"cmd": "start_formation", "id": "s1", "t0": t0}, clock.time())
                assert acks[-1]["ok"] and a.state is Lifecycle.HEALTHY and a.t0 == t0
            else:
                a.state, a.t0, a.was_offboard = Lifecycle.FORMATION, t0, True
        self.reserve = self.agents[RESERVE - 1]
        self.dt = 1.0 / cfg.control.rate_hz
        self.sent: dict[int, list] = {a.agent_id: [] for a in self.agents}
        for a in self.agents:  # everyone heard once
            a.begin_step()
            a.pending = None
            a.end_step()

    def period(self) -> None:
        self.clock.sleep(self.dt)  # (the test's clock: a loaded machine moves no time)
        for a in self.agents:
            a.begin_step()
        solve_formation([a for a in self.agents if a.pending is not None])
        for a, ln in zip(self.agents, self.links, strict=True):
            a.end_step()
            ln.fly(self.dt)
            self.sent[a.agent_id].append((a.t0, ln.u.copy(), a.state, a.flags))

    def command(self, a, cmd: str, **kw) -> dict:
        a._on_command({"cmd": cmd, "id": f"{cmd}-{len(self.acks)}",
                       "sent_s": self.clock.time(), **kw}, self.clock.time())
        return self.acks[-1]


def test_a_reserve_waits_on_the_ground_then_joins_the_flying_mission(monkeypatch) -> None:
    f = Flight(monkeypatch, mission_plan(_reserve_cfg()).steps[1].t0_s + 4.0)  # into the move
    cfg, plan, agents, sent, dt, r6 = f.cfg, f.plan, f.agents, f.sent, f.dt, f.reserve
    clock, period = f.clock, f.period
    for _ in range(3):
        period()
    a1, a5 = agents[0], agents[4]
    for a in (a1, a5):  # its neighbours fly without it, not paused
        assert RESERVE in a.lost and RESERVE not in a.mission_used
        assert not a.flags & 2 and a.scale > 0.9  # (FLAG_FORMATION_PAUSED)
    assert np.linalg.norm(a1.link.u) > 0.1  # flying the move
    # `join` to an agent that is not a reserve: refused, said why
    got = f.command(a1, "join", agents=[1])
    assert not got["ok"] and "not a reserve" in got["reason"]
    got = f.command(r6, "join", agents=[RESERVE])
    assert got["ok"], got
    assert r6.state is Lifecycle.ARMED and r6.joining == "takeoff"
    joined_at = None
    for _ in range(int(60 / dt)):
        period()
        if joined_at is None and r6.joining is None:
            joined_at = len(sent[RESERVE])
        if joined_at is not None and len(sent[RESERVE]) > joined_at + int(3 / dt):
            break
    assert joined_at is not None, (r6.state, r6.joining, r6.link.telemetry.pos_enu_m)
    # its approach: from the hover (a first command of 0) onto its slot, no jump on the way
    mine = [(u, f) for _, u, s, f in sent[RESERVE][:joined_at - 1]
            if s is Lifecycle.FORMATION]
    assert len(mine) > 2 / dt and all(f & FLAG_JOINING for _, f in mine)
    us = np.array([u for _, u, s, _ in sent[RESERVE] if s is Lifecycle.FORMATION])
    first = next(k for k, u in enumerate(us) if np.linalg.norm(u) > 0)
    assert np.linalg.norm(us[first]) < 0.05, us[first]  # (a jump of k_f·6 m unblended)
    # no period's command far from the last: what changes it most is the barrier's own
    # chatter beside its neighbours on the 2 m ring (0.23 m/s per period here, the agents
    # already there as much)
    assert np.linalg.norm(np.diff(us, axis=0), axis=1).max() < 0.35
    # then its neighbours fly it again: the file's graph; across the change, each command
    # (its own too) goes on from the last (the change of e_v faded out)
    at = joined_at - 1  # the period its flag cleared in
    for a in (a1, a5, r6):
        if a is not r6:
            assert RESERVE not in a.lost and RESERVE in a.mission_used, a.agent_id
        u = np.array([u for _, u, _, _ in sent[a.agent_id]])
        jump = np.linalg.norm(np.diff(u[at - 1:at + 3], axis=0), axis=1).max()
        print(a.agent_id, "jump", jump)
        assert jump < 0.1, (a.agent_id, jump)
    t_now = clock.time() - r6.t0
    c, _ = plan.reference(t_now)
    slot = c - plan.steps[plan.index_at(t_now)].offsets[RESERVE - 1]
    assert np.linalg.norm(r6.link.telemetry.pos_enu_m - slot) < cfg.runtime.start_tolerance_m
    assert r6.status(r6.link.telemetry, clock.monotonic())["joining"] is None


def test_a_join_across_a_reshape_does_not_make_the_command_jump(monkeypatch) -> None:
    """Joined during the hold, its approach crosses into the reshape (new offsets): its start
    q_j moves with the offsets as q_v and r do (2 m/s of jump otherwise)."""
    plan = mission_plan(_reserve_cfg())
    f = Flight(monkeypatch, plan.steps[2].t0_s + 0.5)
    assert f.command(f.reserve, "join", agents=[RESERVE])["ok"]
    reshape_t0 = plan.steps[3].t0_s
    while f.clock.time() - f.reserve.t0 < reshape_t0 + 3.0:
        f.period()
    got = [(t0, u) for t0, u, s, _ in f.sent[RESERVE] if s is Lifecycle.FORMATION]
    assert f.reserve.joining == "approach"  # still on its way in across the boundary
    us = np.array([u for _, u in got])
    assert np.linalg.norm(np.diff(us, axis=0), axis=1).max() < 0.35


def test_a_stop_ends_a_join_and_no_join_follows_a_stop(monkeypatch) -> None:
    """An operator's hold during the join's take-off leaves the reserve hovering where it is
    (not flying on into the formation); a hold while it is armed on the ground lands it there;
    and a `join` after any stop is refused."""
    plan = mission_plan(_reserve_cfg())
    f = Flight(monkeypatch, plan.steps[1].t0_s + 4.0)
    r6 = f.reserve
    assert f.command(r6, "join", agents=[RESERVE])["ok"]
    f.period()  # armed: taking off
    assert r6.state is Lifecycle.TAKEOFF
    got = f.command(r6, "hold")
    assert got["ok"] and r6.state is Lifecycle.HOLD and r6.joining is None
    for _ in range(50):
        f.period()
    assert r6.state is Lifecycle.HOLD and not r6.flags & FLAG_JOINING
    got = f.command(r6, "join", agents=[RESERVE])
    assert not got["ok"] and "told to stop" in got["reason"], got
    # armed on the ground when the hold comes: it stays down
    f = Flight(monkeypatch, plan.steps[1].t0_s + 4.0)
    assert f.command(f.reserve, "join", agents=[RESERVE])["ok"]
    assert f.reserve.state is Lifecycle.ARMED
    got = f.command(f.reserve, "hold")
    assert got["ok"] and f.reserve.state is Lifecycle.LANDING and f.reserve.joining is None


def test_a_join_is_refused_while_the_mission_takes_the_others_over_its_column(
        monkeypatch) -> None:
    """PX4's take-off does not avoid: a reserve whose column the formation will cross while it
    climbs (here: under the move's path, 10 s ahead) is told so and stays down."""
    plan = mission_plan(_reserve_cfg())
    t = plan.steps[1].t0_s + 4.0
    c_ahead, _ = plan.reference(t + 10.0)
    slot = c_ahead - plan.steps[1].offsets[0]  # agent 1's slot 10 s ahead
    f = Flight(monkeypatch, t, home=slot * [1, 1, 0])
    got = f.command(f.reserve, "join", agents=[RESERVE])
    assert not got["ok"] and "the mission takes agent" in got["reason"], got  # (the plan)
    assert f.reserve.state is Lifecycle.HEALTHY


def test_the_simulator_flies_the_mission_with_its_reserve_on_the_ground() -> None:
    """`gcs sim` of a fleet with a reserve: it waits on the ground under its start all through
    (a join is not simulated), the others fly the mission on the graph repaired around it, as
    live before `gcs join`; every figure over the agents flying, contacts over all."""
    from gcs import simrun
    from gcs.sim import simulate

    cfg = _reserve_cfg()
    r = simulate(cfg, dynamics="ideal")
    m = simrun.metrics_of(cfg, r)
    k = RESERVE - 1
    assert np.abs(r.q[:, k] - r.q[0, k]).max() < 1e-9  # never moved
    assert r.q[0, k, 2] == 0.0
    assert m["reserves_on_the_ground"] == [RESERVE] and m["agents_lost"] == {}
    assert m["collisions"] == []
    for st in m["mission"]:
        assert st["formation_error_at_end_m"] < 0.1, st
