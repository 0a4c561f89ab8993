"""Issue 17: a mission (`mission:` in the fleet file) — its validation, its plan on the common
clock, the mission law (each step in its predefined time, the command continuous across steps),
the graph repaired around lost agents, the live agent's bookkeeping, and `gcs sim` of the
mission config step by step."""

from __future__ import annotations

import copy
import dataclasses
import time

import numpy as np
import pytest
import yaml
from conftest import CONFIGS
from test_host import FakeLink, MemBus

from agents.assemble import mission_plan
from agents.config import ConfigError, load, parse
from agents.control.consensus import consensus_error
from agents.control.mission import (
    PIN_WEIGHT,
    SEPTIC_PEAK,
    leg_peak_speed,
    mission_velocity,
    offset_change,
    repaired_weights,
    step_latch,
)
from agents.runtime import AgentRuntime
from agents.wire import Lifecycle

CONFIG = CONFIGS / "mission_ring_line.yaml"
DATA = yaml.safe_load(CONFIG.read_text())


def _with(mission, **extra) -> dict:
    d = copy.deepcopy(DATA)
    d["mission"] = mission
    d.update(extra)
    return d


def _problems(d: dict) -> list[tuple[str, str]]:
    with pytest.raises(ConfigError) as e:
        parse(d)
    return e.value.problems


# ---- the fleet file ---------------------------------------------------------------------------
def test_the_mission_config_is_valid_and_every_config_without_one_keeps_its_single_form() -> None:
    cfg = load(CONFIG)
    assert [next(iter(type(s).model_fields)) for s in cfg.mission] == \
        ["form", "move", "hold", "reshape", "land"]
    for path in sorted(CONFIGS.glob("*.yaml")):
        if path != CONFIG:
            assert mission_plan(load(path)) is None, path.name


@pytest.mark.parametrize(("mission", "extra", "where", "says"), [
    ([{"fly": {}}], {}, "mission[0]", "one of form:, move:"),
    ([{"form": {}, "land": {}}], {}, "mission[0]", "one of form:"),
    ([{"form": {}}, {"move": {"through_enu_m": [[1, 2, 3]]}}], {}, "mission[1].move",
     "speed_m_s or leg_s"),
    ([{"form": {}}, {"move": {"through_enu_m": [[1, 2, 3]], "leg_s": [1, 2]}}], {},
     "mission[1].move", "2 durations for 1 waypoints"),
    ([{"form": {}}, {"reshape": {"tf_s": -1, "shape": {"kind": "line"}}}], {},
     "mission[1].reshape.tf_s", "greater than 0"),
    ([{"form": {}}, {"reshape": {"tf_s": 5}}], {}, "mission[1].reshape", "shape or offsets"),
    ([{"form": {}}, {"reshape": {"tf_s": 5, "shape": {"kind": "star"}}}], {},
     "mission[1].reshape.shape.kind", ""),
    ([{"move": {"through_enu_m": [[1, 2, 3]], "speed_m_s": 1}}], {}, "mission[0]",
     "first step must be form"),
    ([{"form": {}}, {"land": {}}, {"hold": {"s": 1}}], {}, "mission[1]", "last step"),
    ([{"form": {}}, {"reshape": {"tf_s": 5, "offsets": {1: [0, 0, 0]}}}], {},
     "mission[1].reshape.offsets", "missing [2, 3, 4, 5, 6]"),
    ([{"form": {}}, {"reshape": {"tf_s": 5, "shape": {"kind": "line", "spacing_m": 0.5}}}],
     {}, "mission[1].reshape", "inside the agents' safety distance"),
    ([{"form": {"at_enu_m": [6.0, 4.9, 3.0]}}], {}, "mission[0].form", "obstacle o1"),
    ([{"form": {"at_enu_m": [40.0, 0.0, 3.0]}}], {}, "mission[0].form", "outside runtime.geofence"),
    # a waypoint is a stop too (each leg ends at rest there)
    ([{"form": {}}, {"move": {"through_enu_m": [[0, 40, 3], [0, 0, 3]], "speed_m_s": 1.0}}], {},
     "mission[1].move", "outside runtime.geofence"),
    # faster than the velocity limits (3 m/s horizontal)
    ([{"form": {}}, {"move": {"through_enu_m": [[10, 0, 3]], "speed_m_s": 20.0}}], {},
     "mission[1].move", "the velocity limits allow 3.00"),
    ([{"form": {}}, {"move": {"through_enu_m": [[20, 0, 3]], "leg_s": [0.5]}}], {},
     "mission[1].move", "a leg asks for"),
    ([{"form": {"tf_s": 1.0, "at_enu_m": [25, 0, 3]}}], {}, "mission[0].form.tf_s", "tf_s ≥"),
    ([{"form": {}}, {"reshape": {"tf_s": 0.2, "shape": {"kind": "line", "spacing_m": 2.0}}}],
     {}, "mission[1].reshape.tf_s", "tf_s ≥"),
    ([{"form": {}}, {"reshape": {"tf_s": 5, "shape": {"kind": "line", "axis_enu": [0, 0, 0]}}}],
     {}, "mission[1].reshape.shape", "axis_enu must not be zero"),
])
def test_a_bad_mission_is_refused_naming_its_yaml_path(mission, extra, where, says) -> None:
    got = _problems(_with(mission, **extra))
    assert any(p == where and says in m for p, m in got), got


