"""The smooth transition h(t) of Section 4."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agents.control.transition import TransitionState, transition_update, transition_value

TD = 0.2


def _drive(pattern: list[bool], dt: float) -> np.ndarray:
    st_ = TransitionState.initial(1)
    hs = []
    for k, on in enumerate(pattern):
        st_, h = transition_update(st_, np.array([on]), k * dt, TD)
        hs.append(h[0])
    return np.array(hs)


def test_full_ramp_is_the_seeds_cosine() -> None:
    dt = 1e-3
    h = _drive([True] * 400, dt)
    t = np.arange(400) * dt
    expect = np.where(t < TD, 0.5 * (1 - np.cos(np.pi * t / TD)), 1.0)
    np.testing.assert_allclose(h, expect, atol=1e-12)
    down = _drive([True] * 400 + [False] * 400, dt)[400:]
    np.testing.assert_allclose(down, 1 - expect, atol=1e-12)


def test_flip_mid_ramp_continues_from_current_value() -> None:
    dt = 1e-3
    h = _drive([True] * 50 + [False] * 300, dt)
    assert 0 < h[49] < 1
    assert abs(h[50] - h[49]) < 0.02  # no jump
    assert h[-1] == 0.0
    # reversal takes t_d·|h|: done after 0.2·h(50 ms) s
    h50 = 0.5 * (1 - np.cos(np.pi * 0.05 / TD))
    t_done = 0.05 + TD * h50
    assert h[int(np.ceil(t_done / dt)) + 51] == 0.0


@given(st.lists(st.booleans(), min_size=5, max_size=200), st.sampled_from([1e-3, 5e-3, 2e-2]))
def test_h_stays_in_unit_interval_with_bounded_slope(bits, dt) -> None:
    pattern = [b for b in bits for _ in range(3)]
    h = _drive(pattern, dt)
    assert np.all((h >= 0) & (h <= 1))
    assert np.max(np.abs(np.diff(h))) <= np.pi / (2 * TD) * dt + 1e-12


def test_jump_per_step_shrinks_with_dt() -> None:
    jumps = []
    for dt in (1e-2, 1e-3):
        pattern = [(k * dt) % 0.15 < 0.07 for k in range(round(1.0 / dt))]
        jumps.append(np.max(np.abs(np.diff(_drive(pattern, dt)))))
    assert jumps[1] < jumps[0] / 5


def test_transition_value_is_vectorised() -> None:
    st_ = TransitionState.initial(3)
    st_, _ = transition_update(st_, np.array([True, False, True]), 0.0, TD)
    h = transition_value(st_, TD / 2)
    assert h == pytest.approx([0.5, 0.0, 0.5])
