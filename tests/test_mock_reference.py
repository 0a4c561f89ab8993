"""The mock held to a REAL PX4 SITL session: tests/data/reference (PX4 SIH + MAVSDK, both
directions).

Every expected value is read off the recording here (px4-sih-offboard.jsonl for phases, message
types and decoded fields; px4-sih-offboard.tlog for full messages; px4-sih-velocity-steps.csv for
a second takeoff), never copied by hand. One mock process replays the recorded session the way
MAVSDK drove PX4 (same commands, same setpoint stream, same order) and every message it sends is
logged with its arrival time; the tests then compare phase by phase. A second mock process
(booting slowly) answers the commands the recording does not exercise.

Phases: the recording's phases are named in the jsonl. Where a test needs a boundary inside a
phase (e.g. "after the last setpoint"), it is taken at the same event on both sides: the ACK of
NAV_TAKEOFF, the DO_SET_MODE that starts OFFBOARD, the last setpoint that reached PX4, the
"Disarmed by landing" STATUSTEXT, ...
"""

from __future__ import annotations

import csv
import json
import math
import re
import struct
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _reference import reference_dir
from mockfleet import running_mock
from pymavlink import mavutil

# one module-scoped flight (one worker); its timings are PX4's: never beside a loading test
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("heavy")]

JSONL, TLOG = "px4-sih-offboard.jsonl", "px4-sih-offboard.tlog"
STEPS_CSV = "px4-sih-velocity-steps.csv"
SDK_SYS, SDK_COMP = 245, 190  # MAVSDK's ids in the recording (checked against it below)
ACK_DEADLINE_S = 0.050  # the recording: 4–15 ms
RATE_TOL = 0.20
COM_OF_LOSS_T_S = 1.0  # PX4's default offboard-loss timeout (the recording shows it, see below)

# Message types PX4 sent on the onboard link that the mock is NOT expected to stream, and why.
EXCLUDED: dict[str, str] = {
    "LINK_NODE_STATUS": "PX4-specific id 8, not in pymavlink's dialects: the mock cannot build it",
    "TIME_ESTIMATE_TO_TARGET": "PX4-specific id 380, not in pymavlink's dialects",
    "CURRENT_EVENT_SEQUENCE": "PX4-specific id 411, not in pymavlink's dialects",
    "EVENT": "event-driven (PX4's events interface on state changes), not a stream",
    "COMMAND_ACK": "answers to commands: tested per command below",
    "STATUSTEXT": "event-driven: tested where the events happen",
    "PARAM_VALUE": "answers to PARAM_SET / PARAM_REQUEST_*: tested below",
    "AUTOPILOT_VERSION": "on request only (REQUEST_MESSAGE 148): tested below",
    "PING": "PX4 pings its peers itself (~1 Hz) to measure latency; the mock only answers pings",
    "COMMAND_LONG": "PX4's own gimbal-manager commands (1000/1001 to component 0) in AUTO modes; "
                    "the mock has no gimbal",
}


def _reference_dir() -> Path | None:
    return reference_dir((JSONL, TLOG, STEPS_CSV))


# ---- the recording -------------------------------------------------------------------------
@dataclass
class Reference:
    """The recorded PX4 session, times in seconds since its first message."""

    rows: list[dict]  # the jsonl, with "t" made relative
    tlog: list[tuple[float, Any]]  # (t, pymavlink message), same clock as rows
    steps_csv: Path
    spans: dict[str, tuple[float, float]] = field(default_factory=dict)

    @classmethod
    def load(cls, d: Path) -> Reference:
        rows = [json.loads(line) for line in (d / JSONL).read_text().splitlines() if line]
        t0 = rows[0]["t"]
        for r in rows:
            r["t"] -= t0
        log = mavutil.mavlink_connection(str(d / TLOG), dialect="development")
        tlog = []
        while (m := log.recv_match()) is not None:
            if m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN"):
                tlog.append((m._timestamp - t0, m))
        log.close()
        ref = cls(rows, tlog, d / STEPS_CSV)
        for r in rows:
            a, _ = ref.spans.get(r["phase"], (r["t"], r["t"]))
            ref.spans[r["phase"]] = (a, r["t"])
        return ref

    def px4(self, t0: float = -1.0, t1: float = 1e9, type_: str | None = None) -> list[dict]:
        return [r for r in self.rows if r["dir"] == "px4>sdk" and t0 <= r["t"] <= t1
                and (type_ is None or r["type"] == type_)]

    def sdk_commands(self) -> list[dict]:
        return [r for r in self.rows if r["dir"] == "sdk>px4" and r["type"] == "COMMAND_LONG"]

    def first(self, pred, rows=None) -> dict:
        return next(r for r in (self.rows if rows is None else rows) if pred(r))

    def ack_after(self, cmd_row: dict) -> dict:
        cmd = cmd_row["f"]["command"]
        return self.first(lambda r: r["t"] >= cmd_row["t"] and r["dir"] == "px4>sdk"
                          and r["type"] == "COMMAND_ACK" and r["f"]["command"] == cmd)

    def text_row(self, needle: str) -> dict:
        return self.first(lambda r: r["type"] == "STATUSTEXT" and r["dir"] == "px4>sdk"
                          and needle in r["f"]["text"])

    def events(self) -> dict[str, float]:
        """The session's boundaries, each at a recorded event the mock replay reproduces."""
        cmds = self.sdk_commands()

        def cmd(c: int, p2: float | None = None) -> dict:
            return next(r for r in cmds if r["f"]["command"] == c
                        and (p2 is None or r["f"]["param2"] == p2))

        sps = [r for r in self.rows if r["type"] == "SET_POSITION_TARGET_LOCAL_NED"
               and not r["dropped"]]
        return {
            "start": 0.0,
            "arm_ack": self.ack_after(cmd(400))["t"],
            "takeoff_ack": self.ack_after(cmd(22))["t"],
            "offboard_cmd": cmd(176, 6.0)["t"],
            "offboard_ack": self.ack_after(cmd(176, 6.0))["t"],
            "first_sp": sps[0]["t"],
            "last_sp": sps[-1]["t"],
            "hold_cmd": cmd(176, 4.0)["t"],
            "land_ack": self.ack_after(cmd(21))["t"],
            "disarm_text": self.text_row("Disarmed by landing")["t"],
            "end": self.rows[-1]["t"],
        }


