from __future__ import annotations

import os
import tempfile
from pathlib import Path

import agents  # noqa: F401  (before anything that loads numpy: it sets numpy's BLAS threads)

# isort: split
import pytest
from hypothesis import HealthCheck, settings

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
# the fleets' keys (agents/keys.py) for this run, in a directory of its own: never the user's
# (every process the tests start inherits it; xdist's workers share their parent's)
os.environ.setdefault("FLEETGCS_KEYS", tempfile.mkdtemp(prefix="fleetgcs-keys-"))
# pymavlink connections the tests open speak MAVLink 2, as PX4 and the agents' link do (its
# default is MAVLink 1, which cannot sign)
os.environ.setdefault("MAVLINK20", "1")

settings.register_profile("ci", max_examples=60, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", max_examples=30, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("ci" if os.environ.get("CI") else "dev")


def wait_for(pred, timeout: float = 5.0) -> bool:
    """Whether `pred()` came true within `timeout` s (polled every 20 ms)."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return bool(pred())  # once more: what came true while the last sleep ran out


@pytest.fixture
def configs_dir() -> Path:
    return CONFIGS


def pytest_collection_modifyitems(config, items) -> None:
    """PX4 SITL tests need a PX4 build: skip them, saying so, when none is given."""
    if os.environ.get("PX4_BIN") or os.environ.get("PX4_DIR"):
        return
    skip = pytest.mark.skip(reason="PX4 SITL tests need PX4_BIN=<build>/bin/px4 or "
                            "PX4_DIR=<PX4-Autopilot built with make px4_sitl_default> "
                            "(docs/px4-sitl.md)")
    for item in items:
        if item.get_closest_marker("px4") is not None:
            item.add_marker(skip)