def test_a_mission_needs_the_predefined_law_and_continue_needs_a_mission() -> None:
    d = _with(DATA["mission"])
    d["control"] = {**d["control"], "law": "finite"}
    assert any(p == "control.law" for p, _ in _problems(d))
    d = copy.deepcopy(DATA)
    del d["mission"]
    assert any(p == "on_agent_loss" for p, _ in _problems(d))


# ---- the plan ---------------------------------------------------------------------------------
def test_the_plan_puts_every_step_on_the_common_clock() -> None:
    cfg = load(CONFIG)
    plan = mission_plan(cfg)
    form, move, hold, reshape, land = plan.steps
    assert (form.t0_s, form.t1_s, form.tf_s) == (0.0, 15.0, 15.0)
    np.testing.assert_allclose(form.point, [0, 0, 3])
    # its `shape: ring`: the agents' offsets, which the file gives to 6 decimals
    np.testing.assert_allclose(form.offsets, cfg.offsets_enu_m(), atol=1e-6)
    # each leg at most the speed asked (its peak, at mid-leg), from rest to rest
    for leg in move.legs:
        assert leg_peak_speed(leg) == pytest.approx(1.2)
    assert move.t1_s == pytest.approx(15.0 + 2 * SEPTIC_PEAK * np.hypot(10, 6) / 1.2)
    assert (hold.t0_s, hold.t1_s) == (move.t1_s, move.t1_s + 3.0)
    assert reshape.tf_s == 15.0 and land.t0_s == land.t1_s == plan.end_s
    # the line: 2 m apart along x about the point, each agent to its nearest slot
    slots = reshape.end_point - reshape.offsets
    np.testing.assert_allclose(sorted(slots[:, 0]), [15, 17, 19, 21, 23, 25], atol=1e-9)
    np.testing.assert_allclose(slots[:, 1:], [[0, 3]] * 6, atol=1e-9)
    # the reference: continuous, at rest at every waypoint and at the step's ends
    ts = np.linspace(0, plan.end_s, 20001)
    c = np.array([plan.reference(t)[0] for t in ts])
    cd = np.array([plan.reference(t)[1] for t in ts])
    assert np.abs(np.diff(c, axis=0)).max() < 0.01
    for t in (move.t0_s, move.legs[0].t1_s, move.t1_s):
        assert np.linalg.norm(plan.reference(t)[1]) < 1e-9
    assert np.linalg.norm(cd, axis=1).max() == pytest.approx(1.2, rel=1e-3)
    np.testing.assert_allclose(plan.reference(move.t1_s + 1)[0], [20, 0, 3])


def test_the_default_form_point_is_the_consensus_point_of_the_starts() -> None:
    d = _with([{"form": None}, {"land": None}])
    cfg = parse(d)
    plan = mission_plan(cfg)
    np.testing.assert_allclose(plan.steps[0].point,
                               (cfg.starts_enu_m() + cfg.offsets_enu_m()).mean(axis=0))
    assert plan.steps[0].tf_s == cfg.control.predefined.tf_s


# ---- the law -----------------------------------------------------------------------------------
def _ring(n=6):
    nbr = np.array([[(i - 1) % n, (i + 1) % n] for i in range(n)])
    return nbr, np.ones((n, 2))


def test_on_its_reference_the_mission_law_commands_the_reference_velocity() -> None:
    """A virtual agent exactly on r_i(t): every feedback term is 0 and the command is ṙ_i — in
    a form or reshape (the TBG path from the latched start) and in a move (ċ)."""
    plan = mission_plan(load(CONFIG))
    nbr, w = _ring()
    k_f = 1.0
    # a move, mid-leg: all at c(t) (formed), the command is ċ for every agent
    t = plan.steps[1].legs[0].t0_s + 5.0
    c, cd = plan.reference(t, 1)
    qv = np.tile(c, (6, 1))
    u = mission_velocity(plan, k_f, t, np.full(6, 1), consensus_error(qv, qv[nbr], w),
                         np.zeros((6, 3)), qv, qv)
    np.testing.assert_allclose(u, np.tile(cd, (6, 1)), atol=1e-12)
    # the reshape: latched at its start from the line's slots' predecessors, then on the path
    k, st = 3, plan.steps[3]
    dv = offset_change(plan, k)
    e_dv = consensus_error(dv, dv[nbr], w)
    e0, q0 = step_latch(plan, k, np.arange(6), None, None, e_dv)
    from agents.control.consensus import tbg_scalar

    tau = 4.0
    h, dh = tbg_scalar(tau, st.tf_s)
    r = h * q0 + (1 - h) * st.point
    u = mission_velocity(plan, k_f, st.t0_s + tau, np.full(6, k), consensus_error(r, r[nbr], w),
                         e0, q0, r)
    np.testing.assert_allclose(u, dh * (q0 - st.point), atol=1e-9)


