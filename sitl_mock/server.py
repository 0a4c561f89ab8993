"""Many PX4-like vehicles in one process: UDP sockets, MAVLink in and out, one loop.

Per vehicle (instance i, system id i + 1, component 1) two links, as PX4 SITL opens them: the
offboard/API link binds `onboard_port + i` and sends to `onboard_target + i` (instances from 10
on to `onboard_target + 9`), the GCS link binds `gcs_port + i` and sends to `gcs_target`. Once a
client has sent something, a link answers it where it came from (as PX4 does), so a GCS on
another port or host works too.

One thread: a selector for the sockets, a heap for the telemetry streams, a fixed-rate physics
tick vectorised over every vehicle (sitl_mock.dynamics). A malformed datagram is counted and
dropped; it never raises out of the loop, and never touches another vehicle. Each datagram is
parsed on its own (a frame cut at its end is not glued to the next one). Input is read in turns
of a few datagrams per socket and in slices of time, so that a client flooding one vehicle
neither starves the other sockets nor holds back the physics tick and the telemetry.
"""

from __future__ import annotations

import heapq
import logging
import math
import selectors
import socket
import time
from dataclasses import dataclass, replace

import numpy as np
from pymavlink.dialects.v20 import development as mav

from agents import kernelstamp
from sitl_mock import streams
from sitl_mock.autopilot import (
    Autopilot,
)
from sitl_mock.dynamics import make_dynamics
from sitl_mock.handlers import MessageHandling
from sitl_mock.link import Codec, Link, signing_clock
from sitl_mock.noise import EstimateNoise
from sitl_mock.px4 import PARAMS, Mode
from sitl_mock.receiving import Receiving

log = logging.getLogger(__name__)

RX_SLICE_S = 0.002  # input holds the physics tick and due telemetry back this long at most
# due telemetry holds input back this long at most: an overloaded mock (a big fleet's PX4 default
# streams at boot) then sends late, and still answers a command within milliseconds
TX_SLICE_S = 0.005
PARAMS_PER_STEP = 5  # PARAM_REQUEST_LIST is answered over a few wake-ups, as PX4 queues it
MAX_CATCH_UP_TICKS = 5
READ_BEFORE_LOSS_TURNS = 8  # of RX_BATCH datagrams per socket (`_read_before_loss`)
_HOVER = np.zeros(3)


@dataclass
class Ports:
    onboard_port: int = 14580
    onboard_target: int = 14540
    gcs_port: int = 18570
    gcs_target: int = 14550
    bind_host: str = "127.0.0.1"
    target_host: str = "127.0.0.1"
    # PX4 SITL's convention: instances from 9 on send their onboard link to target + 9;
    # None: every vehicle to its own port (`gcs launch` on the mock, for fleets over 10)
    target_cap: int | None = 9

    def onboard(self, i: int) -> tuple[int, int]:
        k = i if self.target_cap is None else min(i, self.target_cap)
        return self.onboard_port + i, self.onboard_target + k

    def gcs(self, i: int) -> tuple[int, int]:
        return self.gcs_port + i, self.gcs_target


@dataclass
class MockVehicle:
    ap: Autopilot
    links: list[Link]
    index: int  # row in the physics arrays
    battery_frac: float = 1.0


