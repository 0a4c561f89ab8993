"""What crosses the neighbour bus: key expressions and the versioned state beacon.

Key expressions live under ``fleet/<fleet>/`` so two fleets on one network stay apart:

* ``fleet/<fleet>/agent/<id>/state``  — the beacon, every control period (binary, below);
* ``fleet/<fleet>/agent/<id>/status`` — JSON status, a few Hz;
* ``fleet/<fleet>/cmd``               — JSON fleet commands from the ground station;
* ``fleet/<fleet>/agent/<id>/ack``    — JSON acknowledgements of those commands;
* ``fleet/<fleet>/agent/<id>/anchor`` — JSON, the anchors an agent knows while the fleet
  agrees on the formation's start (`law: tracking`, agents/anchor.py);
* ``fleet/<fleet>/host/<id>-<id>.../states/<cell>`` — the beacons of one agent host's drones
  in one spatial cell, batched: the records below back to back, one per agent the key names
  (what agents publish; `agents.bus.cells` says what a cell is and who hears which; the cell
  ``roster`` is all of them once a second for every host, ``all`` all of them every period
  for the observers); with security on, each payload ends in its host's seal
  (`agents.beaconseal`);
* ``fleet/<fleet>/agent/<id>/to-neighbours`` — the beacon of an agent whose graph neighbours
  run on another host, for them to hear wherever it flies (the ground and the dashboard
  hear it in its host's ``all`` batch). The ground, the dashboard and a host with
  `bus.hear_all` also accept single beacons from other publishers on the ``state`` key.

The beacon is a fixed 88-byte little-endian record, version 2:

    magic 'FB' | version u8 | lifecycle u8 | agent id u32 | seq u32 | stamp f64 (wall s)
    | pos_enu_m 3×f32 | vel_enu_m_s 3×f32 | qv_enu_m 3×f32
    | cmd_enu_m_s 3×f32 | h f32 | neighbour_age_s f32 | missed_deadlines u32
    | flags u16 | mission tag u16 | crc u32

The mission tag is the count of amendments the agent took (4 bits) and the first 12 bits of the
digest of the mission it flies (`mission_tag`; 0: none, or a sender from before it was kept),
so that neighbours see one that flies another mission, and one that missed an amendment
(`agents.mission_inputs._neighbours`).

Neighbours use the first part (position, velocity, virtual position); the ground station and
the dashboard also read the controller's side: the velocity command sent this period, the
transition h(t), the age of the oldest neighbour datum used (−1 when none was used: not in
FORMATION, or every neighbour silent) and the agent's count of missed control deadlines.

`decode_state` rejects anything else — a wrong length, magic, version or checksum, non-finite
numbers, or an id that does not match the key it arrived on — with `WireError` (the bus counts
and drops those).
"""

from __future__ import annotations

import functools
import math
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

MAGIC = b"FB"
VERSION = 2
_BODY = struct.Struct("<2sBBIId14fIHH")
_CRC = struct.Struct("<I")
STATE_SIZE = _BODY.size + _CRC.size


class Lifecycle(IntEnum):
    CONNECTING = 0
    HEALTHY = 1
    ARMED = 2
    TAKEOFF = 3
    GOTO_START = 4
    READY = 5
    FORMATION = 6
    HOLD = 7
    LANDING = 8
    LANDED = 9
    FAULT = 10


FLAG_AVOIDING = 1  # avoidance task active (h > 0)
FLAG_FORMATION_PAUSED = 2  # a neighbour is silent: formation motion stopped
FLAG_VEHICLE_LOST = 4
FLAG_DEGRADED = 8  # data or the loop late: formation gain scaled down (see agents.runtime)
FLAG_RECLAIMING = 16  # taking the vehicle back after the agent's own stall
FLAG_JOINING = 32  # a reserve on its way into a flying mission: not yet its neighbours' peer


class WireError(ValueError):
    """A payload that is not a valid beacon."""


@dataclass(frozen=True)
class StateBeacon:
    agent_id: int
    seq: int
    stamp_s: float  # wall clock (time.time()) when the state was sampled
    lifecycle: Lifecycle
    pos_enu_m: np.ndarray  # (3,)
    vel_enu_m_s: np.ndarray  # (3,)
    qv_enu_m: np.ndarray  # (3,) virtual position q + v (21)
    flags: int = 0
    cmd_enu_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))  # sent this period
    h: float = 0.0  # transition h(t) of the avoidance task
    neighbour_age_s: float = -1.0  # oldest neighbour datum used this period; −1: none used
    missed_deadlines: int = 0
    mission_tag: int = 0  # `mission_tag` of the mission flown (0: none)