def test_the_command_is_continuous_across_a_reshape_even_off_the_reference() -> None:
    """Left 0.3 m off its reference by the step before (a column's detour), the fleet begins
    the reshape: the command just before and just after its start differ by nothing (the new
    offsets' jump in e_v is latched, and the pin goes on from the old slot)."""
    plan = mission_plan(load(CONFIG))
    nbr, w = _ring()
    hold, k = plan.steps[2], 3
    c = hold.end_point
    rng = np.random.default_rng(3)
    pos = c - hold.offsets + rng.normal(0, 0.3, (6, 3))  # off the slots
    qv_old = pos + hold.offsets
    before = mission_velocity(plan, 1.0, hold.t1_s - 1e-9, np.full(6, 2),
                              consensus_error(qv_old, qv_old[nbr], w), np.zeros((6, 3)),
                              qv_old, qv_old)
    qv_new = pos + plan.steps[k].offsets
    dv = offset_change(plan, k)
    e0, q0 = step_latch(plan, k, np.arange(6), qv_new, consensus_error(qv_new, qv_new[nbr], w),
                        consensus_error(dv, dv[nbr], w))
    after = mission_velocity(plan, 1.0, plan.steps[k].t0_s, np.full(6, k),
                             consensus_error(qv_new, qv_new[nbr], w), e0, q0, qv_new)
    assert np.abs(before).max() > 0.1  # a command that pulls back to the reference
    np.testing.assert_allclose(after, before, atol=1e-9)


def test_a_pinned_ideal_fleet_reaches_each_step_in_its_predefined_time_on_a_broken_graph() -> None:
    """Integrators flying the mission law at 25 Hz, agent 3 lost at the start of the move and
    its edges dropped (no repair: the graph in two pieces): every step still ends on its
    reference — the pin makes each agent converge on any graph."""
    cfg = load(CONFIG)
    plan = mission_plan(cfg)
    nbr, w = _ring()
    dt, k_f = 0.04, cfg.control.predefined.k_f
    pos = cfg.starts_enu_m().copy()
    state_k = np.full(6, -1)
    e0 = q0 = np.zeros((6, 3))
    errs = {}
    alive = np.ones(6, bool)
    for t in np.arange(0.0, plan.end_s + dt / 2, dt):
        k = plan.index_at(t)
        if plan.steps[k].kind == "move" and alive[2]:
            alive[2] = False
        ww = w * alive[nbr] * alive[:, None]
        off = plan.steps[k].offsets
        qv = pos + off
        e_v = consensus_error(qv, qv[nbr], ww)
        if state_k[0] != k:
            dv = offset_change(plan, k)
            e0, q0 = step_latch(plan, k, np.arange(6), qv, e_v, consensus_error(dv, dv[nbr], ww))
            state_k[:] = k
        u = mission_velocity(plan, k_f, t, state_k, e_v, e0, q0, qv)
        u[~alive] = 0.0
        pos = pos + dt * u
        for j, st in enumerate(plan.steps):
            if abs(t - (st.t1_s - dt)) < dt / 2:
                c, _ = plan.reference(st.t1_s, j)
                errs[st.kind] = np.linalg.norm((pos + st.offsets - c)[alive], axis=1).max()
    assert errs["form"] < 0.02 and errs["reshape"] < 0.02, errs
    assert errs["move"] < 0.05 and errs["hold"] < 0.05, errs