@pytest.fixture(scope="module")
def ref() -> Reference:
    d = _reference_dir()
    if d is None:
        pytest.skip("PX4 reference recording not found: expected tests/data/reference or "
                    f"FLEET_REFERENCE_DIR with {JSONL}, {TLOG}, {STEPS_CSV}")
    return Reference.load(d)


# ---- a MAVSDK-like client that logs everything the mock sends -----------------------------
class Client:
    def __init__(self, url: str):
        self.c = mavutil.mavlink_connection(url, dialect="development",
                                            source_system=SDK_SYS, source_component=SDK_COMP)
        self.log: list[tuple[float, Any]] = []
        self.sysid = 1
        self.setpoint: tuple[float, float, float] | None = None  # NED velocity streamed
        self.sp_period_s = 0.05
        self.sp_mask, self.sp_frame = 0x09C7, 1
        self.sp_times: list[float] = []
        self.sent: list[tuple[float, str, int]] = []  # (t, "long"/"int", command)
        self._next_hb = 0.0
        self._next_sp = 0.0

    def close(self) -> None:
        self.c.close()

    def _periodic(self, now: float) -> None:
        if now >= self._next_hb and self.log:
            self.c.mav.heartbeat_send(6, 8, 0, 0, 0)  # as MAVSDK: GCS, no autopilot
            self._next_hb = now + 1.0
        if self.setpoint is not None and now >= self._next_sp:
            self.send_setpoint()
            self._next_sp = max(self._next_sp + self.sp_period_s, now)

    def send_setpoint(self, vel: tuple[float, float, float] | None = None) -> None:
        vn, ve, vd = vel if vel is not None else self.setpoint
        self.c.mav.set_position_target_local_ned_send(
            int(time.monotonic() * 1000) & 0xFFFFFFFF, self.sysid, 1, self.sp_frame,
            self.sp_mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0)
        self.sp_times.append(time.monotonic())

    def pump(self, seconds: float, until=None):
        """Receive (and log) for `seconds`, or until `until(msg)`; returns that message."""
        end = time.monotonic() + seconds
        while True:
            now = time.monotonic()
            if now >= end:
                return None
            self._periodic(now)
            m = self.c.recv_msg()
            if m is None:
                self.c.select(min(0.002, end - now))
                continue
            if m.get_type() == "BAD_DATA":
                continue
            self.log.append((time.monotonic(), m))
            if until is not None and until(m):
                return m

    def command(self, cmd: int, *params: float, use_int: bool = False, settle_s: float = 0.06
                ) -> tuple[int | None, float]:
        """Send COMMAND_LONG (or COMMAND_INT); returns (result, latency s) of its first ACK."""
        p = [float(x) for x in params] + [math.nan] * (7 - len(params))
        t = time.monotonic()
        if use_int:
            self.c.mav.command_int_send(self.sysid, 1, 0, cmd, 0, 0, *p[:4], 0, 0, 0.0)
        else:
            self.c.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        self.sent.append((t, "int" if use_int else "long", cmd))
        ack = self.pump(1.0, lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)
        latency = math.inf
        if ack is not None:
            latency = self.log[-1][0] - t
            self.pump(settle_s)  # a duplicate ACK would arrive in here
        return (None if ack is None else ack.result), latency

    # ---- queries on the log ----
    def msgs(self, t0: float, t1: float, type_: str | None = None) -> list[tuple[float, Any]]:
        return [(t, m) for t, m in self.log
                if t0 <= t <= t1 and (type_ is None or m.get_type() == type_)]

    def types(self, t0: float, t1: float) -> set[str]:
        return {m.get_type() for _, m in self.msgs(t0, t1)}


def _rate(times: list[float]) -> float | None:
    """Rate (Hz) from arrival times: intervals / span, so a window edge costs nothing."""
    if len(times) < 3:
        return None
    return (len(times) - 1) / (times[-1] - times[0])


def _runs(items: list) -> list:
    """Consecutive duplicates collapsed: the sequence of distinct states."""
    out: list = []
    for x in items:
        if not out or out[-1] != x:
            out.append(x)
    return out


def _hb(f) -> tuple[int, int, int, int, int]:
    g = f if isinstance(f, dict) else f.to_dict()
    return (g["type"], g["autopilot"], g["base_mode"], g["custom_mode"], g["system_status"])


# ---- the replayed session ------------------------------------------------------------------
@dataclass
class Flight:
    cl: Client
    marks: dict[str, float]
    param_echo: Any
    acks: list[tuple[dict, int | None, float]]  # (recorded command row, mock result, latency)


def _last_ack_t(cl: Client) -> float:
    return next(t for t, m in reversed(cl.log) if m.get_type() == "COMMAND_ACK")


IDLE_S = 3.0  # > 2 s: every 0.5 Hz stream shows up at least once
HOVER_S = 2.6


