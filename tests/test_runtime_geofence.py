"""The agent's geofence: commands never push further out of the box, and bring it back in."""

from __future__ import annotations

import numpy as np
import yaml
from conftest import CONFIGS

from agents.config import parse
from agents.runtime import AgentRuntime


class _Null:
    """Neither bus nor link is used by the fence; the runtime only needs them to exist."""

    stats = None


def _runtime() -> AgentRuntime:
    data = yaml.safe_load((CONFIGS / "triangle_live.yaml").read_text())
    data["runtime"]["geofence"] = {"min_enu_m": [0, 0, 0.5], "max_enu_m": [10, 10, 5]}
    return AgentRuntime(parse(data), 1, _Null(), _Null())


def test_inside_the_fence_commands_pass_unchanged() -> None:
    rt = _runtime()
    u = np.array([1.0, -0.5, 0.2])
    np.testing.assert_array_equal(rt._fence(u, np.array([5.0, 5.0, 2.0])), u)


def test_at_a_face_no_further_outwards_but_along_it() -> None:
    rt = _runtime()
    u = rt._fence(np.array([1.0, 0.7, -0.5]), np.array([10.0, 5.0, 0.5]))
    np.testing.assert_allclose(u, [0.0, 0.7, 0.0])


def test_outside_it_comes_back_in() -> None:
    rt = _runtime()
    u = rt._fence(np.array([2.0, 0.0, 0.0]), np.array([11.0, 5.0, 6.0]))
    assert u[0] < 0 and u[2] < 0
    np.testing.assert_allclose(np.abs(u[[0, 2]]), rt.cfg.runtime.goto_speed_m_s)


def test_non_finite_position_passes_the_command_through_the_nan_guard() -> None:
    rt = _runtime()
    u = rt._fence(np.array([0.5, 0.0, 0.0]), np.array([np.nan, 0.0, 0.0]))
    assert np.all(np.isfinite(u))