# ---- the graph, repaired ----------------------------------------------------------------------
def test_a_lost_neighbour_is_replaced_by_its_own_neighbours_keeping_the_degree() -> None:
    ring = {i: [((i - 2) % 6 + 1, 1.0), (i % 6 + 1, 1.0)] for i in range(1, 7)}
    assert repaired_weights(ring, 2, set()) == [(1, 1.0), (3, 1.0)]
    assert repaired_weights(ring, 2, {3}) == [(1, 1.0), (4, 1.0)]
    assert repaired_weights(ring, 4, {3}) == [(2, 1.0), (5, 1.0)]  # symmetric
    # a chain of losses is followed on
    assert repaired_weights(ring, 2, {3, 4}) == [(1, 1.0), (5, 1.0)]
    # a hub: its edge shared among its other neighbours, the degree kept
    star = {0: [(1, 1.0), (2, 1.0), (3, 1.0)], 1: [(0, 1.0), (2, 0.5)], 2: [(0, 1.0), (1, 0.5)],
            3: [(0, 1.0)]}
    got = dict(repaired_weights(star, 1, {0}))
    assert got == {2: pytest.approx(0.5 + 0.5), 3: pytest.approx(0.5)}
    assert sum(got.values()) == pytest.approx(sum(w for _, w in star[1]))
    assert repaired_weights(star, 3, {0}) == [(1, 0.5), (2, 0.5)]
    # weighted: the substitute edge weighs the same from both ends (min of the two lost edges)
    chain = {1: [(2, 1.0)], 2: [(1, 1.0), (3, 2.0)], 3: [(2, 2.0)]}
    assert repaired_weights(chain, 1, {2}) == [(3, 1.0)]
    assert repaired_weights(chain, 3, {2}) == [(1, 1.0)]


def test_a_live_agent_repairs_its_graph_when_a_neighbour_goes_silent_and_flies_on() -> None:
    cfg = load(CONFIG)
    plan = mission_plan(cfg)
    bus = MemBus()
    slots = plan.steps[0].point - cfg.offsets_enu_m()
    agents = [AgentRuntime(cfg, a.id, bus, FakeLink(p)) for a, p in zip(cfg.agents, slots,
                                                                          strict=True)]
    t0 = time.time() - (plan.steps[1].t0_s + 2.0)  # two seconds into the move
    for a in agents:
        a.state, a.t0, a.was_offboard = Lifecycle.FORMATION, t0, True
    for a in agents:
        a.begin_step()
        a.pending = None
        a.end_step()
    a2 = agents[1]
    a2.begin_step()
    assert a2.pending.gate > 0 and a2.ctrl.step_k[0] == 1  # flying the move
    assert a2.mission_used == [1, 3]
    b3, _ = bus.latest_[3]
    bus.latest_[3] = (b3, time.monotonic() - 2 * cfg.bus.neighbour_timeout_s)  # silent
    a2.pending = None
    a2.begin_step()
    assert a2.lost == {3} and a2.mission_used == [1, 4]
    assert a2.pending.gate > 0  # not paused: the mission goes on
    # its neighbours' virtual positions are their positions with the step's offsets
    b4, _ = bus.latest_[4]
    k4 = a2.mission_used.index(4)
    np.testing.assert_allclose(a2.pending.nbrs[k4], b4.pos_enu_m + plan.steps[1].offsets[3],
                               atol=0.05)
    # every neighbour lost, repaired ones too: isolated, it pauses (it may be the one cut off)
    for j in (1, 4, 5, 6):
        b, _ = bus.latest_[j]
        bus.latest_[j] = (b, time.monotonic() - 2 * cfg.bus.neighbour_timeout_s)
    a2.pending = None
    a2.begin_step()
    assert a2.pending.gate == 0.0


def _flying(cfg, t_into_s: float, positions=None):
    plan = mission_plan(cfg)
    bus = MemBus()
    slots = plan.steps[0].point - cfg.offsets_enu_m() if positions is None else positions
    agents = [AgentRuntime(cfg, a.id, bus, FakeLink(p)) for a, p in zip(cfg.agents, slots,
                                                                          strict=True)]
    for a in agents:
        a.state, a.t0, a.was_offboard = Lifecycle.FORMATION, time.time() - t_into_s, True
    for _ in range(2):  # everyone heard (in the first round, the later ones not yet)
        for a in agents:
            a.begin_step()
            a.pending = None
            a.end_step()
    assert all(not a.lost for a in agents)
    return agents, bus


def _period(a) -> np.ndarray:
    from agents.formation import solve_formation

    a.begin_step()
    solve_formation([a])
    return a.link.sent[-1]


def test_a_neighbour_that_holds_or_lands_pauses_the_mission_and_a_loss_repairs_only_on_continue(
        ) -> None:
    cfg = load(CONFIG)
    agents, bus = _flying(cfg, 20.0)
    a2 = agents[1]
    b3, m3 = bus.latest_[3]
    bus.latest_[3] = (dataclasses.replace(b3, lifecycle=Lifecycle.HOLD), m3)  # a hold
    a2.begin_step()
    assert a2.pending.gate == 0.0 and a2.lost == set()
    a2.pending = None
    # in FAULT, then landed by the ground: lost all along (the mission goes on)
    for life in (Lifecycle.FAULT, Lifecycle.LANDING, Lifecycle.LANDED):
        bus.latest_[3] = (dataclasses.replace(b3, lifecycle=life), time.monotonic())
        a2.begin_step()
        assert a2.pending.gate > 0.0 and a2.lost == {3}, life
        a2.pending = None
    # silent, with on_agent_loss: land (the fleet is landed on a loss): paused, not repaired
    landing = cfg.model_copy(update={"on_agent_loss": "land"})
    agents, bus = _flying(landing, 20.0)
    b3, _ = bus.latest_[3]
    bus.latest_[3] = (b3, time.monotonic() - 2 * cfg.bus.neighbour_timeout_s)
    agents[1].begin_step()
    assert agents[1].pending.gate == 0.0 and agents[1].mission_used == [1]