def _fly(cl: Client, ref: Reference) -> Flight:
    marks: dict[str, float] = {}
    acks: list[tuple[dict, int | None, float]] = []
    ev = ref.events()
    cmds = ref.sdk_commands()
    setpoints = [r for r in ref.rows if r["type"] == "SET_POSITION_TARGET_LOCAL_NED"]
    sp0 = setpoints[0]["f"]
    cl.sp_mask, cl.sp_frame = sp0["type_mask"], sp0["coordinate_frame"]
    cl.sp_period_s = float(np.median(np.diff([r["t"] for r in setpoints])))

    def replay(phases: tuple[str, ...]) -> None:
        for r in [c for c in cmds if c["phase"] in phases]:
            f = r["f"]
            params = [f[f"param{k}"] for k in range(1, 8)]
            result, lat = cl.command(f["command"], *params)
            acks.append((r, result, lat))

    hb = cl.pump(10.0, lambda m: m.get_type() == "HEARTBEAT")
    assert hb is not None, "no HEARTBEAT from the mock"
    cl.sysid = hb.get_srcSystem()
    marks["connect"] = time.monotonic()
    cl.pump(IDLE_S)
    marks["idle_end"] = time.monotonic()
    replay(("connect", "wait_health"))  # REQUEST_MESSAGE 148, SET_MESSAGE_INTERVAL, ... 242
    assert cl.pump(5.0, lambda m: m.get_type() == "SYS_STATUS"
                   and m.onboard_control_sensors_health & 0x10000000) is not None
    # set takeoff altitude as MAVSDK did: the recorded PARAM_SET, then arm, then takeoff
    ps = next(m for _, m in ref.tlog if m.get_type() == "PARAM_SET")
    cl.c.mav.param_set_send(cl.sysid, 1, ps.param_id.encode(), ps.param_value, ps.param_type)
    echo = cl.pump(1.0, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == ps.param_id)
    replay(("arm",))
    marks["arm_ack"] = _last_ack_t(cl)
    replay(("takeoff",))
    marks["takeoff_ack"] = _last_ack_t(cl)
    loiter = _hb(ref.px4(ev["takeoff_ack"], ev["offboard_cmd"], "HEARTBEAT")[-1]["f"])[3]
    up = cl.pump(25.0, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == loiter)
    assert up is not None, "takeoff never ended in the mode PX4 went to"
    marks["hover"] = cl.log[-1][0]
    cl.pump(HOVER_S)
    # OFFBOARD as MAVSDK: one setpoint, DO_SET_MODE, then the stream (values as recorded)
    fly_vn = max(r["f"]["vx"] for r in setpoints)
    cl.setpoint = (0.0, 0.0, 0.0)
    cl.send_setpoint()
    marks["offboard_cmd"] = time.monotonic()
    replay(("offboard_start",))
    marks["offboard_ack"] = _last_ack_t(cl)
    sps = [r for r in setpoints if not r["dropped"]]
    stop_fly = max(r["t"] for r in sps if r["f"]["vx"] > 0) - ev["first_sp"]
    cl.setpoint = (fly_vn, 0.0, 0.0)
    cl.pump(stop_fly - (time.monotonic() - marks["offboard_cmd"]))
    cl.setpoint = (0.0, 0.0, 0.0)
    cl.pump(ev["last_sp"] - ev["first_sp"] - (time.monotonic() - marks["offboard_cmd"]))
    cl.setpoint = None  # withheld, link kept alive (heartbeats go on)
    marks["last_sp"] = cl.sp_times[-1]
    cl.pump(ev["hold_cmd"] - ev["last_sp"] - (time.monotonic() - marks["last_sp"]))
    marks["hold_cmd"] = time.monotonic()
    replay(("setpoint_loss", "land"))  # DO_SET_MODE hold, NAV_LAND
    marks["land_ack"] = _last_ack_t(cl)
    done = cl.pump(45.0, lambda m: m.get_type() == "STATUSTEXT"
                   and "Disarmed by landing" in m.text)
    assert done is not None, "the mock never disarmed after landing"
    marks["disarm_text"] = cl.log[-1][0]
    cl.pump(ev["end"] - ev["disarm_text"])
    marks["end"] = time.monotonic()
    return Flight(cl, marks, echo, acks)


@pytest.fixture(scope="module")
def flight(ref: Reference) -> Flight:
    with running_mock(1, boot_time=1.0) as (ports, proc):
        cl = Client(ports.client_url(0, "udpin:"))
        try:
            fl = _fly(cl, ref)
        finally:
            cl.close()
        assert proc.poll() is None, "the mock died"
    return fl


def _windows(ref: Reference, fl: Flight) -> dict[str, tuple[tuple[float, float],
                                                          tuple[float, float]]]:
    """Named windows as ((px4 t0, t1), (mock t0, t1)), bounded by the same events."""
    ev, mk = ref.events(), fl.marks
    return {
        "disarmed idle": ((ev["start"], ev["arm_ack"]), (mk["connect"], mk["arm_ack"])),
        "takeoff+hover": ((ev["takeoff_ack"], ev["offboard_cmd"]),
                          (mk["takeoff_ack"], mk["offboard_cmd"])),
        "offboard": ((ev["offboard_ack"], ev["last_sp"]), (mk["offboard_ack"], mk["last_sp"])),
        "after setpoint loss": ((ev["last_sp"], ev["hold_cmd"]), (mk["last_sp"], mk["hold_cmd"])),
        "landing": ((ev["land_ack"], ev["disarm_text"]), (mk["land_ack"], mk["disarm_text"])),
        "disarmed after landing": ((ev["disarm_text"], ev["end"]),
                                   (mk["disarm_text"], mk["end"])),
    }


# ---- 1. message types ------------------------------------------------------------------------
def test_message_types_per_phase_equal_px4s(ref: Reference, flight: Flight) -> None:
    sp = ref.spans
    cl, mk = flight.cl, flight.marks
    idle_px4 = set().union(*({r["type"] for r in ref.px4(*sp[p])}
                             for p in ("startup", "connect", "wait_health", "disarmed")))
    cases = {
        # PX4's disarmed time is split (before arming, after landing): their union
        "disarmed idle": (idle_px4, cl.types(mk["connect"], mk["idle_end"])),
        # PX4's "takeoff" phase ends hovering in AUTO.LOITER before OFFBOARD
        "hover after takeoff": ({r["type"] for r in ref.px4(*sp["takeoff"])},
                                cl.types(mk["hover"], mk["offboard_cmd"])),
        "offboard": ({r["type"] for r in ref.px4(*sp["offboard_fly"])},
                     cl.types(mk["offboard_ack"], mk["last_sp"])),
    }
    problems = []
    for name, (px4, mock) in cases.items():
        px4, mock = px4 - EXCLUDED.keys(), mock - EXCLUDED.keys()
        if px4 != mock:
            problems.append(f"{name}: PX4 only {sorted(px4 - mock)}, mock only "
                            f"{sorted(mock - px4)}")
    assert not problems, "\n".join(problems)


