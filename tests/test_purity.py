"""The math is pure: agents.control and the mock's dynamics import nothing that does I/O."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"asyncio", "zenoh", "pymavlink", "mavsdk", "socket", "time", "logging", "rerun",
             "threading", "subprocess", "os", "io", "selectors", "multiprocessing", "requests"}
PURE = [*sorted((ROOT / "agents" / "control").glob("*.py")),
        *(ROOT / "sitl_mock" / f for f in ("dynamics.py", "motion.py", "px4model.py"))]


@pytest.mark.parametrize("path", PURE, ids=lambda p: p.name)
def test_pure_module_imports_no_io(path: Path) -> None:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
            if node.module.startswith("sitl_mock"):  # only the mock's pure modules
                assert node.module in {f"sitl_mock.{p.stem}" for p in PURE}, node.module
    assert not names & FORBIDDEN, f"{path.name} imports {sorted(names & FORBIDDEN)}"
    assert names <= {"__future__", "numpy", "scipy", "dataclasses", "typing", "collections",
                     "functools", "math", "agents", "itertools", "enum", "sitl_mock"}, names


def test_importing_control_loads_no_io_module() -> None:
    """Importing the whole control package (a fresh interpreter) pulls in no network stack."""
    code = (
        "import sys\n"
        "import agents.control.controller, agents.control.tasks, sitl_mock.dynamics\n"
        "io = ('zenoh', 'pymavlink', 'mavsdk', 'asyncio', 'rerun')\n"
        "bad = [m for m in io if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
