"""`sitl-mock --config` for part of a fleet (one agent host's vehicles, docs/deploy.md): the
vehicles of --first-instance on stand below their own agents' starts, and an instance outside
the fleet is refused."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import CONFIGS

import sitl_mock.__main__ as mock_cli
from agents.config import load

CONFIG = CONFIGS / "two_hosts.yaml"


class _Served(Exception):
    pass


def _spawns(monkeypatch, *args: str) -> tuple[np.ndarray, int]:
    """The spawn points and first instance the mock's command line would serve."""
    got = {}

    def fake_server(spawns, datum, *, first_instance, **_kw):
        got["spawns"], got["first"] = np.asarray(spawns), first_instance
        raise _Served

    monkeypatch.setattr(mock_cli, "MockServer", fake_server)
    with pytest.raises(_Served):
        mock_cli.main(["--config", str(CONFIG), *args])
    return got["spawns"], got["first"]


def test_a_host_of_part_of_the_fleet_spawns_its_own_agents_vehicles(monkeypatch) -> None:
    starts = load(CONFIG).starts_enu_m()
    whole, first = _spawns(monkeypatch)
    assert first == 0 and np.allclose(whole, starts)
    part, first = _spawns(monkeypatch, "--first-instance", "3", "--count", "3")
    assert first == 3 and np.allclose(part, starts[3:6])


def test_an_instance_outside_the_fleet_is_refused(capsys) -> None:
    assert mock_cli.main(["--config", str(CONFIG), "--first-instance", "6"]) == 2
    assert "instances 0..5" in capsys.readouterr().err


def test_a_count_beyond_the_fleet_is_refused(capsys) -> None:
    assert mock_cli.main(["--config", str(CONFIG), "--first-instance", "4", "--count", "3"]) == 2
    assert "the fleet has 2 vehicle(s) from there" in capsys.readouterr().err
