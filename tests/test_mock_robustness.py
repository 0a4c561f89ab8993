"""The SITL mock under hostile input: fuzzing, per-vehicle isolation, MAVLink 2 signing, and
setpoints with NaN, inf or absurd values. Every test talks to a real `python -m sitl_mock`
process over loopback UDP, with raw sockets (so that the bytes on the wire are ours).

Numbers (packets, rates, RSS) are printed; run with `-s` to see them.
"""

from __future__ import annotations

import hashlib
import math
import socket
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable

import numpy as np
import psutil
import pytest
from hostile import (
    ARMED_FLAG,
    CMD_ARM,
    CMD_DO_SET_MODE,
    CMD_REQUEST_MESSAGE,
    CMD_SET_MESSAGE_INTERVAL,
    GCS_COMP,
    GCS_SYS,
    ID_AUTOPILOT_VERSION,
    MAV_STATE_CRITICAL,
    MODE_OFFBOARD,
    MODE_RTL,
    PARAM_NAMES,
    Endpoint,
    Every,
    armable,
    bad_setpoint_pool,
    bulk_packets,
    enter_offboard,
    frame_v2,
    heartbeat,
    hypothesis_pool,
    make_codec,
    ned,
    params_of,
    parse_datagram,
    rss_mb,
    run_until,
    sanitize,
    set_param,
    setpoint_msg,
    signing_now,
    story,
    take_off,
    ticks,
    udp_drops,
)
from mockfleet import running_mock
from pymavlink.dialects.v20 import development as mav

from sitl_mock.px4 import PARAMS

pytestmark = pytest.mark.slow


# ---- 1. fuzz ------------------------------------------------------------------------------------
N_FUZZ = 120_000
BATCH = 64  # datagrams in flight per port: fits any socket's receive buffer (212 kB default)