class MockServer(MessageHandling, Receiving):
    """Hosts `len(spawns)` vehicles; call `run()` (blocking) or `step()` from your own loop."""

    def __init__(self, spawns_enu_m: np.ndarray, datum: tuple[float, float, float], *,
                 first_instance: int = 0, ports: Ports | None = None, dynamics: str = "px4",
                 boot_time_s: float = 4.0, physics_hz: float = 100.0,
                 signing_keys: dict[int, bytes] | None = None, params: dict | None = None,
                 noise_seed: int | None = None, airframe: dict[str, float] | None = None):
        self.datum = datum
        self.ports = ports or Ports()
        self.noise: EstimateNoise | None = None  # set below: PX4 SIH-like estimate errors
        self.physics_dt = 1.0 / physics_hz
        # the exact solution of PX4's horizontal loop per tick (RK4 in one step where the tilt
        # limit acts; the simulator's 2 ms RK4 sub-steps would cost 5x the CPU for an accuracy
        # far below the fitted model's own error)
        # `airframe`: the model's own parameters other than its defaults (another vehicle's
        # response: a heavier frame's lag, more drag), e.g. {"tau_accel_s": 0.4}
        self.model = make_dynamics(dynamics, **({"max_substep_s": 1.0 / physics_hz,
                                                 "horizontal": "exact"}
                                               if dynamics == "px4" else {}), **(airframe or {}))
        spawns = np.array(spawns_enu_m, dtype=float).reshape(-1, 3)
        spawns[:, 2] = 0.0  # vehicles start on the ground
        self.state = self.model.init(spawns)
        self.selector = selectors.DefaultSelector()
        self.vehicles: list[MockVehicle] = []
        self.t0 = time.monotonic()
        # (due, tie-break, (row, link, stream), generation): a stream's entry counts only while
        # its generation is the stream's own (`_unschedule`)
        self._heap: list[tuple[float, int, tuple[int, int, str], int]] = []
        self._stream_gen: dict[tuple[int, int, str], int] = {}
        self._void = 0  # entries voided since the heap was last cleared of them
        self._seq = 0
        for row, spawn in enumerate(spawns):
            inst = first_instance + row
            ap = Autopilot(instance=inst, home_enu_m=spawn.copy(), boot_time_s=boot_time_s)
            ap._alt0_amsl = datum[2]
            ap.home_ground_z = float(spawn[2])
            if params:
                ap.params.update(params)
            links = []
            for name, (bind, target), rates in (
                ("onboard", self.ports.onboard(inst), streams.ONBOARD_RATES_HZ),
                ("gcs", self.ports.gcs(inst), streams.GCS_RATES_HZ),
            ):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setblocking(False)
                sock.bind((self.ports.bind_host, bind))
                kernelstamp.enable(sock)  # when each datagram came (`Receiving._receive`)
                m = Codec(None, srcSystem=ap.system_id, srcComponent=1)
                m.robust_parsing = True
                key = (signing_keys or {}).get(inst)
                if key is not None:
                    m.signing.secret_key = key
                    m.signing.link_id = 0 if name == "onboard" else 1
                    m.signing.sign_outgoing = True
                    m.signing.timestamp = signing_clock()
                link = Link(name, sock, (self.ports.target_host, target), dict(rates), m)
                links.append(link)
                self.selector.register(sock, selectors.EVENT_READ, (row, len(links) - 1))
            self.vehicles.append(MockVehicle(ap, links, row))
        for row, v in enumerate(self.vehicles):
            for li, link in enumerate(v.links):
                for name, hz in link.rates_hz.items():
                    if hz > 0:
                        self._schedule(0.0, row, li, name)
        self._next_tick = 0.0
        self._tx_behind = False  # telemetry was due when the last wake-up's slice ran out
        self._last_vel = np.zeros_like(spawns)
        self._acc = np.zeros_like(spawns)
        self._ground = np.array([v.ap.home_ground_z for v in self.vehicles])
        self._views: list[streams.VehicleView | None] = [None] * len(self.vehicles)
        if noise_seed is not None:
            self.noise = EstimateNoise(len(self.vehicles), seed=noise_seed)
        self._param_lists: dict[tuple[int, int], int] = {}  # (row, link) -> next index to send
        self._rr = (-1, -1)  # the last socket read (row, link): the next wake-up goes on after it
        self.faults = 0  # exceptions caught in the loop (logged), per vehicle never fatal
        self._faulted: set[tuple[int, str]] = set()
        self.physics_lag_events = 0

    # ---- time and scheduling ----------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic() - self.t0

    def _schedule(self, when: float, row: int, li: int, name: str) -> None:
        self._seq += 1
        key = (row, li, name)
        heapq.heappush(self._heap, (when, self._seq, key, self._stream_gen.get(key, 0)))

    def _unschedule(self, row: int, li: int, name: str) -> None:
        """The stream's entry in the heap is void (dropped when it comes up: a search of the
        heap per SET_MESSAGE_INTERVAL cost a 40-vehicle fleet's connect a second). Once half
        the heap is void the live entries are kept and the rest dropped at once: an entry
        due in 1e24 s (a huge interval asked for) never comes up by itself."""
        key = (row, li, name)
        self._stream_gen[key] = self._stream_gen.get(key, 0) + 1
        self._void += 1
        if self._void > max(64, len(self._heap) // 2):
            gen = self._stream_gen
            self._heap = [e for e in self._heap if e[3] == gen.get(e[2], 0)]
            heapq.heapify(self._heap)
            self._void = 0

    def close(self) -> None:
        for v in self.vehicles:
            for link in v.links:
                self.selector.unregister(link.sock)
                link.sock.close()
        self.selector.close()

    def run(self, duration_s: float | None = None, stop=None) -> None:
        """Serve until `duration_s` has passed or `stop()` returns True."""
        end = None if duration_s is None else self.now() + duration_s
        while (end is None or self.now() < end) and not (stop and stop()):
            self.step()

    def step(self, max_wait_s: float = 0.01) -> None:
        """One wake-up: what came is read and answered at once (a COMMAND_ACK leaves as PX4's
        does, within milliseconds), the physics ticks when due, and the telemetry due is sent
        on the tick: the streams of every link fall due at their own times, and waking for
        each would cost several hundred wake-ups a second; on the tick they are one. At most
        TX_SLICE_S of telemetry goes per wake-up; the rest after the next read."""
        wait = 0.0 if self._tx_behind else max(0.0, min(self._next_tick - self.now(),
                                                         max_wait_s))
        ready = sorted(key.data for key, _ in self.selector.select(wait))
        if ready:
            self._receive_ready(ready, self.now() + RX_SLICE_S)
        now = self.now()
        ticks = 0
        while now >= self._next_tick and ticks < MAX_CATCH_UP_TICKS:
            # simulated time keeps up with the wall clock: several ticks after a stall
            self._tick(self._next_tick)
            self._next_tick += self.physics_dt
            ticks += 1
        if now - self._next_tick > MAX_CATCH_UP_TICKS * self.physics_dt:
            self.physics_lag_events += 1  # hopelessly behind (an overloaded host): resync
            self._next_tick = now + self.physics_dt
        self._tx_behind = False
        sent, tx_start = 0, self.now()
        while self._heap and self._heap[0][0] <= now:
            sent += 1
            if sent % 16 == 0 and self.now() - tx_start > TX_SLICE_S:
                self._tx_behind = True  # the rest on the next wake-up, after the input
                break
            when, _, key, gen = heapq.heappop(self._heap)
            row, li, name = key
            link = self.vehicles[row].links[li]
            hz = link.rates_hz.get(name, 0.0)
            if hz <= 0 or gen != self._stream_gen.get(key, 0):
                continue  # stopped or restarted by SET_MESSAGE_INTERVAL
            self._send_stream(row, link, name, now)
            # keep the rate exact on average; after a stall, restart from now (no burst)
            nxt = when + 1.0 / hz
            self._schedule(nxt if nxt > now - 0.1 else now + 1.0 / hz, row, li, name)
        if self._param_lists:
            self._send_param_lists()

    def _fault(self, v: MockVehicle, where: str) -> None:
        """An exception in the loop: logged (first per vehicle and place), counted, survived."""
        self.faults += 1
        if (v.index, where) not in self._faulted:
            self._faulted.add((v.index, where))
            log.exception("vehicle %d: %s failed (further failures counted only)",
                          v.ap.instance, where)
            text = f"mock fault: {where}".encode()[:50]  # so that clients (tests) see it
            for link in v.links:
                if link.heard_heartbeat:
                    link.send(mav.MAVLink_statustext_message(2, text, 0, 0))

    # ---- physics ----------------------------------------------------------------------------
    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """What the vehicles believe (and report): the truth, plus the estimate errors."""
        pos, vel = self.state.pos_enu_m, self.state.vel_enu_m_s
        if self.noise is None:
            return pos, vel
        return pos + self.noise.pos_err, vel + self.noise.vel_err

    def _tick(self, now: float) -> None:
        pos, vel = self.state.pos_enu_m, self.state.vel_enu_m_s
        est_pos, est_vel = self.estimate()
        dt = self.physics_dt
        cmds = []
        for v in self.vehicles:
            i = v.index
            try:
                ap = v.ap
                if ap.mode is Mode.OFFBOARD and ap.armed and (  # (disarmed: never failed over)
                        ap.setpoint is None or
                        now - ap.setpoint.t_s > ap.params["COM_OF_LOSS_T"]):
                    self._read_before_loss(v)  # (the newest is late: the one in force too)
                v.ap.tick(pos[i], vel[i], now)  # ground contact and landing: the truth
                ui = v.ap.velocity_command(est_pos[i], est_vel[i], now, dt)
                if self.noise is not None and v.ap.armed:
                    ui = ui - self.noise.vel_err[i]  # PX4 tracks u in its estimate
            except Exception:  # one vehicle's fault never stops the others
                self._fault(v, "autopilot")
                ui = _HOVER
            cmds.append(ui)
            v.battery_frac = max(0.0, v.battery_frac - dt * (1.5e-4 if v.ap.armed else 1e-6))
            if v.ap.texts:
                self._flush_texts(v)
        u = np.array(cmds, dtype=float).reshape(-1, 3)
        if not math.isfinite(u.sum()):  # a non-finite command is never flown: hover
            for i in np.flatnonzero(~np.isfinite(u).all(axis=1)):
                self._fault(self.vehicles[i], "non-finite velocity command")
                u[i] = 0.0
        st = self.model.step(self.state, u, dt)
        p, vv = st.pos_enu_m, st.vel_enu_m_s
        below = p[:, 2] < self._ground
        if below.any():
            p = p.copy()
            vv = vv.copy()
            p[below, 2] = self._ground[below]
            vv[below, 2] = np.maximum(vv[below, 2], 0.0)
            p.flags.writeable = False
            vv.flags.writeable = False
            st = replace(st, pos_enu_m=p, vel_enu_m_s=vv)
        # the acceleration the attitude streams tilt by, low-passed
        self._acc = 0.8 * self._acc + 0.2 * ((vv - self._last_vel) / dt)
        self._last_vel = vv
        self.state = st
        if self.noise is not None:
            self.noise.step(dt)
        self._views = [None] * len(self.vehicles)

    def _read_before_loss(self, v: MockVehicle) -> None:
        """A vehicle in OFFBOARD whose newest setpoint is older than COM_OF_LOSS_T: its
        sockets are read first. A mock behind on its reading (its machine loaded) would
        otherwise fail over a vehicle whose setpoints came in time and wait unread; PX4, on its
        own processor, read them as they came. What is read is judged by when it came (the
        kernel's stamps), so a stream that really stopped is still lost on time. (`_tick`
        calls it where the newest setpoint is that old: the one in force is no newer.)"""
        for li in range(len(v.links)):
            for _ in range(READ_BEFORE_LOSS_TURNS):  # bounded: a flood never holds the tick
                if not self._receive(v.index, li):
                    break

    def _flush_texts(self, v: MockVehicle) -> None:
        while v.ap.texts:
            sev, text = v.ap.texts.pop(0)
            for link in v.links:
                if link.heard_heartbeat:
                    link.send(mav.MAVLink_statustext_message(sev, text.encode()[:50], 0, 0))

    def view(self, row: int) -> streams.VehicleView:
        """What the builders read of vehicle `row`; built once per physics tick."""
        cached = self._views[row]
        if cached is not None:
            return cached
        self._views[row] = made = self._make_view(row)
        return made

    def _make_view(self, row: int) -> streams.VehicleView:
        v = self.vehicles[row]
        est_pos, est_vel = self.estimate()
        ap = v.ap
        target = None
        if ap.mode is Mode.AUTO_TAKEOFF:
            target = np.array([*ap.hold_enu_m[:2], ap.home_ground_z + ap.takeoff_alt_m])
        elif ap.hold_enu_m is not None and ap.mode is not Mode.OFFBOARD:
            target = ap.hold_enu_m
        return streams.VehicleView(
            system_id=ap.system_id, mode=ap.mode, armed=ap.armed,
            system_status=ap.system_status(), landed_state=ap.landed_state,
            armable=ap.armable(self.now()), boot_s=self.now(),
            pos_enu_m=est_pos[row], vel_enu_m_s=est_vel[row],
            acc_enu_m_s2=self._acc[row], yaw_enu_rad=ap.yaw_enu_rad, home_enu_m=ap.home_enu_m,
            datum=self.datum, battery_frac=v.battery_frac, target_enu_m=target,
            intended_mode=ap.intended_mode)

    def _send_stream(self, row: int, link: Link, name: str, now: float) -> None:
        fast = streams.FAST_BUILDERS.get(name)
        if fast is not None:
            try:
                fields = fast[1](self.view(row))
            except Exception:
                self._fault(self.vehicles[row], f"{name} builder")
                link.stats.tx_errors += 1
                return
            link.send_fields(fast[0], fields)
            return
        builder = streams.BUILDERS.get(name)
        if builder is None:
            return
        try:
            msg = builder(self.view(row))
        except Exception:
            self._fault(self.vehicles[row], f"{name} builder")
            link.stats.tx_errors += 1
            return
        if msg is not None:
            link.send(msg)

    def _send_param_lists(self) -> None:
        for (row, li), i in list(self._param_lists.items()):
            v = self.vehicles[row]
            end = min(i + PARAMS_PER_STEP, len(PARAMS))
            for k in range(i, end):
                try:
                    v.links[li].send(self._param_value(v, k))
                except Exception:
                    self._fault(v, f"PARAM_VALUE {PARAMS[k].name}")
            if end < len(PARAMS):
                self._param_lists[row, li] = end
            else:
                del self._param_lists[row, li]