# ---- 2. rates --------------------------------------------------------------------------------
def _rate_table(ref: Reference, fl: Flight) -> tuple[list[tuple], list[str]]:
    ev, mk, cl = ref.events(), fl.marks, fl.cl
    # EXTENDED_SYS_STATE is 5 Hz until MAVSDK's SET_MESSAGE_INTERVAL(245, 1 s), 1 Hz after: the
    # idle window ends at that command on both sides.
    interval_cmd = next(r["t"] for r in ref.sdk_commands() if r["f"]["command"] == 511)
    comparisons = {
        "idle": ((ev["start"], interval_cmd), (mk["connect"], mk["idle_end"])),
        "takeoff+hover": ((ev["takeoff_ack"], ev["offboard_cmd"]),
                          (mk["takeoff_ack"], mk["offboard_cmd"])),
        "offboard": ((ev["offboard_ack"], ev["last_sp"]), (mk["offboard_ack"], mk["last_sp"])),
    }
    rows, bad = [], []
    for phase, ((a, b), (c, d)) in comparisons.items():
        px4_t: dict[str, list[float]] = {}
        for r in ref.px4(a, b):
            px4_t.setdefault(r["type"], []).append(r["t"])
        mock_t: dict[str, list[float]] = {}
        for t, m in cl.msgs(c, d):
            mock_t.setdefault(m.get_type(), []).append(t)
        for name in sorted(set(px4_t) | set(mock_t)):
            if name in EXCLUDED:
                continue
            rp, rm = _rate(px4_t.get(name, [])), _rate(mock_t.get(name, []))
            if rp is None or (phase == "idle" and len(px4_t[name]) < 5):
                continue  # too few PX4 samples in this window for a rate
            rows.append((phase, name, rp, rm))
            if rm is None or abs(rm / rp - 1.0) > RATE_TOL:
                bad.append(f"{phase} {name}: PX4 {rp:.2f} Hz, mock "
                           f"{'-' if rm is None else f'{rm:.2f}'} Hz")
    return rows, bad


def test_stream_rates_within_20_percent_of_px4s(ref: Reference, flight: Flight) -> None:
    rows, bad = _rate_table(ref, flight)
    table = "\n".join(f"{p:14s} {n:28s} PX4 {rp:7.2f}  mock {rm if rm is None else f'{rm:7.2f}'}"
                      for p, n, rp, rm in rows)
    print("\n" + table)
    compared = {n for p, n, *_ in rows if p == "offboard"}
    assert {"ATTITUDE", "GLOBAL_POSITION_INT", "HEARTBEAT", "HOME_POSITION",
            "EXTENDED_SYS_STATE"} <= compared
    assert any(p == "takeoff+hover" and n == "POSITION_TARGET_GLOBAL_INT" for p, n, *_ in rows)
    assert any(p == "idle" and n == "EXTENDED_SYS_STATE" for p, n, *_ in rows)
    assert not bad, "\n".join(bad) + "\n" + table


# ---- 3. HEARTBEAT per phase --------------------------------------------------------------------
def test_heartbeat_per_phase_equals_px4s(ref: Reference, flight: Flight) -> None:
    cl = flight.cl
    problems = []
    seq_px4, seq_mock = [], []
    for name, ((a, b), (c, d)) in _windows(ref, flight).items():
        px4 = _runs([_hb(r["f"]) for r in ref.px4(a, b, "HEARTBEAT") if r["src"] == [1, 1]])
        mock = _runs([_hb(m) for _, m in cl.msgs(c, d, "HEARTBEAT")])
        seq_px4 += px4
        seq_mock += mock
        if name == "after setpoint loss":
            # PX4 still reported OFFBOARD once, 1.117 s after the last setpoint; whether the
            # mock's 1 Hz HEARTBEAT falls into that first second is chance: the failsafe state
            # (last) must match and anything before it must be PX4's.
            ok = bool(mock) and mock == px4[-len(mock):]
        else:
            ok = mock == px4
        if not ok:
            problems.append(f"{name}: PX4 {px4}, mock {mock}")
    assert not problems, "\n".join(problems)
    # and the whole session goes through the same states in the same order
    assert _runs(seq_mock) == _runs(seq_px4)
    # the named states of the brief, each as PX4 had it
    w = _windows(ref, flight)
    named = {
        "disarmed idle": ("disarmed idle", 0), "takeoff": ("takeoff+hover", 0),
        "hover after takeoff": ("takeoff+hover", -1), "offboard": ("offboard", 0),
        "failsafe": ("after setpoint loss", -1), "landing": ("landing", 0),
        "disarmed after landing": ("disarmed after landing", -1),
    }
    for label, (win, k) in named.items():
        (a, b), (c, d) = w[win]
        px4 = _runs([_hb(r["f"]) for r in ref.px4(a, b, "HEARTBEAT") if r["src"] == [1, 1]])[k]
        mock = _runs([_hb(m) for _, m in cl.msgs(c, d, "HEARTBEAT")])[k]
        assert mock == px4, f"{label}: PX4 {px4}, mock {mock}"