def test_fuzz_leaves_every_vehicle_alive_sane_and_flyable() -> None:
    rng = np.random.default_rng(20240611)
    t0 = time.monotonic()
    pool = hypothesis_pool(600)
    t_hyp = time.monotonic() - t0
    packets, dropped = sanitize(bulk_packets(rng, N_FUZZ + 2000, pool))
    packets = packets[:N_FUZZ]
    assert len(packets) == N_FUZZ
    t_gen = time.monotonic() - t0
    kinds = Counter("empty" if not p else "no magic" if p[0] not in (0xFD, 0xFE) else
                    "0xFD (v2)" if p[0] == 0xFD else "0xFE (v1)" for p in packets)
    codec = make_codec(1, 1)
    decodable = sum(1 for p in packets if parse_datagram(codec, p))
    n = 3
    with running_mock(n) as (ports, proc):
        vport = [ports.onboard_port + i for i in range(n)] + [ports.gcs_port + i
                                                              for i in range(n)]
        fuzzers = [Endpoint(p, (k % n) + 1, sysid=246, compid=1) for k, p in enumerate(vport)]
        seen_armed, non_finite, moved, faults = [], [], [], []

        def watch(k: int) -> Callable[[object], None]:
            def hook(m) -> None:
                t = m.get_type()
                if t == "HEARTBEAT" and m.base_mode & ARMED_FLAG:
                    seen_armed.append(k)
                elif t == "LOCAL_POSITION_NED":
                    v = [m.x, m.y, m.z, m.vx, m.vy, m.vz]
                    if not all(math.isfinite(x) for x in v):
                        non_finite.append((k, v))
                    elif max(abs(x) for x in v) > 0.01:
                        moved.append((k, v))
                elif t == "ATTITUDE" and not all(math.isfinite(x) for x in (m.roll, m.pitch,
                                                                              m.yaw)):
                    non_finite.append((k, t))
                elif t == "STATUSTEXT" and m.text.startswith("mock fault"):
                    faults.append((k, m.text))  # the mock caught an exception of its own
            return hook

        for k, f in enumerate(fuzzers):
            f.hooks.append(watch(k))
        time.sleep(1.5)  # boot
        assert proc.poll() is None
        drops0 = udp_drops(vport)
        per_port = [packets[k::len(vport)] for k in range(len(vport))]
        nbatch = math.ceil(len(per_port[0]) / BATCH)
        rss: list[tuple[int, float]] = []
        missing_pongs = 0
        t_start = time.monotonic()
        sent = 0
        for b in range(nbatch):
            for k, f in enumerate(fuzzers):
                f.inbox.clear()
                for p in per_port[k][b * BATCH:(b + 1) * BATCH]:
                    f.send_raw(p)
                    sent += 1
                f.send(mav.MAVLink_ping_message(b, 100000 + b, 0, 0))
            pending = set(range(len(fuzzers)))

            def pongs(b=b, pending=pending) -> bool:
                for k in list(pending):
                    if fuzzers[k].take(lambda m, b=b: m.get_type() == "PING" and
                                       m.seq == 100000 + b and m.target_system == 246):
                        pending.discard(k)
                return not pending

            ok = run_until(fuzzers, pongs, 1.0)
            missing_pongs += 0 if ok else 1
            assert missing_pongs <= 3, (
                f"batch {b}: valid PINGs sent after garbage went unanswered {missing_pongs} times")
            if b % max(1, nbatch // 10) == 0 or b == nbatch - 1:
                rss.append((sent, rss_mb(proc)))
        elapsed = time.monotonic() - t_start
        drops = None if drops0 is None else udp_drops(vport) - drops0
        alive = proc.poll() is None
        telemetry = sum(f.datagrams for f in fuzzers)
        hb = [f.counts["HEARTBEAT"] for f in fuzzers]
        print(f"\nfuzz: hypothesis pool {len(pool)} msgs in {t_hyp:.1f} s, {N_FUZZ} packets "
              f"generated in {t_gen:.1f} s ({dropped} state-changing orders left out); first "
              f"byte {dict(kinds)}; {decodable} hold at least one valid message")
        print(f"fuzz: sent {sent} datagrams to {len(vport)} ports in {elapsed:.1f} s = "
              f"{sent / elapsed:.0f}/s, kernel drops {drops}, missing pongs {missing_pongs}, "
              f"telemetry received meanwhile {telemetry} (heartbeats per link {hb})")
        print("fuzz: RSS (packets sent, MiB): " + ", ".join(f"{s}: {r:.1f}" for s, r in rss))
        assert alive, proc.stdout.read() if proc.stdout else ""
        assert sent >= 100_000
        if drops is not None:
            assert drops == 0, "the mock's sockets overflowed: packets were not all processed"
        assert missing_pongs == 0, "a valid PING after garbage went unanswered"
        # RSS: the first tenth is warm-up (interned strings, pymavlink's caches, the allocator's
        # arenas). Beyond it the mock holds no per-packet state, so growth over the remaining
        # ~108,000 packets must stay under 2 MiB: a leak of 20 bytes a packet (less than one
        # Python object) would exceed it. Measured: flat to within ~0.3 MiB.
        growth = rss[-1][1] - rss[1][1]
        assert growth < 2.0, f"RSS grew {growth:.1f} MiB from {rss[1]} to {rss[-1]}"
        assert not seen_armed, f"garbage armed vehicle(s) {set(seen_armed)}"
        assert not non_finite, non_finite[:5]
        assert not moved, f"a vehicle moved on the ground under garbage: {moved[:3]}"
        assert not faults, faults
        assert min(hb) >= int(elapsed) - 1, "telemetry stalled during the fuzz"

        # every vehicle answers on both links, to its first partner (the fuzzer: PX4 keeps the
        # first sender's address for good, sitl_mock.link.Link.peer)
        eps = fuzzers[:n]
        for i in range(n):
            for e in (eps[i], fuzzers[n + i]):
                assert e.ping(7000 + i), f"vehicle {i} does not answer PING on {e.dest}"
                assert e.command(CMD_REQUEST_MESSAGE, ID_AUTOPILOT_VERSION) == 0
                assert e.wait(lambda m: m.get_type() == "AUTOPILOT_VERSION", 1.0) is not None
        # parameters: whatever garbage arrived, every value is finite and within its range;
        # PARAM_SETs with real names and absurd finite values are clamped, so reset them
        changed = 0
        for e in eps:
            got = params_of(e, others=[x for x in eps if x is not e])
            assert set(got) == set(PARAM_NAMES)
            for pd in PARAMS:
                v = got[pd.name]
                assert math.isfinite(v), (pd.name, v)
                assert (pd.minimum is None or v >= pd.minimum - 1e-3) and (
                    pd.maximum is None or v <= pd.maximum + 1e-3), (pd.name, v)
                if not math.isclose(v, pd.default, rel_tol=1e-6, abs_tol=1e-6):
                    changed += 1
                    assert set_param(e, pd.name, pd.default) is not None
        print(f"fuzz: {changed} parameter values clamped by the fuzz, reset to defaults")

        # fly: arm, take off, OFFBOARD; under a barrage of NaN/inf/absurd setpoints, hover then
        # fly north at 1 m/s, both unperturbed
        for e in eps:
            e.record |= {"LOCAL_POSITION_NED", "HEARTBEAT", "STATUSTEXT"}
        bad = bad_setpoint_pool(300)  # before OFFBOARD: drawing them takes a while
        packed = [[e.pack(setpoint_msg(e.target, *f)) for f in bad] for e in eps]
        take_off(eps)
        enter_offboard(eps)
        count = [0]

        def barrage(now: float) -> None:
            for e, pk in zip(eps, packed, strict=True):
                e.send_raw(pk[count[0] % len(pk)])
            count[0] += 1

        run_until(eps, lambda: False, 0.8, Every(0.05, lambda: [e.setpoint_vel(0) for e in eps]))
        start = [ned(e) for e in eps]
        run_until(eps, lambda: False, 2.0, ticks(
            Every(0.05, lambda: [e.setpoint_vel(0) for e in eps]), barrage))
        for e, s in zip(eps, start, strict=True):
            d = ned(e) - s
            assert np.linalg.norm(d[:3]) < 0.25, f"moved under NaN setpoints: {d}; " + story(e)
            assert heartbeat(e).custom_mode == MODE_OFFBOARD
        start = [ned(e) for e in eps]
        t_fly = time.monotonic()
        run_until(eps, lambda: False, 3.0, ticks(
            Every(0.05, lambda: [e.setpoint_vel(1.0) for e in eps]), barrage))
        dt = time.monotonic() - t_fly
        for e, s in zip(eps, start, strict=True):
            d = ned(e) - s
            hist = [m for t, m in e.history["LOCAL_POSITION_NED"] if t >= t_fly]
            assert all(all(math.isfinite(x) for x in (m.x, m.y, m.z, m.vx, m.vy, m.vz))
                       for m in hist)
            assert 1.5 < d[0] < 3.3, f"flew {d[0]:.2f} m north in {dt:.1f} s at 1 m/s"
            assert abs(d[1]) < 0.25 and abs(d[2]) < 0.25, f"drifted {d[:3]}"
            assert 0.6 < ned(e)[3] < 1.1, f"vx {ned(e)[3]:.2f} after {dt:.1f} s at 1 m/s"
            assert heartbeat(e).custom_mode == MODE_OFFBOARD
        legs = [round(float(ned(e)[0] - s[0]), 2) for e, s in zip(eps, start, strict=True)]
        print(f"fuzz: after it, 3 vehicles flew OFFBOARD under {count[0] * n} bad setpoints; "
              f"north legs {legs} m")
        assert not [m.text for e in eps for _, m in e.history["STATUSTEXT"]
                    if m.text.startswith("mock fault")]
        assert proc.poll() is None
        for e in eps + fuzzers:
            e.close()


# ---- 2. isolation -------------------------------------------------------------------------------
FLOOD = r"""
import socket, sys, time
import numpy as np
from pymavlink.dialects.v20 import development as mav
ports = [int(p) for p in sys.argv[1].split(",")]
duration, rate = float(sys.argv[2]), float(sys.argv[3])
rng = np.random.default_rng(5)
c = mav.MAVLink(None, 250, 1)
nan, inf = float("nan"), float("inf")
pool = [rng.integers(0, 256, int(rng.integers(0, 301)), dtype=np.uint8).tobytes()
        for _ in range(600)]
for k in range(200):  # a third of it asks for replies: parameter lists, messages, acks
    for m in (mav.MAVLink_param_request_list_message(1, 1),
              mav.MAVLink_param_request_list_message(1, 1),
              mav.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0),
              mav.MAVLink_set_position_target_local_ned_message(
                  0, 1, 1, 1, 0x0DC7, 0, 0, 0, nan, 1e30, inf, 0, 0, 0, 0, 0),
              mav.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0),
              mav.MAVLink_command_long_message(1, 1, int(rng.integers(0, 65536)), 0,
                                               *[nan] * 7),
              mav.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", nan, 9)):
        b = m.pack(c)
        c.seq = (c.seq + 1) % 256
        pool += [b, b[:len(b) // 2], b]
prl = mav.MAVLink_param_request_list_message(1, 1).pack(c)
pool += [prl * 60] * 200  # 60 frames in a datagram (720 bytes), each asking for 25 replies
dests = [("127.0.0.1", p) for p in ports]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
print("ready", flush=True)
n, t0 = 0, time.monotonic()
while (now := time.monotonic()) < t0 + duration:
    while n < (now - t0) * rate:
        s.sendto(pool[n % len(pool)], dests[n & 1])
        n += 1
    time.sleep(0.0005)
print(n, flush=True)
"""


def test_flooding_one_vehicle_does_not_disturb_another() -> None:
    flood_s, rate = 13.0, 40_000.0
    with running_mock(2) as (ports, proc):
        e1 = Endpoint(ports.onboard_port + 1, 2, bind_port=ports.onboard_target + 1)
        e1.record |= {"HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"}
        assert run_until([e1], lambda: armable(e1), 10)
        # vehicle 0's first partner (PX4 answers it alone, whoever floods it afterwards)
        e0 = Endpoint(ports.onboard_port, 1, bind_port=ports.onboard_target)
        assert e0.ping(1)
        e0.close()  # (its address is the partner: a new socket on its port is the same)
        v0 = [ports.onboard_port, ports.gcs_port]
        drops0 = udp_drops(v0)
        flood = subprocess.Popen([sys.executable, "-c", FLOOD, ",".join(map(str, v0)),
                                  str(flood_s), str(rate)], stdout=subprocess.PIPE, text=True)
        try:
            assert flood.stdout.readline().strip() == "ready"
            t0 = time.monotonic()
            mock_ps = psutil.Process(proc.pid)
            mock_ps.cpu_percent()
            run_until([e1], lambda: False, 1.0)  # the flood is on
            take_off([e1])
            t_up = time.monotonic() - t0 - 1.0
            enter_offboard([e1], vel=(1.0, 0.0, 0.0))
            start, t_fly = ned(e1), time.monotonic()
            run_until([e1], lambda: False, 3.0, Every(0.05, lambda: e1.setpoint_vel(1.0)))
            moved, dt = ned(e1) - start, time.monotonic() - t_fly
            run_until([e1], lambda: time.monotonic() - t0 > flood_s - 0.5, flood_s,
                      Every(0.05, lambda: e1.setpoint_vel(0.0)))
            t1 = time.monotonic()
            cpu = mock_ps.cpu_percent()
            sent = int(flood.communicate(timeout=10)[0].split()[-1])
        finally:
            if flood.poll() is None:
                flood.kill()
                flood.wait()
        drops = None if drops0 is None else udp_drops(v0) - drops0
        a, b = t0 + 0.5, t1

        def window(t: str) -> list[float]:
            return [ts for ts, _ in e1.history[t] if a <= ts <= b]

        hb, gpi = window("HEARTBEAT"), window("GLOBAL_POSITION_INT")
        span = b - a
        hb_gap = max(np.diff(hb))
        gpi_hz = (len(gpi) - 1) / (gpi[-1] - gpi[0])
        gpi_gap = max(np.diff(gpi))
        # the mock's own stamps: how it sent, without this process's scheduling on a busy host
        # (CI once saw one 578 ms gap at receipt, 50.0 Hz on average)
        sent_gaps = np.diff([m.time_boot_ms / 1e3 for ts, m in e1.history["GLOBAL_POSITION_INT"]
                             if a <= ts <= b])
        print(f"\nisolation: flood of {sent} datagrams to vehicle 0 in {flood_s:.0f} s "
              f"({sent / flood_s:.0f}/s, kernel dropped {drops}), mock CPU {cpu:.0f} %; "
              f"vehicle 1 over {span:.1f} s: {len(hb)} heartbeats (max gap {hb_gap:.2f} s), "
              f"GLOBAL_POSITION_INT {gpi_hz:.1f} Hz (max gap {gpi_gap * 1e3:.0f} ms at receipt; "
              f"as sent: p99 {np.percentile(sent_gaps, 99) * 1e3:.0f} ms, "
              f"max {sent_gaps.max() * 1e3:.0f} ms), "
              f"took off in {t_up:.1f} s, flew {moved[0]:.2f} m north in {dt:.1f} s at 1 m/s")
        assert proc.poll() is None
        assert sent > 0.8 * rate * flood_s
        # this process's own stalls on a busy host delay receipt: the longest is what
        # GLOBAL_POSITION_INT's receipt gap exceeds its longest send gap by (CI once received
        # heartbeats 2.23 s apart while that stall was 1.42 s: 1443 ms at receipt, 25 ms sent)
        stall = max(0.0, gpi_gap - float(sent_gaps.max()))
        assert abs(len(hb) - span) <= 1.5 and hb_gap < 1.5 + stall, (hb, stall)
        assert 45.0 < gpi_hz < 55.0
        # starved by the flood, every gap would grow; one stall of the host is not starvation
        assert np.percentile(sent_gaps, 99) < 0.06 and sent_gaps.max() < 1.0, sent_gaps
        assert t_up < 8.0, "the takeoff was slowed down"
        assert 1.5 < moved[0] < 3.3 and abs(moved[1]) < 0.3, moved
        # vehicle 0 itself survived it
        e0 = Endpoint(ports.onboard_port, 1, bind_port=ports.onboard_target)
        assert e0.ping(2) and e0.command(CMD_REQUEST_MESSAGE, ID_AUTOPILOT_VERSION) == 0
        e0.close()
        e1.close()


# ---- 3. MAVLink 2 signing -----------------------------------------------------------------------
KEY = hashlib.sha256(b"fleetgcs: the key of vehicle 0").digest()
WRONG_KEY = hashlib.sha256(b"not the key").digest()


def _no_ack(e: Endpoint, cmd: int, *params: float, timeout: float = 0.8, v1: bool = False,
            others=()) -> bool:
    p = [*params, *[0.0] * (7 - len(params))]
    e.send(mav.MAVLink_command_long_message(e.target, 1, cmd, 0, *p), v1=v1)
    return e.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout,
                  others) is None