def state_key(fleet: str, agent_id: int | str) -> str:
    return f"fleet/{fleet}/agent/{agent_id}/state"


def neighbour_key(fleet: str, agent_id: int | str) -> str:
    """One agent's beacon for its graph neighbours on other hosts (`agents.bus.cells`)."""
    return f"fleet/{fleet}/agent/{agent_id}/to-neighbours"


def status_key(fleet: str, agent_id: int | str) -> str:
    return f"fleet/{fleet}/agent/{agent_id}/status"


def ack_key(fleet: str, agent_id: int | str) -> str:
    return f"fleet/{fleet}/agent/{agent_id}/ack"


def anchor_key(fleet: str, agent_id: int | str) -> str:
    return f"fleet/{fleet}/agent/{agent_id}/anchor"


def cmd_key(fleet: str) -> str:
    return f"fleet/{fleet}/cmd"


def batch_key(fleet: str, agent_ids: Iterable[int] | str, cell: str) -> str:
    """The beacons of one agent host's drones in one cell, one record each, in one payload
    per control period: ``fleet/<fleet>/host/<id>-<id>-.../states/<cell>`` (the key names
    every id the payload may hold; the cell is `agents.bus.cells.cell_chunk`, or "roster";
    "*" for either: a subscription's wildcard)."""
    chunk = agent_ids if isinstance(agent_ids, str) else "-".join(str(a) for a in agent_ids)
    return f"fleet/{fleet}/host/{chunk}/states/{cell}"


@functools.lru_cache(maxsize=256)  # the same few keys, 50 times a second each
def batch_key_ids(key: str) -> frozenset[int] | None:
    """The agent ids a batch key names, or None for a key that is not one."""
    parts = key.split("/")
    if len(parts) != 6 or parts[2] != "host" or parts[4] != "states":
        return None
    try:
        ids = frozenset(int(x) for x in parts[3].split("-"))
    except ValueError:
        return None
    return ids if ids and all(a >= 0 for a in ids) else None


def key_agent_id(key: str) -> int | None:
    """The agent id a `fleet/<fleet>/agent/<id>/...` key names, or None if it names none
    (every receiver believes a body only for the agent its key names)."""
    parts = key.split("/")
    try:
        return int(parts[3]) if len(parts) > 3 else None
    except ValueError:
        return None


def record_id(record: bytes) -> int:
    """The agent id field of a beacon record (unchecked: `decode_state` checks the rest)."""
    return int.from_bytes(record[4:8], "little") if len(record) >= 8 else -1


def split_batch(payload: bytes) -> list[bytes] | None:
    """The records of a batch payload, or None if it is not a whole number of them."""
    if not payload or len(payload) % STATE_SIZE:
        return None
    return [payload[k:k + STATE_SIZE] for k in range(0, len(payload), STATE_SIZE)]


def _floats3(v) -> list[float]:
    # an array's tolist() is ten times faster than float() of each of its items
    return v.tolist() if isinstance(v, np.ndarray) and v.dtype == np.float64 else \
        [float(x) for x in v]


def encode_state(b: StateBeacon) -> bytes:
    body = _BODY.pack(MAGIC, VERSION, int(b.lifecycle), b.agent_id & 0xFFFFFFFF,
                      b.seq & 0xFFFFFFFF, float(b.stamp_s), *_floats3(b.pos_enu_m),
                      *_floats3(b.vel_enu_m_s), *_floats3(b.qv_enu_m),
                      *_floats3(b.cmd_enu_m_s), float(b.h), float(b.neighbour_age_s),
                      int(b.missed_deadlines) & 0xFFFFFFFF, b.flags & 0xFFFF,
                      b.mission_tag & 0xFFFF)
    return body + _CRC.pack(zlib.crc32(body))


