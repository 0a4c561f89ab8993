"""A rogue MAVLink sender beside a flying triangle (issue 16): a mode change to AUTO.LOITER, a
forced disarm and velocity setpoints, unsigned and wrongly signed, to vehicle 1's offboard and
GCS links mid-formation. Vehicles that sign (`vehicles.mavlink_signing`, on by default with the
mock and the pymavlink link) ignore all of it: the formation completes. An unsigned vehicle
obeys the mode change, as unsigned PX4 does, and its agent faults saying so. Agent processes +
the mock + a ground harness, on real Zenoh and real UDP."""

from __future__ import annotations

import hashlib
import time

import numpy as np
import pytest
from conftest import CONFIGS
from fleet_harness import fly_to_formation, live_fleet, settled_error
from hostile import CMD_ARM, CMD_DO_SET_MODE, Endpoint

pytestmark = pytest.mark.slow
OFFBOARD = 6 << 16
FORCE = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in flight


def _attack(eps: list[Endpoint], seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for e in eps:
            for msg in (e.mav.command_long_encode(1, 1, CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0),
                        e.mav.command_long_encode(1, 1, CMD_ARM, 0, 0, FORCE, 0, 0, 0, 0, 0)):
                e.send(msg)
            e.setpoint_vel(3.0, 3.0, -2.0)
            e.pump()
        time.sleep(0.05)


@pytest.mark.parametrize("signed", [True, False], ids=["signed", "unsigned"])
def test_a_rogue_mavlink_sender_is_ignored_by_signed_vehicles(signed: bool) -> None:
    with live_fleet(CONFIGS / "triangle_live.yaml", insecure=not signed) as f:
        g, w, ids, ports = f["ground"], f["watcher"], f["ids"], f["ports"]
        data = f["data"]
        offsets = {k + 1: np.array(a["offset_enu_m"], float)
                   for k, a in enumerate(data["agents"])}
        t0 = fly_to_formation(g, ids)
        g.wait_states(ids, "FORMATION", 5)
        time.sleep(max(0.0, t0 + 0.5 - time.time()))
        wrong = hashlib.sha256(b"not this fleet's key").digest()
        eps = [Endpoint(ports.onboard_port, 1), Endpoint(ports.gcs_port, 1),
               Endpoint(ports.onboard_port, 1, key=wrong),
               Endpoint(ports.gcs_port, 1, key=wrong, link_id=1)]
        try:
            _attack(eps, 3.0)
        finally:
            for e in eps:
                e.close()
        changes = [c for c in w.mode_changes if c[0] >= t0]
        if not signed:  # as unsigned PX4: it obeys, and the agent says what happened
            assert any(sysid == 1 and mode != OFFBOARD for _, sysid, mode in changes), changes
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                with g.lock:
                    s1 = dict(g.status[1])
                if s1["state"] == "FAULT":
                    break
                time.sleep(0.1)
            assert s1["state"] == "FAULT" and "left OFFBOARD" in s1["reason"], s1
            return
        err = settled_error(w, offsets, t0, data["control"]["predefined"]["tf_s"], 0.15)
        with g.lock:
            st = {i: dict(g.status[i]) for i in ids}
        assert changes == [], changes  # never out of OFFBOARD, never disarmed mid-air
        assert all(s["state"] == "FORMATION" and s["armed"] for s in st.values()), st
        assert err < 0.15, err