def test_landed_state_and_current_mode_per_phase_equal_px4s(ref: Reference,
                                                            flight: Flight) -> None:
    cl = flight.cl
    problems = []
    before: set = set()  # the state PX4 was in when the window opened
    for name, ((a, b), (c, d)) in _windows(ref, flight).items():
        px4 = _runs([r["f"]["landed_state"] for r in ref.px4(a, b, "EXTENDED_SYS_STATE")])
        mock = _runs([m.landed_state for _, m in cl.msgs(c, d, "EXTENDED_SYS_STATE")])
        if mock != px4:
            problems.append(f"{name}: landed_state PX4 {px4}, mock {mock}")
        # CURRENT_MODE is 0.5 Hz: the mock may show only states PX4 showed in the window (or
        # the one it came from), and must end in PX4's last one
        px4_cm = ref.px4(a, b, "CURRENT_MODE")
        px4m = _runs([(r["f"]["standard_mode"], r["f"]["custom_mode"]) for r in px4_cm])
        mock_cm = [m for _, m in cl.msgs(c, d, "CURRENT_MODE")]
        mockm = _runs([(m.standard_mode, m.custom_mode) for m in mock_cm])
        if px4m and (not mockm or not set(mockm) <= set(px4m) | before
                     or mockm[-1] != px4m[-1]):
            problems.append(f"{name}: CURRENT_MODE (standard, custom) PX4 {px4m}, mock {mockm}")
        if name != "after setpoint loss":  # see test_current_mode_keeps_the_users_intention
            px4i = {r["f"]["intended_custom_mode"] for r in px4_cm}
            mocki = {m.intended_custom_mode for m in mock_cm
                     if (m.standard_mode, m.custom_mode) in set(px4m)}
            if px4i and not mocki <= px4i:
                problems.append(f"{name}: CURRENT_MODE intended_custom_mode PX4 {px4i}, "
                                f"mock {mocki}")
        if px4m:
            before = {px4m[-1]}
    assert not problems, "\n".join(problems)


def test_current_mode_keeps_the_users_intention_in_failsafe(ref: Reference,
                                                            flight: Flight) -> None:
    # PX4 reports the failsafe's mode in custom_mode and the user's (OFFBOARD) in
    # intended_custom_mode
    ev, mk = ref.events(), flight.marks
    px4 = {(r["f"]["custom_mode"], r["f"]["intended_custom_mode"])
           for r in ref.px4(ev["last_sp"], ev["hold_cmd"], "CURRENT_MODE")}
    mock = {(m.custom_mode, m.intended_custom_mode)
            for _, m in flight.cl.msgs(mk["last_sp"], mk["hold_cmd"], "CURRENT_MODE")
            if m.custom_mode != 6 << 16}
    assert mock and mock <= px4, f"PX4 {px4}, mock {mock}"


# ---- 4. offboard loss --------------------------------------------------------------------------
def test_offboard_loss_failsafe_timing_and_mode(ref: Reference, flight: Flight) -> None:
    ev, cl, mk = ref.events(), flight.cl, flight.marks
    # What PX4 did, read off the recording: the last OFFBOARD HEARTBEAT came 1.117 s after the
    # last setpoint and the RTL STATUSTEXT at +1.157 s, so PX4 switched inside that bracket. That
    # is COM_OF_LOSS_T = 1.0 s of PX4 time (SIH ran at ~0.98 of real time: ~1.02 s wall) plus the
    # commander -> navigator hand-over before the navigator publishes its text. The mock switches
    # in its physics tick with no such pipeline, so what we compare is the mock's switch instant
    # (its STATUSTEXT, cross-checked against its HEARTBEATs and the first AUTO-only
    # POSITION_TARGET_GLOBAL_INT) with PX4's timeout, 1.0 s +- 0.1 s, and require it to be no
    # later than PX4's own text.
    rtl_row = ref.first(lambda r: r["type"] == "STATUSTEXT" and r["t"] > ev["last_sp"]
                        and r["dir"] == "px4>sdk")
    px4_text = rtl_row["f"]["text"].strip()
    px4_delay = rtl_row["t"] - ev["last_sp"]
    px4_hbs = ref.px4(ev["last_sp"], ev["hold_cmd"], "HEARTBEAT")
    px4_last_ob = max(r["t"] for r in px4_hbs if r["f"]["custom_mode"] == (6 << 16))
    assert px4_last_ob - ev["last_sp"] < px4_delay < COM_OF_LOSS_T_S + 0.2  # the bracket
    fs = _hb(next(r for r in px4_hbs if r["f"]["custom_mode"] != (6 << 16))["f"])

    pattern = re.escape(px4_text)
    pattern = re.sub(r"\d+", r"\\d+", pattern)  # the altitudes depend on the home
    texts = cl.msgs(mk["last_sp"], mk["hold_cmd"], "STATUSTEXT")
    rtl = [(t, m) for t, m in texts if re.search(pattern, m.text)]
    assert rtl, f"no STATUSTEXT like {px4_text!r}: {[m.text for _, m in texts]}"
    t_sw, m_sw = rtl[0]
    delay = t_sw - mk["last_sp"]
    print(f"\noffboard loss: mock left OFFBOARD {delay:.3f} s after the last setpoint "
          f"(PX4: last OFFBOARD HEARTBEAT +{px4_last_ob - ev['last_sp']:.3f} s, "
          f"text +{px4_delay:.3f} s); mock text {m_sw.text!r}")
    assert abs(delay - COM_OF_LOSS_T_S) <= 0.1, f"mock left OFFBOARD {delay:.3f} s after"
    assert delay <= px4_delay + 0.02
    assert m_sw.severity == rtl_row["f"]["severity"]
    # "(N m above destination)": PX4 and the mock both returned from a few metres off home
    assert re.findall(r"\d+", m_sw.text)[1:] == re.findall(r"\d+", px4_text)[1:]
    # HEARTBEATs: OFFBOARD until the switch, then PX4's failsafe state (AUTO.RTL, CRITICAL)
    for t, m in cl.msgs(mk["last_sp"], mk["hold_cmd"], "HEARTBEAT"):
        if t < t_sw - 0.02:
            assert m.custom_mode == 6 << 16, f"left OFFBOARD before its text ({t - t_sw:+.3f})"
        elif t > t_sw + 0.02:
            assert _hb(m) == fs, f"after the switch {_hb(m)}, PX4 {fs}"
    assert fs[3] == (4 << 16 | 5 << 24) and fs[4] == 5  # what PX4 did: AUTO.RTL, CRITICAL
    ptgi = cl.msgs(mk["last_sp"], mk["hold_cmd"], "POSITION_TARGET_GLOBAL_INT")
    # the AUTO-only target stream starts at the switch, not before, and within three periods
    # of its 10 Hz (a shared machine stretches the mock's ticks by 0.1-0.2 s at times: timing
    # noise, not behaviour; the switch instant itself is held to PX4's above)
    assert ptgi, "AUTO-mode target stream did not start"
    assert t_sw - 0.02 <= ptgi[0][0] < t_sw + 0.3, f"target stream at {ptgi[0][0] - t_sw:+.3f} s"
    cm = [m for t, m in cl.msgs(t_sw + 0.02, mk["hold_cmd"], "CURRENT_MODE")]
    px4_cm = next(r["f"] for r in ref.px4(ev["last_sp"], ev["hold_cmd"], "CURRENT_MODE")
                  if r["f"]["custom_mode"] != 6 << 16)
    assert cm and all((m.standard_mode, m.custom_mode) == (px4_cm["standard_mode"],
                                                           px4_cm["custom_mode"]) for m in cm)


