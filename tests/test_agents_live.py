"""Agent processes + one mock process + a ground harness over real Zenoh and real UDP."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import CONFIGS
from fleet_harness import (
    convergence_s,
    fly_to_formation,
    formation_error,
    live_fleet,
    settled_error,
)

pytestmark = pytest.mark.slow


@pytest.mark.parametrize(("backend", "link"), [
    ("mock", "mavsdk"),  # pymavlink: every other live test
    pytest.param("px4", "pymavlink", marks=pytest.mark.px4),
    pytest.param("px4", "mavsdk", marks=pytest.mark.px4)])
def test_three_agents_form_the_triangle_and_land(backend: str, link: str) -> None:
    """On PX4 SITL the formation error is judged with PX4 SIH's GPS noise floor, 0.3 m."""
    with live_fleet(CONFIGS / "triangle_live.yaml", link=link, backend=backend) as f:
        g, w, ids = f["ground"], f["watcher"], f["ids"]
        offsets = {k + 1: np.array(a["offset_enu_m"], float)
                   for k, a in enumerate(f["data"]["agents"])}
        t0 = fly_to_formation(g, ids)
        g.wait_states(ids, "FORMATION", 5)
        tf = f["data"]["control"]["predefined"]["tf_s"]
        bar = 0.15 if backend == "mock" else 0.3
        err = settled_error(w, offsets, t0, tf, bar)
        print(f"{link} on {backend}: formation error {err:.3f} m; within 0.05 m "
              f"{convergence_s(w, offsets, t0, 0.05)} s after t0 (t_f {tf} s)")
        assert err < bar, (err, time.time() - t0)
        g.send("hold")
        g.wait_states(ids, "HOLD", 5)
        g.send("land")
        g.wait_states(ids, "LANDED", 40)
        assert all(p.poll() is None for p in f["agents"])
        acks = [a for a in g.acks if a["cmd"] == "start_formation"]
        assert len(acks) == 3 and all(a["ok"] for a in acks)


def test_faults_lossy_bus_garbage_pause_kill_and_sigterm() -> None:
    """One flight, several faults (each would be its own flight otherwise):
    20 % of beacons dropped at the bus seam and garbage on the state keys → the formation
    still completes; one agent frozen for 0.8 s → its neighbours pause and resume; one agent
    killed (-9) → its vehicle leaves OFFBOARD within COM_OF_LOSS_T as PX4 would (Return), the
    others see a silent neighbour and stop; SIGTERM → that vehicle is handed back landing."""
    import os
    import signal

    from agents.wire import StateBeacon, batch_key, encode_state

    with live_fleet(CONFIGS / "triangle_live.yaml", extra_agent_args=("--drop-state", "0.2")) as f:
        g, w, ids, agents = f["ground"], f["watcher"], f["ids"], f["agents"]
        offsets = {k + 1: np.array(a["offset_enu_m"], float)
                   for k, a in enumerate(f["data"]["agents"])}
        t0 = fly_to_formation(g, ids)
        # garbage and an impersonator on agent 3's roster key (every agent host hears every
        # roster: agents/bus/cells.py; tests/test_host.py has them refused for what they say)
        fleet = g.fleet
        bad = g.session.declare_publisher(batch_key(fleet, [3], "roster"))
        fake = encode_state(StateBeacon(1, 10**6, time.time(), 6, np.zeros(3), np.zeros(3),
                                        np.zeros(3)))
        for _ in range(20):
            bad.put(b"\x00garbage")
            bad.put(fake)  # claims to be agent 1 on agent 3's key
        time.sleep(2.0)
        os.kill(agents[2].pid, signal.SIGSTOP)  # agent 3 frozen
        time.sleep(0.8)
        with g.lock:
            paused_during = {i: g.status.get(i, {}).get("paused") for i in (1, 2)}
        os.kill(agents[2].pid, signal.SIGCONT)
        tf = f["data"]["control"]["predefined"]["tf_s"]
        time.sleep(max(0.0, t0 + tf + 2.5 - time.time()))
        err = formation_error({i: w.pos[i] for i in ids}, offsets)
        with g.lock:
            st = {i: dict(g.status[i]) for i in ids}
        assert any(paused_during.values()), paused_during
        assert not any(s["paused"] for s in st.values())
        assert st[1]["bus"]["dropped_injected"] > 0
        # (security on: neither sealed by agent 3's host, so refused before they are read)
        assert sum(st[i]["bus"]["beacons_refused_by"].get("unsigned", 0) for i in (1, 2)) >= 20
        assert err < 0.2, err
        assert all(s["state"] == "FORMATION" for s in st.values()), st

        # kill -9 agent 2: no more setpoints for vehicle 2
        t_kill = time.time()
        os.kill(agents[1].pid, signal.SIGKILL)
        left = None
        while time.time() - t_kill < 3.0:
            if w.modes.get(2) not in (None, 6 << 16):
                left = time.time() - t_kill
                break
            time.sleep(0.01)
        # the mode shows in the 1 Hz HEARTBEAT: leaves OFFBOARD at COM_OF_LOSS_T (1 s) after
        # the last setpoint, seen here within a heartbeat period after that
        assert left is not None and left < 1.0 + 1.1, left
        # AUTO.LOITER: the agent set PX4's offboard-loss failsafe to hold at connect
        # (NAV_RCL_ACT, which PX4 with no RC takes; its default, RTL, would climb and fly home
        # through the fleet)
        assert w.modes[2] == (4 << 16) | (3 << 24)
        time.sleep(1.0)
        with g.lock:
            st = {i: dict(g.status[i]) for i in (1, 3)}
        assert all(s["paused"] for s in st.values()), st

        # SIGTERM agent 1: its vehicle is left landing, not in OFFBOARD without setpoints
        agents[0].send_signal(signal.SIGTERM)
        assert agents[0].wait(timeout=10) in (0, 1)
        time.sleep(1.2)
        assert w.modes.get(1) == (4 << 16) | (6 << 24)  # AUTO.LAND

        # the vehicles go silent (the mock frozen): agent 3 stops commanding and says so
        os.kill(f["mock"].pid, signal.SIGSTOP)
        try:
            time.sleep(2.5)
            with g.lock:
                s3 = dict(g.status[3])
        finally:
            os.kill(f["mock"].pid, signal.SIGCONT)
        assert s3["vehicle_lost"] is True and s3["state"] == "FAULT", s3
        assert "vehicle silent" in s3["reason"]