def decode_state(payload: bytes, expected_id: int | None = None) -> StateBeacon:
    if len(payload) != STATE_SIZE:
        raise WireError(f"beacon of {len(payload)} bytes, expected {STATE_SIZE}")
    body = payload[: _BODY.size]
    (crc,) = _CRC.unpack(payload[_BODY.size:])
    if zlib.crc32(body) != crc:
        raise WireError("beacon checksum mismatch")
    magic, version, life, aid, seq, stamp, *rest = _BODY.unpack(body)
    if magic != MAGIC:
        raise WireError("not a fleet beacon")
    if version != VERSION:
        raise WireError(f"beacon version {version}, this agent speaks {VERSION}")
    if expected_id is not None and aid != expected_id:
        raise WireError(f"beacon claims agent {aid} on agent {expected_id}'s key")
    try:
        lifecycle = Lifecycle(life)
    except ValueError:
        raise WireError(f"unknown lifecycle state {life}") from None
    vals = rest[:14]
    if not (math.isfinite(stamp) and all(math.isfinite(x) for x in vals)):
        raise WireError("non-finite number in beacon")
    missed, flags, tag = rest[14], rest[15], rest[16]
    return StateBeacon(aid, seq, stamp, lifecycle, np.array(vals[0:3]), np.array(vals[3:6]),
                       np.array(vals[6:9]), flags, np.array(vals[9:12]), vals[12], vals[13],
                       missed, tag)


# the same record as a numpy dtype, for decoding many beacons at once (the dashboard's path)
STATE_DTYPE = np.dtype([
    ("magic", "S2"), ("version", "u1"), ("lifecycle", "u1"), ("agent_id", "<u4"),
    ("seq", "<u4"), ("stamp_s", "<f8"), ("pos_enu_m", "<f4", 3), ("vel_enu_m_s", "<f4", 3),
    ("qv_enu_m", "<f4", 3), ("cmd_enu_m_s", "<f4", 3), ("h", "<f4"), ("neighbour_age_s", "<f4"),
    ("missed_deadlines", "<u4"), ("flags", "<u2"), ("mission_tag", "<u2"), ("crc", "<u4")])
assert STATE_DTYPE.itemsize == STATE_SIZE
_N_LIFECYCLE = len(Lifecycle)


def beacon_of_record(r: np.void) -> StateBeacon:
    """One checked record of `decode_states` as a `StateBeacon`."""
    return StateBeacon(int(r["agent_id"]), int(r["seq"]), float(r["stamp_s"]),
                       Lifecycle(int(r["lifecycle"])), r["pos_enu_m"].astype(float),
                       r["vel_enu_m_s"].astype(float), r["qv_enu_m"].astype(float),
                       int(r["flags"]), r["cmd_enu_m_s"].astype(float), float(r["h"]),
                       float(r["neighbour_age_s"]), int(r["missed_deadlines"]),
                       int(r["mission_tag"]))


def decode_states(payloads: list[bytes], key_ids: list[int]) -> tuple[np.ndarray, int]:
    """Many beacons at once, with every check of `decode_state`: (records of STATE_DTYPE that
    passed, number rejected). `key_ids[i]` is the id in the key payload i arrived on."""
    ok = [i for i, p in enumerate(payloads) if len(p) == STATE_SIZE and
          zlib.crc32(p[: _BODY.size]) == int.from_bytes(p[_BODY.size:], "little")]
    if not ok:
        return np.zeros(0, STATE_DTYPE), len(payloads)
    rec = np.frombuffer(b"".join(payloads[i] for i in ok), dtype=STATE_DTYPE)
    keys = np.array([key_ids[i] for i in ok], np.int64)
    finite = np.isfinite(rec["stamp_s"])
    for f in ("pos_enu_m", "vel_enu_m_s", "qv_enu_m", "cmd_enu_m_s"):
        finite &= np.isfinite(rec[f]).all(axis=1)
    finite &= np.isfinite(rec["h"]) & np.isfinite(rec["neighbour_age_s"])
    good = (rec["magic"] == MAGIC) & (rec["version"] == VERSION) & \
        (rec["lifecycle"] < _N_LIFECYCLE) & (rec["agent_id"] == keys) & finite
    return rec[good].copy(), len(payloads) - int(good.sum())


def mission_tag(digest: str | None, amendments: int = 0) -> int:
    """A mission as its beacons' 16-bit tag: the count of amendments taken (mod 16) in the top
    4 bits, the digest's (hex, `agents.mission_amend.digest`) first 12 bits below, never 0
    (0 is no mission); 0 for None. A neighbour's higher count says this agent missed one."""
    if not digest:
        return 0
    return ((amendments & 0xF) << 12 | int(digest[:3], 16)) or 1


def id_ranges(ids: list[int]) -> str:
    """Agent ids as runs, for people: [1, 2, 3, 5, 7, 8] -> "1-3,5,7-8" (a host of 100
    agents put all 100 ids in front of every log line)."""
    ids = sorted(set(ids))
    out, start = [], None
    for k, i in enumerate(ids):
        if start is None:
            start = i
        if k + 1 == len(ids) or ids[k + 1] != i + 1:
            out.append(str(i) if i == start else f"{start}-{i}")
            start = None
    return ",".join(out)