def test_the_first_form_latches_with_its_neighbours_heard() -> None:
    """With on_agent_loss: land an agent waits for every neighbour (as (32) does); with
    continue a neighbour silent at the start is lost, and the agent latches and flies on the
    repaired graph (it would otherwise sit out the whole form)."""
    for policy, latched in (("land", False), ("continue", True)):
        cfg = load(CONFIG).model_copy(update={"on_agent_loss": policy})
        agents, bus = _flying(cfg, 0.5, cfg.starts_enu_m())
        a2 = agents[1]
        a2.ctrl = a2.ctrl._replace(step_k=np.full(1, -1))  # not latched yet
        b3, _ = bus.latest_[3]
        bus.latest_[3] = (b3, time.monotonic() - 2 * cfg.bus.neighbour_timeout_s)
        a2.begin_step()
        assert (a2.ctrl.step_k[0] == 0) == latched, policy
        a2.pending = None
        bus.latest_[3] = (b3, time.monotonic())
        a2.begin_step()
        assert a2.ctrl.step_k[0] == 0


def test_a_loss_in_the_middle_of_a_form_does_not_make_the_command_jump() -> None:
    """Agent 3 faults 6 s into the first form (its beacons still fresh: no stale-data speed cap
    in the way), the agents still far from their slots: agent 2's graph is repaired (3 → 4)
    and its command goes on from where it was."""
    cfg = load(CONFIG)
    agents, bus = _flying(cfg, 0.0, cfg.starts_enu_m())
    for a in agents:  # latched at the start (everyone heard); then 6 s on
        a.begin_step()
        a.pending = None
        a.end_step()
        assert a.ctrl.step_k[0] == 0
        a.t0 -= 6.0
    a2 = agents[1]
    before = _period(a2)
    b3, m3 = bus.latest_[3]
    bus.latest_[3] = (dataclasses.replace(b3, lifecycle=Lifecycle.FAULT), m3)
    after = _period(a2)
    assert a2.mission_used == [1, 4]
    assert np.linalg.norm(before) > 0.05
    assert np.linalg.norm(after - before) < 0.01, (before, after)


def test_a_lost_agent_counts_in_the_contacts_until_it_is_lost() -> None:
    from gcs.metrics import mission_steps

    cfg = load(CONFIG)
    plan = mission_plan(cfg)
    t = np.arange(0.0, plan.end_s, 0.1)
    q = np.broadcast_to(plan.steps[0].point - cfg.offsets_enu_m(), (t.size, 6, 3)).copy()
    touch = (t > 19.65) & (t < 19.85)
    q[touch, 1] = q[touch, 0] + [0.3, 0.0, 0.0]  # agents 1 and 2 touch at 19.7 s
    q[t > 23.0, 1] = q[0, 0]  # agent 2's last beacons, after it was lost, on top of agent 1
    radii = np.full(6, 0.25)
    steps = mission_steps(plan, t, q, np.zeros_like(q), radii, [], cfg.ids, {2: 23.0})
    move = next(s for s in steps if s["kind"] == "move")
    assert [(c["agents"], round(c["t_s"], 1)) for c in move["contacts"]] == [([1, 2], 19.7)]


# ---- gcs sim -----------------------------------------------------------------------------------
def test_gcs_sim_flies_the_mission_config_step_by_step(tmp_path) -> None:
    from gcs.figures import write_figures
    from gcs.sim import simulate
    from gcs.simrun import metrics_of

    cfg = load(CONFIG)
    r = simulate(cfg)
    m = metrics_of(cfg, r)
    drawn = write_figures(r, cfg, tmp_path)
    fig = tmp_path / "mission_steps.png"
    assert fig in drawn and fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    steps = {s["kind"]: s for s in m["mission"]}
    assert m["collisions"] == [] and all(s["contacts"] == [] for s in m["mission"])
    tol = cfg.simulation.tolerance_m
    assert steps["form"]["formation_error_at_end_m"] <= tol
    assert steps["reshape"]["formation_error_at_end_m"] <= tol
    assert steps["reshape"]["slot_error_at_end_m"] <= tol
    assert steps["move"]["formation_error_at_end_m"] <= tol
    # continuous across every step's start (the avoidance's own turns at the columns are
    # within the move, not at its ends)
    for s in m["mission"][1:]:
        assert s["command_jump_at_start_m_s"] < 0.05, s
    assert PIN_WEIGHT * cfg.control.predefined.k_f > 0