def test_signing_refuses_unsigned_and_forged_and_signs_telemetry() -> None:
    with running_mock(2, "--signing-key", f"0:{KEY.hex()}") as (ports, proc):
        # the owner: signs with the key, listens where the vehicle sends, verifies telemetry
        owner = Endpoint(ports.onboard_port, 1, bind_port=ports.onboard_target, key=KEY)
        owner.record.add("HEARTBEAT")
        assert run_until([owner], lambda: armable(owner), 10), "no verified telemetry"
        assert all(m.get_signed() and m.get_link_id() == 0 for _, m in owner.history["HEARTBEAT"])
        plain = Endpoint(ports.onboard_port, 1)  # no key
        forger = Endpoint(ports.onboard_port, 1, key=WRONG_KEY)
        others = [owner]

        assert owner.command(CMD_SET_MESSAGE_INTERVAL, 0, 100_000) == 0  # HEARTBEAT 10 Hz

        def armed() -> bool:  # from a heartbeat sent after what came before
            n = owner.counts["HEARTBEAT"] + 1
            assert run_until([owner], lambda: owner.counts["HEARTBEAT"] > n, 1.0)
            return bool(heartbeat(owner).base_mode & ARMED_FLAG)

        n_hb = owner.counts["HEARTBEAT"]
        assert _no_ack(plain, CMD_ARM, 1.0, others=others), "unsigned ARM acknowledged"
        assert _no_ack(plain, CMD_ARM, 1.0, v1=True, others=others), "MAVLink 1 ARM acked"
        assert not plain.ping(1, timeout=0.5)
        assert _no_ack(forger, CMD_ARM, 1.0, others=others), "ARM signed with a wrong key acked"
        assert not forger.ping(2, timeout=0.5)
        # unsigned frames of an unknown message id must not redirect the vehicle's telemetry
        plain.send_raw(frame_v2(4242, b"\x01\x02", GCS_SYS, GCS_COMP, 0, 0))
        run_until([owner, plain], lambda: False, 1.2)
        assert not armed()
        assert owner.counts["HEARTBEAT"] > n_hb, "telemetry went elsewhere"
        assert plain.datagrams == 0 and forger.datagrams == 0, "telemetry went to a stranger"
        # a forged frame claiming the owner's stream with a far-future timestamp must not lock
        # the owner out (pymavlink records the timestamp before it checks the signature)
        bad = make_codec(GCS_SYS, GCS_COMP, WRONG_KEY, link_id=0)
        bad.signing.timestamp = 2**48 - 16
        forger.send_raw(mav.MAVLink_ping_message(0, 0, 0, 0).pack(bad))
        assert owner.command(CMD_ARM, 1.0) == 0, "a correctly signed ARM was refused"
        arm_frame = owner.last_sent
        assert armed()
        assert owner.command(CMD_ARM, 0.0) == 0
        assert not armed()
        owner.send_raw(arm_frame)  # a replay of a signed frame: refused
        forger.send_raw(arm_frame)
        assert owner.wait(lambda m: m.get_type() == "COMMAND_ACK", 0.8) is None
        assert not armed(), "a replayed ARM armed the vehicle"
        # the GCS link is signed too, with its own link id
        gcs = Endpoint(ports.gcs_port, 1, key=KEY, link_id=1)
        assert gcs.ping(3)
        assert run_until([gcs], lambda: "HEARTBEAT" in gcs.last, 2.0)
        assert gcs.last["HEARTBEAT"].get_signed() and gcs.last["HEARTBEAT"].get_link_id() == 1
        assert not Endpoint(ports.gcs_port, 1).ping(4, timeout=0.5)
        # forged frames from many made-up streams: nothing is remembered of them
        rng = np.random.default_rng(3)
        rss0 = rss_mb(proc)
        for k in range(40_000):
            link, sysid, comp = (int(x) for x in rng.integers(0, 256, 3))
            bad.srcSystem, bad.srcComponent, bad.signing.link_id = sysid, comp, link
            bad.signing.timestamp = signing_now() + int(rng.integers(0, 10**6))
            forger.send_raw(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(bad))
            if k % 100 == 99:
                assert owner.ping(10 + k, timeout=2.0)
        growth = rss_mb(proc) - rss0
        print(f"\nsigning: 40000 forged frames from distinct streams: RSS {rss0:.1f} MiB, "
              f"+{growth:.2f} MiB")
        # a table entry per forged stream would cost ~130 bytes each, 5 MiB in all
        assert growth < 1.5
        assert owner.command(CMD_ARM, 1.0) == 0 and armed()
        # vehicle 1 has no key: plain MAVLink as usual, unsigned telemetry
        v1 = Endpoint(ports.onboard_port + 1, 2, bind_port=ports.onboard_target + 1)
        v1.record.add("HEARTBEAT")
        assert run_until([v1], lambda: armable(v1), 5)
        assert v1.command(CMD_ARM, 1.0) == 0
        assert v1.command(CMD_ARM, 0.0) == 0
        assert all(not m.get_header().incompat_flags & 1 for _, m in v1.history["HEARTBEAT"])
        assert proc.poll() is None
        for e in (owner, plain, forger, gcs, v1):
            e.close()