# ---- 5. commands as recorded -------------------------------------------------------------------
def test_recorded_commands_answered_as_px4_did(ref: Reference, flight: Flight) -> None:
    assert {tuple(r["src"]) for r in ref.sdk_commands()} == {(SDK_SYS, SDK_COMP)}
    assert len(flight.acks) == len(ref.sdk_commands())
    for row, result, latency in flight.acks:
        f = row["f"]
        want = ref.ack_after(row)["f"]
        label = f"command {f['command']} ({row['phase']})"
        assert result == want["result"], f"{label}: result {result}, PX4 {want['result']}"
        assert latency < ACK_DEADLINE_S, f"{label}: ACK after {latency * 1000:.0f} ms"
    print("\nACK latency, mock vs PX4 (ms): " + ", ".join(
        f"{r['f']['command']} {lat * 1e3:.1f}/{(ref.ack_after(r)['t'] - r['t']) * 1e3:.1f}"
        for r, _, lat in flight.acks))
    _one_ack_each(flight.cl)
    for _, m in flight.cl.msgs(0, math.inf, "COMMAND_ACK"):
        assert (m.target_system, m.target_component) == (SDK_SYS, SDK_COMP)


def _one_ack_each(cl: Client) -> None:
    """Every command sent got exactly one COMMAND_ACK (for its id) before the next command."""
    ends = [t for t, *_ in cl.sent[1:]] + [math.inf]
    for (t, kind, cmd), t_next in zip(cl.sent, ends, strict=True):
        n = sum(1 for _, m in cl.msgs(t, t_next, "COMMAND_ACK") if m.command == cmd)
        assert n == 1, f"COMMAND_{kind.upper()} {cmd}: {n} ACKs"


def test_param_set_echo_and_takeoff_to_that_altitude(ref: Reference, flight: Flight) -> None:
    ps_t, ps = next((t, m) for t, m in ref.tlog if m.get_type() == "PARAM_SET")
    px4_echo = next(m for t, m in ref.tlog if m.get_type() == "PARAM_VALUE" and t >= ps_t)
    echo = flight.param_echo
    assert echo is not None, "no PARAM_VALUE after PARAM_SET"
    assert (echo.param_id, echo.param_value, echo.param_type) == (
        px4_echo.param_id, px4_echo.param_value, px4_echo.param_type)
    # PX4's confirmation text, as recorded (PX4 ends its texts with a tab for its events tooling)
    px4_text = ref.text_row("takeoff altitude")["f"]["text"].strip()
    texts = [m.text.strip() for _, m in flight.cl.msgs(0, math.inf, "STATUSTEXT")]
    assert px4_text in texts
    mk = flight.marks
    z = [m.z for _, m in flight.cl.msgs(mk["offboard_cmd"] - 1.0, mk["offboard_cmd"],
                                        "LOCAL_POSITION_NED")]
    z0 = [m.z for _, m in flight.cl.msgs(0, mk["takeoff_ack"], "LOCAL_POSITION_NED")][-1]
    assert abs(-(float(np.median(z)) - z0) - ps.param_value) < 0.3


# ---- 6. takeoff profile ------------------------------------------------------------------------
def _climb_metrics(t: np.ndarray, h: np.ndarray, height: float) -> tuple[float, float]:
    """(time to 90 % of height, overshoot as a fraction of height); t from the command."""
    above = np.nonzero(h >= 0.9 * height)[0]
    assert above.size, "never reached 90 % of the takeoff height"
    return float(t[above[0]]), float((h.max() - height) / height)


