"""The mock's opt-in, seeded estimate noise (PX4 SIH-like)."""

from __future__ import annotations

import numpy as np
import pytest
from mockfleet import free_port_block

from sitl_mock.noise import EstimateNoise
from sitl_mock.server import MockServer, Ports


def _server(noise_seed):
    base = free_port_block(80)
    return MockServer(np.array([[0.0, 0, 0], [3, 0, 0]]), (47.4, 8.5, 488.0),
                      ports=Ports(base, base + 20, base + 40, base + 60), boot_time_s=0.1,
                      noise_seed=noise_seed)


def _reported(server, ticks: int) -> np.ndarray:
    out = []
    for k in range(ticks):
        server._tick(k * server.physics_dt)
        out.append(server.view(0).pos_enu_m.copy())
    return np.array(out)


def test_off_by_default_reports_the_truth() -> None:
    s = _server(None)
    try:
        rep = _reported(s, 300)
        np.testing.assert_allclose(rep, 0.0, atol=1e-12)
    finally:
        s.close()


def test_reported_position_wanders_like_px4_sih_and_reproduces_from_its_seed() -> None:
    a, b = _server(7), _server(7)
    try:
        ra, rb = _reported(a, 3000), _reported(b, 3000)  # 30 s on the ground
    finally:
        a.close()
        b.close()
    np.testing.assert_array_equal(ra, rb)
    std = ra.std(axis=0)
    assert 0.03 < std[0] < 0.4 and 0.03 < std[1] < 0.4  # DESIGN: 0.1–0.2 m horizontally
    assert std[2] > std[0]  # vertical worse, as PX4 SIH


def test_process_statistics_match_the_configured_std() -> None:
    n = EstimateNoise(2000, seed=3)
    for _ in range(500):
        n.step(0.01)
    assert np.std(n.pos_err[:, 0]) == pytest.approx(0.15, rel=0.1)
    assert np.std(n.vel_err[:, 2]) == pytest.approx(0.05, rel=0.1)
