"""The PX4 SITL reference recordings the mock and the px4 model are held to.

They ship with the repository, gzipped, in tests/data/reference/ (the README there says what
each is), so a fresh clone runs every test that needs them. `$FLEET_REFERENCE_DIR` names
another directory of the same (uncompressed) files instead, e.g. a newer recording.
"""

from __future__ import annotations

import gzip
import os
import shutil
import tempfile
from pathlib import Path

SHIPPED = Path(__file__).resolve().parent / "data" / "reference"
_unpacked: Path | None = None


def reference_dir(names: tuple[str, ...]) -> Path | None:
    """A directory holding every file of `names`, uncompressed, or None."""
    global _unpacked
    env = os.environ.get("FLEET_REFERENCE_DIR")
    if env and all((Path(env) / n).is_file() for n in names):
        return Path(env)
    if not all((SHIPPED / f"{n}.gz").is_file() for n in names):
        return None
    if _unpacked is None:
        _unpacked = Path(tempfile.mkdtemp(prefix="fleet-reference-"))
    for n in names:
        out = _unpacked / n
        if not out.is_file():
            with gzip.open(SHIPPED / f"{n}.gz", "rb") as src, open(out, "wb") as dst:
                shutil.copyfileobj(src, dst)
    return _unpacked