def test_takeoff_profile_is_px4_like(ref: Reference, flight: Flight) -> None:
    ev = ref.events()
    # PX4, this session (MIS_TAKEOFF_ALT = 3): local z from the NAV_TAKEOFF command; the height
    # it settled at is taken early in OFFBOARD (vz = 0 commanded, transients gone).
    t_cmd = next(r["t"] for r in ref.sdk_commands() if r["f"]["command"] == 22)
    lp = [(t, m.z) for t, m in ref.tlog if m.get_type() == "LOCAL_POSITION_NED"
          and m.get_srcSystem() == 1]
    t1 = np.array([t for t, _ in lp]) - t_cmd
    h1 = -(np.array([z for _, z in lp]) - float(np.interp(0.0, t1, [z for _, z in lp])))
    ob = ev["offboard_ack"] - t_cmd
    sel = (t1 >= 0) & (t1 <= ob + 1.5)
    H1 = float(np.median(h1[(t1 >= ob + 0.5) & (t1 <= ob + 1.5)]))
    px4_tlog = _climb_metrics(t1[sel], h1[sel], H1)
    # PX4, the velocity-steps run: phase "takeoff", d column, settled over its last second
    with ref.steps_csv.open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["phase"] == "takeoff"]
    t2 = np.array([float(r["t_s"]) for r in rows])
    t2 -= t2[0]
    h2 = -(np.array([float(r["d"]) for r in rows]) - float(rows[0]["d"]))
    H2 = float(np.median(h2[t2 >= t2[-1] - 1.0]))
    px4_csv = _climb_metrics(t2, h2, H2)
    # the mock, same measure: from its NAV_TAKEOFF ACK to the start of OFFBOARD
    mk, cl = flight.marks, flight.cl
    lm = cl.msgs(mk["takeoff_ack"] - 0.5, mk["offboard_cmd"], "LOCAL_POSITION_NED")
    tm = np.array([t for t, _ in lm]) - mk["takeoff_ack"]
    zm = np.array([m.z for _, m in lm])
    hm = -(zm - float(np.interp(0.0, tm, zm)))
    Hm = float(np.median(hm[tm >= tm[-1] - 1.0]))
    sel = tm >= 0
    mock = _climb_metrics(tm[sel], hm[sel], Hm)
    print(f"\ntakeoff: t90 / overshoot  PX4 session {px4_tlog[0]:.2f} s / {px4_tlog[1]:+.1%} "
          f"(H {H1:.2f} m), PX4 steps run {px4_csv[0]:.2f} s / {px4_csv[1]:+.1%} "
          f"(H {H2:.2f} m), mock {mock[0]:.2f} s / {mock[1]:+.1%} (H {Hm:.2f} m)")
    for name, px4 in (("session", px4_tlog), ("steps run", px4_csv)):
        assert abs(mock[0] / px4[0] - 1.0) <= 0.30, \
            f"t90 {mock[0]:.2f} s vs PX4 {name} {px4[0]:.2f} s"
    assert mock[1] < 0.15 and px4_tlog[1] < 0.15 and px4_csv[1] < 0.15


# ---- 5. commands the recording does not exercise ------------------------------------------------
def _bytewise(f: float) -> int:
    return struct.unpack("<i", struct.pack("<f", f))[0]


def _as_bytewise(i: int) -> float:
    return struct.unpack("<f", struct.pack("<i", i))[0]