# ---- amended in flight (gcs goto | reshape | mission) ------------------------------------------
def _steps(raw):
    from agents.mission_amend import parse_steps

    return parse_steps(raw)


def test_an_amendment_takes_over_at_the_next_step_boundary_keeping_what_was_flown() -> None:
    from agents.mission_amend import amend, digest, kind_of

    cfg = load(CONFIG)
    t0 = 1000.0
    old = mission_plan(cfg)
    goto = _steps([{"move": {"through_enu_m": [[20.0, 6.0, 3.0]], "speed_m_s": 1.0}}])
    # sent 20 s into the mission (in the move): the move finishes, then the new leg
    steps, plan = amend(cfg, cfg.mission, t0, t0 + 22.0, goto, now_unix=t0 + 20.0)
    assert [kind_of(s) for s in steps] == ["form", "move", "move", "land"]
    for a, b in zip(old.steps[:2], plan.steps[:2], strict=True):
        assert (a.t0_s, a.t1_s) == (b.t0_s, b.t1_s)
        np.testing.assert_array_equal(a.offsets, b.offsets)
    new = plan.steps[2]
    assert new.t0_s == old.steps[1].t1_s
    np.testing.assert_allclose(new.legs[0].start, [20, 0, 3])
    np.testing.assert_allclose(plan.reference(plan.end_s)[0], [20, 6, 3])
    assert digest(steps) != digest(cfg.mission)
    # the same inputs give the same amendment (every agent computes it alike)
    again, _ = amend(cfg, cfg.mission, t0, t0 + 22.0, goto, now_unix=t0 + 21.0)
    assert digest(again) == digest(steps)
    # after the mission's end: held until not_before, then the new steps
    late = old.end_s + 10.0
    steps, plan = amend(cfg, cfg.mission, t0, t0 + late, goto, now_unix=t0 + late - 2.0)
    assert [kind_of(s) for s in steps] == ["form", "move", "hold", "reshape", "hold", "move",
                                           "land"]
    assert plan.steps[5].t0_s == pytest.approx(late)


def test_an_amendment_that_cannot_be_flown_is_refused_with_why() -> None:
    from agents.mission_amend import AmendRefused, amend

    cfg = load(CONFIG)
    t0 = 1000.0
    into_o1 = _steps([{"move": {"through_enu_m": [[6.0, 4.9, 3.0]], "speed_m_s": 1.0}}])
    with pytest.raises(AmendRefused, match=r"steps\[0\].move: agent 4's slot .* obstacle o1"):
        amend(cfg, cfg.mission, t0, t0 + 22.0, into_o1, now_unix=t0 + 20.0)
    fine = _steps([{"hold": {"s": 2}}])
    # a copy later than its not_before still takes over where it was to (the move's end is
    # ahead); one whose boundary has passed is refused
    amend(cfg, cfg.mission, t0, t0 + 22.0, fine, now_unix=t0 + 23.0)
    with pytest.raises(AmendRefused, match="ago"):
        amend(cfg, cfg.mission, t0, t0 + 22.0, fine, now_unix=t0 + 57.6)
    # amendments apply in order: one made on another mission is refused
    with pytest.raises(AmendRefused, match="amends mission 0123"):
        amend(cfg, cfg.mission, t0, t0 + 22.0, fine, now_unix=t0 + 20.0, base="0123")
    with pytest.raises(AmendRefused, match=r"steps\[1\]: land: must be the last"):
        amend(cfg, cfg.mission, t0, t0 + 22.0, _steps([{"hold": {"s": 1}}, {"land": None},
                                                       {"hold": {"s": 1}}]), now_unix=t0 + 20)
    with pytest.raises(AmendRefused, match="no step"):
        amend(cfg, cfg.mission, t0, t0 + 22.0, _steps([{"land": None}]), now_unix=t0 + 20.0)
    with pytest.raises(AmendRefused, match=r"steps\[0\]"):
        _steps([{"fly": {}}])