def test_signed_telemetry_timestamps_follow_the_clock(monkeypatch) -> None:
    """A client that connects after the mock has run for a while (here, its clock says an hour)
    must accept the telemetry: a new stream is accepted only within a minute of its own clock,
    so the vehicle's signing timestamp must follow the wall clock, not count messages."""
    from mockfleet import free_port_block

    from sitl_mock.server import MockServer, Ports

    base = free_port_block(4)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", base + 1))
    rx.setblocking(False)
    server = MockServer(np.zeros((1, 3)), (47.397742, 8.545594, 488.0), boot_time_s=0.1,
                        ports=Ports(base, base + 1, base + 2, base + 3), signing_keys={0: KEY})
    real = time.time
    try:
        monkeypatch.setattr(time, "time", lambda: real() + 3600.0)
        server.run(0.3)
    finally:
        server.close()
    client = make_codec(GCS_SYS, GCS_COMP, KEY)  # its timestamp: now (an hour on)
    accepted = rejected = 0
    while True:
        try:
            data = rx.recv(65535)
        except BlockingIOError:
            break
        ok = parse_datagram(client, data)
        accepted += len(ok)
        rejected += not ok
    rx.close()
    assert accepted > 50 and rejected == 0, (accepted, rejected)


# ---- 4. NaN / inf / absurd setpoints ------------------------------------------------------------
def test_non_finite_setpoints_are_ignored_and_do_not_keep_offboard_alive() -> None:
    with running_mock(1) as (ports, proc):
        e = Endpoint(ports.onboard_port, 1, bind_port=ports.onboard_target)
        e.record |= {"LOCAL_POSITION_NED", "HEARTBEAT"}
        bad = [e.pack(setpoint_msg(tgt, *f)) for f in bad_setpoint_pool(300) for tgt in (0, 1)]
        k = [0]

        def barrage(now: float) -> None:  # several bad setpoints per loop, ~1 kHz in all
            for _ in range(5):
                e.send_raw(bad[k[0] % len(bad)])
                k[0] += 1

        take_off([e])
        loss_t = params_of(e)["COM_OF_LOSS_T"]
        assert e.command(CMD_SET_MESSAGE_INTERVAL, 0, 50_000) == 0  # HEARTBEAT at 20 Hz
        # only bad setpoints: OFFBOARD is not available
        run_until([e], lambda: False, 0.6, barrage)
        assert e.command(CMD_DO_SET_MODE, 1, 6) == 1  # MAV_RESULT_TEMPORARILY_REJECTED
        run_until([e], lambda: False, 0.2)
        assert heartbeat(e).custom_mode != MODE_OFFBOARD
        # valid setpoints at 20 Hz: north at 1 m/s
        enter_offboard([e], vel=(1.0, 0.0, 0.0))
        valid = Every(0.05, lambda: e.setpoint_vel(1.0))
        run_until([e], lambda: False, 2.0, valid)
        v_before = ned(e)[3:]
        t_b = time.monotonic()
        run_until([e], lambda: False, 2.5, ticks(valid, barrage))  # and bad ones, 50 for 1
        sent_bad = k[0]
        samples = np.array([[m.vx, m.vy, m.vz] for t, m in e.history["LOCAL_POSITION_NED"]
                            if t >= t_b])
        print(f"\nsetpoints: {sent_bad} bad setpoints among 50 valid; vx {v_before[0]:.2f} -> "
              f"{samples[:, 0].min():.2f}..{samples[:, 0].max():.2f} m/s")
        assert np.isfinite(samples).all()
        assert samples[:, 0].min() > v_before[0] - 0.1 and samples[:, 0].max() < 1.05
        assert np.abs(samples[:, 1:]).max() < 0.1
        assert heartbeat(e).custom_mode == MODE_OFFBOARD
        # now only bad setpoints: they count as none, offboard is lost after COM_OF_LOSS_T
        run_until([e], lambda: False, 0.3, ticks(valid, barrage))
        t_last = time.monotonic()
        e.setpoint_vel(1.0)
        assert run_until([e], lambda: heartbeat(e).custom_mode != MODE_OFFBOARD, loss_t + 2.0,
                         barrage)
        t_lost = time.monotonic() - t_last
        hb = heartbeat(e)
        print(f"setpoints: offboard lost {t_lost:.2f} s after the last valid setpoint "
              f"(COM_OF_LOSS_T {loss_t:.1f} s) under {k[0] - sent_bad} bad ones; "
              f"mode {hb.custom_mode:#x}")
        assert loss_t - 0.05 < t_lost < loss_t + 0.4
        assert hb.custom_mode == MODE_RTL and hb.system_status == MAV_STATE_CRITICAL
        assert proc.poll() is None
        e.close()


def test_message_interval_churn_does_not_multiply_streams() -> None:
    with running_mock(1) as (ports, proc):
        e = Endpoint(ports.onboard_port, 1, bind_port=ports.onboard_target)
        e.record.add("HEARTBEAT")
        assert run_until([e], lambda: "HEARTBEAT" in e.last, 5)
        rss0 = rss_mb(proc)
        for _ in range(300):  # stop HEARTBEAT, start it again at 1 Hz
            assert e.command(CMD_SET_MESSAGE_INTERVAL, 0, -1) == 0
            assert e.command(CMD_SET_MESSAGE_INTERVAL, 0, 1_000_000) == 0
        t0 = time.monotonic()
        run_until([e], lambda: False, 3.0)
        n = sum(1 for t, _ in e.history["HEARTBEAT"] if t >= t0)
        print(f"\ninterval churn: {n} heartbeats in 3 s after 300 stop/start cycles; RSS "
              f"{rss0:.1f} -> {rss_mb(proc):.1f} MiB")
        assert 2 <= n <= 4, f"{n} heartbeats in 3 s at 1 Hz"
        assert proc.poll() is None
        e.close()