def test_commands_answered_as_px4_does(ref: Reference) -> None:
    mav = mavutil.mavlink
    with running_mock(1, boot_time=3.0) as (ports, proc):
        cl = Client(ports.client_url(0, "udpin:"))
        try:
            hb = cl.pump(10.0, lambda m: m.get_type() == "HEARTBEAT")
            assert hb is not None
            cl.sysid = hb.get_srcSystem()
            t_boot = time.monotonic()
            # ARM before the preflight checks pass: refused. PX4's Commander answers a denied
            # arming with TEMPORARILY_REJECTED (1), not DENIED (2).
            res, _ = cl.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert res == mav.MAV_RESULT_TEMPORARILY_REJECTED
            # unknown commands: UNSUPPORTED, never silence; COMMAND_INT too
            assert cl.command(45123)[0] == mav.MAV_RESULT_UNSUPPORTED
            assert cl.command(45123, use_int=True)[0] == mav.MAV_RESULT_UNSUPPORTED
            # OFFBOARD without setpoints: rejected; with one in the last second: accepted
            res, _ = cl.command(mav.MAV_CMD_DO_SET_MODE, 129, 6, 0)
            assert res not in (None, mav.MAV_RESULT_ACCEPTED)
            cl.send_setpoint((0.0, 0.0, 0.0))
            cl.pump(0.1)
            assert cl.command(mav.MAV_CMD_DO_SET_MODE, 129, 6, 0)[0] == mav.MAV_RESULT_ACCEPTED
            assert cl.pump(1.5, lambda m: m.get_type() == "HEARTBEAT"
                           and m.custom_mode == 6 << 16) is not None
            assert cl.command(mav.MAV_CMD_DO_SET_MODE, 129, 4, 3,
                              use_int=True)[0] == mav.MAV_RESULT_ACCEPTED
            cl.pump(1.1)  # the last setpoint is now more than a second old
            res, _ = cl.command(mav.MAV_CMD_DO_SET_MODE, 129, 6, 0)
            assert res not in (None, mav.MAV_RESULT_ACCEPTED)
            # REQUEST_MESSAGE answered as PX4 did: the message, then the ACK (recorded order)
            for mid, name in ((148, "AUTOPILOT_VERSION"), (242, "HOME_POSITION")):
                for use_int in (False, True):
                    t = time.monotonic()
                    assert cl.command(512, mid, use_int=use_int)[0] == mav.MAV_RESULT_ACCEPTED
                    got = [m.get_type() for _, m in cl.msgs(t, math.inf)
                           if m.get_type() in (name, "COMMAND_ACK")]
                    assert got[:2] == [name, "COMMAND_ACK"], got
            px4_av = next(m for _, m in ref.tlog if m.get_type() == "AUTOPILOT_VERSION")
            av = next(m for _, m in reversed(cl.log) if m.get_type() == "AUTOPILOT_VERSION")
            assert (av.capabilities, av.flight_sw_version) == (px4_av.capabilities,
                                                               px4_av.flight_sw_version)
            # SET_MESSAGE_INTERVAL changes a rate; -1 stops the stream; 0 restores the default
            vfr = mav.MAVLINK_MSG_ID_VFR_HUD
            assert cl.command(511, vfr, 500_000)[0] == mav.MAV_RESULT_ACCEPTED
            cl.pump(0.6)
            t = time.monotonic()
            cl.pump(4.1)  # 8 intervals: one message late on a loaded machine moves it < 10 %
            r2 = _rate([t for t, _ in cl.msgs(t, math.inf, "VFR_HUD")])
            assert r2 is not None and abs(r2 / 2.0 - 1) < RATE_TOL, r2
            assert cl.command(511, vfr, -1)[0] == mav.MAV_RESULT_ACCEPTED
            t = time.monotonic()
            cl.pump(1.2)
            assert not cl.msgs(t + 0.05, math.inf, "VFR_HUD")
            assert cl.command(511, vfr, 0)[0] == mav.MAV_RESULT_ACCEPTED
            t = time.monotonic()
            cl.pump(1.0)
            px4_vfr = _rate([r["t"] for r in ref.px4(*ref.spans["offboard_fly"], "VFR_HUD")])
            r0 = _rate([t for t, _ in cl.msgs(t, math.inf, "VFR_HUD")])
            assert r0 is not None and abs(r0 / px4_vfr - 1) < RATE_TOL, (r0, px4_vfr)
            # PING (a request has target 0/0): answered to the sender with the same stamp/seq
            t = time.monotonic()
            cl.c.mav.ping_send(123_456_789, 77, 0, 0)
            pong = cl.pump(0.5, lambda m: m.get_type() == "PING" and m.seq == 77)
            assert pong is not None and time.monotonic() - t < ACK_DEADLINE_S
            assert (pong.time_usec, pong.target_system, pong.target_component) == (
                123_456_789, SDK_SYS, SDK_COMP)
            # TIMESYNC request (tc1 = 0): answered with our ts1 and the vehicle's clock
            cl.c.mav.timesync_send(0, 987_654_321)
            ts = cl.pump(0.5, lambda m: m.get_type() == "TIMESYNC" and m.ts1 == 987_654_321)
            assert ts is not None and ts.tc1 != 0
            # PARAM_REQUEST_LIST: every parameter, indices 0..n-1, one param_count
            t = time.monotonic()
            cl.c.mav.param_request_list_send(cl.sysid, 1)
            cl.pump(1.0)
            pv = [m for _, m in cl.msgs(t, math.inf, "PARAM_VALUE")]
            counts = {m.param_count for m in pv}
            assert len(counts) == 1
            n = counts.pop()
            assert sorted(m.param_index for m in pv) == list(range(n))
            assert len({m.param_id for m in pv}) == n
            by_name = {m.param_id: m for m in pv}
            assert {m.param_type for m in pv} <= {mav.MAV_PARAM_TYPE_INT32,
                                                  mav.MAV_PARAM_TYPE_REAL32}
            # PX4's parameter types for the ones the recording shows
            assert by_name["MIS_TAKEOFF_ALT"].param_type == next(
                m.param_type for _, m in ref.tlog if m.get_type() == "PARAM_VALUE")
            # INT32 parameters travel bytewise in the float, as PX4 sends them
            ints = [m for m in pv if m.param_type == mav.MAV_PARAM_TYPE_INT32]
            assert ints
            assert _bytewise(by_name["MAV_SYS_ID"].param_value) == cl.sysid
            assert _bytewise(by_name["SYS_AUTOSTART"].param_value) == 10040  # SIH quadx
            cl.c.mav.param_set_send(cl.sysid, 1, b"BAT1_N_CELLS", _as_bytewise(3),
                                    mav.MAV_PARAM_TYPE_INT32)
            echo = cl.pump(0.5, lambda m: m.get_type() == "PARAM_VALUE"
                           and m.param_id == "BAT1_N_CELLS")
            assert echo is not None and echo.param_type == mav.MAV_PARAM_TYPE_INT32
            assert _bytewise(echo.param_value) == 3
            cl.c.mav.param_request_read_send(cl.sysid, 1, b"MAV_SYS_ID", -1)
            rd = cl.pump(0.5, lambda m: m.get_type() == "PARAM_VALUE"
                         and m.param_id == "MAV_SYS_ID")
            assert rd is not None and rd.param_index == by_name["MAV_SYS_ID"].param_index
            # once booted, ARM and DISARM are accepted
            cl.pump(max(0.0, 3.3 - (time.monotonic() - t_boot)))
            assert cl.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == mav.MAV_RESULT_ACCEPTED
            assert cl.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)[0] == mav.MAV_RESULT_ACCEPTED
            cl.pump(0.1)
            # every command, LONG or INT: one ACK each, within the deadline, to the sender
            _one_ack_each(cl)
            for t_send, _, cmd in cl.sent:
                ack = next((t for t, m in cl.msgs(t_send, math.inf, "COMMAND_ACK")
                            if m.command == cmd), math.inf)
                assert ack - t_send < ACK_DEADLINE_S, f"{cmd}: {(ack - t_send) * 1e3:.0f} ms"
            assert Counter((m.target_system, m.target_component)
                           for _, m in cl.msgs(0, math.inf, "COMMAND_ACK")).keys() == {
                (SDK_SYS, SDK_COMP)}
        finally:
            cl.close()
        assert proc.poll() is None, "the mock died"


def test_mission_request_list_answered_with_no_mission() -> None:
    with running_mock(1, boot_time=1.0) as (ports, _proc):
        cl = Client(ports.client_url(0, "udpin:"))
        try:
            hb = cl.pump(10.0, lambda m: m.get_type() == "HEARTBEAT")
            assert hb is not None
            cl.sysid = hb.get_srcSystem()
            cl.c.mav.mission_request_list_send(cl.sysid, 1, 0)
            mc = cl.pump(0.5, lambda m: m.get_type() == "MISSION_COUNT")
        finally:
            cl.close()
    assert mc is not None and mc.count == 0
    assert (mc.target_system, mc.target_component) == (SDK_SYS, SDK_COMP)
