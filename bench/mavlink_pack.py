"""What packing the mock's telemetry costs: pymavlink's `pack` against `agents.mavfast`'s.

    python bench/mavlink_pack.py [--repeat 3000]

For one mock vehicle at rest, builds each message PX4 streams on the onboard link and packs it
`--repeat` times both ways; prints the milliseconds of packing per vehicle-second at PX4's
default rates (`sitl_mock.streams.ONBOARD_RATES_HZ`) and the ratio (the bytes are the same:
tests/test_mavfast.py). Compare within one run: this machine's speed drifts.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from mockfleet import free_port_block  # noqa: E402

from agents import mavfast  # noqa: E402
from sitl_mock import streams  # noqa: E402
from sitl_mock.server import MockServer, Ports  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3000)
    n = ap.parse_args().repeat
    base = free_port_block(2)
    server = MockServer(np.zeros((1, 3)), (47.397742, 8.545594, 488.0),
                        ports=Ports(onboard_port=base, onboard_target=9, gcs_port=base + 1,
                                    gcs_target=9, target_cap=None))
    try:
        view, codec = server.view(0), server.vehicles[0].links[0].mav
        theirs = ours = 0.0
        for name, hz in streams.ONBOARD_RATES_HZ.items():
            msg = streams.BUILDERS[name](view)
            if msg is None:
                continue
            t0 = time.perf_counter()
            for _ in range(n):
                msg.pack(codec)
            t1 = time.perf_counter()
            for _ in range(n):
                mavfast.encode_message(msg, 1, 1, 1)
            t2 = time.perf_counter()
            theirs += hz * (t1 - t0) / n
            ours += hz * (t2 - t1) / n
    finally:
        server.close()
    print(f"packing per vehicle-second of PX4's onboard streams: pymavlink {theirs * 1e3:.2f} ms, "
          f"struct {ours * 1e3:.2f} ms, ratio {theirs / ours:.2f}")


if __name__ == "__main__":
    main()