def test_an_agent_flies_an_amendment_it_is_sent_and_says_so_in_its_status() -> None:
    cfg = load(CONFIG)
    plan = mission_plan(cfg)
    bus = MemBus()
    a1 = AgentRuntime(cfg, 1, bus, FakeLink(plan.steps[0].point - cfg.offsets_enu_m()[0]))
    a1.state, a1.t0, a1.was_offboard = Lifecycle.FORMATION, time.time() - 20.0, True
    before = a1.mission_digest
    acks = []
    bus.publish_ack = acks.append
    a1._on_command({"cmd": "mission", "id": "m1", "sent_s": time.time(),
                    "not_before": time.time() + 2.0,
                    "steps": [{"reshape": {"shape": {"kind": "grid", "spacing_m": 2.5},
                                           "tf_s": 10.0}}]}, time.time())
    assert acks[-1]["ok"], acks[-1]
    assert a1.mission_digest != before
    assert [s.kind for s in a1.params.mission.steps] == ["form", "move", "reshape", "land"]
    st = a1.status(a1.link.telemetry, time.monotonic())["mission"]
    assert st["digest"] == a1.mission_digest and st["kind"] == "move"
    # refused: not flying (the same command to an agent that holds)
    a1.state = Lifecycle.HOLD
    a1._on_command({"cmd": "mission", "id": "m2", "sent_s": time.time(),
                    "not_before": time.time() + 2.0, "steps": [{"hold": {"s": 1.0}}]},
                   time.time())
    assert not acks[-1]["ok"] and "not flying" in acks[-1]["reason"]
    # to some agents only: refused (every agent flies one mission, or they fly apart)
    a1.state = Lifecycle.FORMATION
    a1._on_command({"cmd": "mission", "id": "m3", "sent_s": time.time(), "agents": [2],
                    "not_before": time.time() + 2.0, "steps": [{"hold": {"s": 1.0}}]},
                   time.time())
    assert not acks[-1]["ok"] and "whole fleet" in acks[-1]["reason"]


