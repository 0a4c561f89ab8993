"""What sealing beacons costs (`agents.beaconseal`): a seal at the agent host, a check at each
receiver, per payload, against decoding the same payload unsealed.

    python bench/beacon_seal.py [--repeat 2000]

A payload is a host's batch of R beacon records (88 bytes each) in one cell; a host puts one
per cell its drones are in each period (50 Hz), one per drone shared by id with another host,
and the roster once a second. Prints µs per seal and per check for R = 1, 7, 25, and what a
host (sealing) and a receiver that hears P payloads a period (checking) spend of one core at
50 Hz. Compare within one run: this machine's speed drifts.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from agents.beaconseal import BeaconVerifier, HostSigner
from agents.wire import StateBeacon, batch_key, decode_state, encode_state, split_batch

RATE_HZ = 50.0


def _per_call_us(fn, n: int) -> float:
    best = float("inf")
    for _ in range(3):  # the best of three: the least disturbed by the machine's other work
        t = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t) / n * 1e6)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2000)
    args = ap.parse_args()
    fleet = "bench"
    print(f"{'records':>7} | {'seal µs':>8} | {'check µs':>8} | {'decode µs':>9} | check/decode")
    costs = {}
    for r in (1, 7, 25):
        ids = list(range(1, r + 1))
        keys = {a: Ed25519PrivateKey.generate() for a in ids}
        host = HostSigner(fleet, keys)
        # (a control rate no flood bound is met at: the cost of checking, not the bound)
        v = BeaconVerifier(fleet, {a: k.public_key() for a, k in keys.items()}, rate_hz=1e9)
        v.endorse(host.endorsement)
        key = batch_key(fleet, ids, "0_0_1")
        body = b"".join(encode_state(StateBeacon(a, 1, time.time(), 6, np.ones(3), np.zeros(3),
                                                 np.ones(3))) for a in ids)
        seal_us = _per_call_us(lambda h=host, k=key, b=body: h.seal(k, b), args.repeat)
        it = iter([host.seal(key, body) for _ in range(3 * args.repeat)])
        check_us = _per_call_us(lambda v=v, k=key, it=it, ids=ids: v.open(k, next(it), ids,
                                                                         now_m=None),
                                args.repeat)
        decode_us = _per_call_us(lambda b=body: [decode_state(x) for x in split_batch(b)],
                                 args.repeat)
        costs[r] = (seal_us, check_us)
        print(f"{r:>7} | {seal_us:8.1f} | {check_us:8.1f} | {decode_us:9.1f} | "
              f"{check_us / decode_us:.1f}")
    seal_us, check_us = costs[7]
    print(f"\nat {RATE_HZ:g} Hz, payloads of 7 records: share of one core")
    print(f"{'payloads a period':>17} | {'host sealing':>12} | {'receiver checking':>17}")
    for p in (1, 3, 10, 40):
        print(f"{p:>17} | {p * RATE_HZ * seal_us * 1e-6:12.2%} | "
              f"{p * RATE_HZ * check_us * 1e-6:17.2%}")


if __name__ == "__main__":
    main()
