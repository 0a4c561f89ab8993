"""The mock's physics is causal about setpoints: a tick that catches up after the mock's own
loop stalled flies the setpoint that had been received by the tick's time, never one that
arrived after it (which would make a loaded mock's vehicle answer before it was told)."""

from __future__ import annotations

import numpy as np

from sitl_mock.autopilot import Autopilot, Mode, Setpoint


def test_a_catch_up_tick_flies_the_setpoint_in_force_at_its_time() -> None:
    ap = Autopilot(instance=0, home_enu_m=np.zeros(3))
    ap.armed, ap.mode = True, Mode.OFFBOARD
    pos, vel = np.array([0.0, 0.0, 2.0]), np.zeros(3)
    ap.on_setpoint(Setpoint(1.0, vel_enu_m_s=np.array([0.1, 0.0, 0.0])))
    # a stall: three setpoints arrive at once after it, at about 2.0 s
    for k, vx in enumerate((0.2, 0.3, 0.4)):
        ap.on_setpoint(Setpoint(2.0 + 1e-6 * k, vel_enu_m_s=np.array([vx, 0.0, 0.0])))
    # the ticks of the stalled stretch fly what was in force then; after it, the newest
    assert ap.velocity_command(pos, vel, 1.5, 0.01)[0] == 0.1
    assert ap.velocity_command(pos, vel, 1.99, 0.01)[0] == 0.1
    assert ap.velocity_command(pos, vel, 2.01, 0.01)[0] == 0.4
    # a fresh offboard stream forgets the old one
    ap.setpoint = None
    ap.on_setpoint(Setpoint(5.0, vel_enu_m_s=np.array([-0.1, 0.0, 0.0])))
    assert ap.velocity_command(pos, vel, 4.9, 0.01)[0] == -0.1


def test_a_catch_up_tick_judges_the_stream_by_what_had_come_by_its_time() -> None:
    """A stream silent 1.05 s (> COM_OF_LOSS_T) resumes while the mock's ticks run behind its
    clock: the tick at 2.02 s, before the resumed setpoint came (2.05 s), fails the stream
    over, as PX4 did at that time; the later setpoint does not keep it alive."""
    ap = Autopilot(instance=0, home_enu_m=np.zeros(3))
    ap.armed, ap.mode, ap.took_off = True, Mode.OFFBOARD, True
    pos, vel = np.array([0.0, 0.0, 2.0]), np.zeros(3)
    ap.on_setpoint(Setpoint(1.0, vel_enu_m_s=np.array([0.1, 0.0, 0.0])))
    ap.tick(pos, vel, 1.9)
    assert ap.mode is Mode.OFFBOARD  # 0.9 s: still in time
    ap.on_setpoint(Setpoint(2.05, vel_enu_m_s=np.array([0.1, 0.0, 0.0])))
    ap.tick(pos, vel, 2.02)
    assert ap.mode is not Mode.OFFBOARD