@pytest.mark.xdist_group("heavy")  # held to the simulator: never beside a loading test
@pytest.mark.parametrize("name", ["paper_finite_live"])  # predefined: test_launch.py
def test_paper_live_configs_converge_as_the_simulator_predicts(name: str) -> None:
    """The seed's 7-agent scenario on the mock: the formation tolerance within t_f + 2 s
    (finite time: within 3 s of `gcs sim --dynamics px4` from the same start), no collisions,
    judged from the vehicles' telemetry; the formation-error curve close to the simulator's.

    The finite-time config flies the barriers at R = 0.38 m, just inside the 0.40 m that agent
    2's slot lies from column o2 (on the seed's scheme at R = 0.9 m, the slot inside R, it had
    converged at 17.1-18.0 s live against the simulator's 17.76 s, and once, in CI, brought
    agents 2 and 5 into contact). Measured on a quiet machine: live 15.84 s against the
    simulator's 15.68 s, the curves at most 0.037 m apart."""
    import sys

    sys.path.insert(0, str(CONFIGS.parent / "bench"))
    from live_vs_sim import compare, fly

    live = fly(CONFIGS / f"{name}.yaml")
    cmp_ = compare(live)
    m = live["metrics"]
    assert m["collisions"] == []
    assert m["convergence_time_s"] is not None, (m["formation_error_final_m"], cmp_)
    if m["tf_s"] is not None:
        assert m["convergence_time_s"] <= m["tf_s"] + 2.0
    allowed = 2.0 if m["tf_s"] is not None else 3.0
    # the simulator's periods are all on time: a live loop that missed more than 1 % of its
    # deadlines over the formation (the bar of a healthy loop, issue 15) flew another timing.
    # Measured in fresh-clone CI runs beside a study: 89 of about 1,300 per agent, gap 0.16 m;
    # 18 of 1,297, the tolerance 3.3 s after the simulator's 17.0 s
    late = live["degraded"] > 0 or live["late_share"] > 0.01
    if late:  # slowed on purpose by late data or periods (see below): 6 s
        allowed = 6.0
    assert abs(m["convergence_time_s"] - cmp_["sim"]["convergence_time_s"]) <= allowed, \
        (live["health"], cmp_)
    # measured 0.04–0.08 m on a quiet machine; the finite-time law's √ makes the last
    # centimetres sensitive to timing, so the test allows 0.15 m (the note has the numbers).
    # On a loaded machine (the other xdist worker flies too) an agent whose data or loop ran
    # late slows its formation on purpose (`degrade_scale`), and the curve leaves the
    # simulator's, which has no such delays: then 0.4 m, with the slowdown reported (and so
    # where the loop itself ran late)
    limit = 0.4 if late else 0.15
    assert cmp_["max_gap_m"] < limit, (live["health"], cmp_)