def test_a_stop_to_some_agents_leaves_the_others_resends() -> None:
    from gcs.ground import Ground, free_tcp_port, session

    zs = session(mode="router", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"])
    g = Ground("resend", zs, keep_track=False, ids=[1, 2, 3])
    try:
        cid = g.send("mission", steps=[], not_before=0.0)
        takeoff = g.send("takeoff")
        g.send("land", agents=[3])  # the launcher landing a lost agent's vehicle
        assert g._pending[cid][1] == {1, 2}
        assert not g.unanswered(takeoff)  # (a motion command stops for everyone)
        g.send("hold")  # the whole fleet
        assert cid not in g._pending
    finally:
        g.close()
        zs.close()


def test_the_launcher_ends_a_mission_whose_agents_fly_different_ones() -> None:
    import threading

    from gcs.mission_watch import DISAGREE_S, MissionAgreement
    from gcs.supervise import MissionFailed

    cfg = load(CONFIG)

    from types import SimpleNamespace

    G = SimpleNamespace(lock=threading.Lock(), status={})  # the ground's part it reads

    t0 = time.time() - 20.0
    agreed = MissionAgreement(cfg, t0)
    first = agreed.digest
    cmd = {"cmd": "mission", "id": "x", "not_before": time.time() + 2.0, "sent_s": time.time(),
           "steps": [{"hold": {"s": 1.0}}], "base": first}
    agreed.follow([cmd], {}.get)  # no agent has answered yet: not followed
    assert agreed.digest == first
    agreed.follow([], {"x": True}.get)  # an agent accepted it

    assert agreed.digest != first  # the move finishes, then the new hold (the file's dropped)
    assert [s.kind for s in agreed.plan.steps] == ["form", "move", "hold", "land"]
    G.status = {i: {"mission": {"digest": agreed.digest}} for i in cfg.ids}
    agreed.check(G, cfg.ids)
    G.status[4] = {"mission": {"digest": first}}  # the amendment did not reach agent 4
    agreed.check(G, cfg.ids)  # said once: not yet
    agreed._since[4] -= DISAGREE_S
    with pytest.raises(MissionFailed, match=r"agents \[4\] fly another mission"):
        agreed.check(G, cfg.ids)
    agreed.check(G, cfg.ids, lost={4})  # a lost agent is not asked


def test_the_dashboard_shows_the_mission_step_and_its_reference(tmp_path) -> None:
    """The dashboard follows the mission on the common clock (and the operator's amendments
    it hears): each step said in the log, the reference point in the scene, the slots drawn
    with the step's offsets."""
    from test_dashboard import read_rrd

    from gcs.dashboard import Dashboard
    from gcs.fleetlog import open_fleet_log
    from gcs.ground import free_tcp_port, session

    cfg = load(CONFIG)
    cfg = cfg.model_copy(update={"bus": cfg.bus.model_copy(update={"insecure": True})})
    plan = mission_plan(cfg)
    port = free_tcp_port()
    router = session(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    fl, _ = open_fleet_log(cfg, tmp_path / "run.rrd", live=True)
    dash = Dashboard(cfg, router, fl)
    t0 = time.time()
    dash.t0 = t0
    try:
        for t in (1.0, 20.0, plan.steps[3].t0_s + 1.0):
            dash.tick(now=t0 + t)
        np.testing.assert_allclose(fl.offsets, plan.steps[3].offsets)
        dash.close()
    finally:
        router.close()
    rec = read_rrd(tmp_path / "run.rrd")
    ref = np.array([p[0] for p in rec["/world/mission/reference"]["Points3D:positions"]])
    np.testing.assert_allclose(ref[0], plan.reference(1.0)[0], atol=1e-5)
    np.testing.assert_allclose(ref[1], plan.reference(20.0)[0], atol=1e-5)
    text = " ".join(t for row in rec["/log"]["TextLog:text"] for t in row)
    for k, kind in ((1, "form"), (2, "move"), (4, "reshape")):
        assert f"mission step {k}/5: {kind}" in text, text


def test_gcs_sim_flies_the_mission_on_without_an_agent_lost_mid_move() -> None:
    """`gcs sim --lose 3@23`: agent 3 stops 8 s into the move (its vehicle holds, then is
    landed), the others take it for lost after the bus timeout and fly on, their graph
    repaired, every later step reached, nobody touched."""
    from gcs.sim import simulate
    from gcs.sim_losses import SimLosses
    from gcs.simrun import metrics_of

    cfg = load(CONFIG)
    r = simulate(cfg, losses={3: 23.0})
    m = metrics_of(cfg, r)
    assert m["agents_lost"] == {"3": 23.0}
    assert m["collisions"] == [] and all(s["contacts"] == [] for s in m["mission"])
    steps = {s["kind"]: s for s in m["mission"]}
    tol = cfg.simulation.tolerance_m
    assert steps["reshape"]["formation_error_at_end_m"] <= tol  # the five others
    assert steps["reshape"]["slot_error_at_end_m"] <= tol
    k3 = cfg.index_of(3)
    assert r.q[-1, k3, 2] < 0.05 and r.q[:, k3, 2].min() > -0.05  # landed, on the ground
    down = np.nonzero(r.q[:, k3, 2] < 0.1)[0][0]
    assert np.linalg.norm(r.q[-1, k3, :2] - r.q[down, k3, :2]) < 0.1  # where it came down
    # it flew its last setpoint for PX4's offboard-loss second, then was landed
    held = (r.t >= 23.0) & (r.t < 24.0)
    assert np.ptp(r.u[held, k3], axis=0).max() < 1e-9
    assert m["formation_error_final_m"] <= tol  # over the agents never lost
    # reassign_slots: at the move's end the five re-form the ring (of five, 2 m apart), and
    # the line is made for them: no gap where agent 3 flew
    assert [s["kind"] for s in m["mission"]] == ["form", "move", "reshape", "hold", "reshape"]
    ring = m["mission"][2]
    assert ring["t0_s"] == steps["move"]["t1_s"] and ring["slot_error_at_end_m"] <= tol
    others = [k for k in range(6) if k != k3]
    end = np.nonzero(r.t <= ring["t1_s"])[0][-1]
    c = r.q[end, others, :2].mean(axis=0)
    np.testing.assert_allclose(np.linalg.norm(r.q[end, others, :2] - c, axis=1),
                               2.0 / (2 * np.sin(np.pi / 5)), atol=0.1)
    xs = np.sort(r.q[-1, others, 0])
    np.testing.assert_allclose(np.diff(xs), 2.0, atol=0.1)
    assert [type(st).__name__ for st in r.mission_flown][2] == "ReshapeStep"
    # without reassign_slots the line keeps agent 3's slot empty
    r = simulate(cfg.model_copy(update={"reassign_slots": False}), losses={3: 23.0})
    xs = np.sort(r.q[-1, others, 0])
    assert r.mission_flown is None and np.diff(xs).max() > 3.5, xs
    with pytest.raises(ValueError, match="not in the fleet"):
        SimLosses(cfg, {9: 1.0})
    with pytest.raises(ValueError, match="not a time"):
        SimLosses(cfg, {3: float("nan")})
    with pytest.raises(ValueError, match="on_agent_loss: continue"):
        SimLosses(cfg.model_copy(update={"on_agent_loss": "land"}), {3: 1.0})


def test_a_loss_mid_form_in_the_simulator_steps_no_command() -> None:
    """Agent 3 lost 6 s into the form: at 6.5 s (the bus timeout) agents 2 and 4 repair their
    graph and the others' does not change; nobody's command steps there (the simulator moves
    e_v(T) of the rows whose edges changed, as each live agent does)."""
    from gcs.sim import simulate

    cfg = load(CONFIG)
    r = simulate(cfg, losses={3: 6.0}, duration_s=8.0)
    near = np.nonzero(np.abs(r.t - 6.5) <= 0.1)[0]
    du = np.linalg.norm(np.diff(r.u[near], axis=0), axis=2).max(axis=0)  # (N,)
    others = [cfg.index_of(i) for i in (1, 2, 4, 5, 6)]
    assert du[others].max() < 0.01, du
