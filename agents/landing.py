"""Landing and stopping, for `AgentRuntime`: always happens, never onto another drone.

- `land` out of OFFBOARD first steps aside from any drone below (PX4 lands straight down), at
  the goto speed, for at most LAND_CLEAR_TIMEOUT_S (`_clear_below`); then NAV_LAND.
- In LANDING, NAV_LAND is asked again every LAND_RETRY_S until the vehicle reports AUTO.LAND (a
  lost datagram no longer leaves a vehicle hovering, or in RTL); LANDED only on touchdown
  (landed and disarmed).
- Stopping (`begin_exit`, `exit_done`) goes through the same path, or holds, per
  `runtime.on_exit`, while the loop keeps streaming and publishing.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from agents.intake import FleetCommand
from agents.wire import Lifecycle

log = logging.getLogger(__name__)
LAND_CLEAR_TIMEOUT_S = 15.0  # side-step before landing for at most this long, then land anyway
LANDED_ON_GROUND = 1
LAND_RETRY_S = 1.0  # NAV_LAND again this often until the vehicle reports AUTO.LAND
EXIT_TIMEOUT_S = 20.0  # stopping: landing (with its side-step) or hold, confirmed, at most


class Landing:
    """Mixed into `AgentRuntime` (it reads the runtime's link, bus, state and config)."""

    def _landing(self, tel, now_m: float) -> None:
        """One period in LANDING."""
        if self.clearing_until is not None:
            self._clear_below(tel, now_m)
        elif not tel.armed and tel.landed_state == LANDED_ON_GROUND:
            self._enter(Lifecycle.LANDED)
        elif tel.armed and tel.mode != "AUTO.LAND" and \
                now_m - self.land_asked_m >= LAND_RETRY_S:
            # a lost datagram, or a vehicle that went elsewhere: ask again
            if now_m - self.land_asked_m < 3 * LAND_RETRY_S:
                log.warning("agent %d: vehicle in %s, not landing: asking again",
                            self.agent_id, tel.mode or "?")
            self.land_asked_m = now_m
            self.link.land()

    def _land_now(self) -> None:
        self.clearing_until = None
        self.link.land()
        self.land_asked_m = time.monotonic()
        self.was_offboard = False
        self._enter(Lifecycle.LANDING)

    def _clear_below(self, tel, now_m: float) -> None:
        """Before landing out of a formation: PX4 lands straight down, so a drone above another
        (a stacked formation) would land on it. While any other drone, flying or landed, is
        lower and within `land_clearance_m` (bodies 0.3 m apart) horizontally, move away from
        it (horizontally, at the goto speed, in OFFBOARD) and land once clear; land anyway
        after LAND_CLEAR_TIMEOUT_S or if the vehicle leaves OFFBOARD."""
        pos = tel.pos_enu_m
        if tel.mode != "OFFBOARD" or not np.all(np.isfinite(pos)):
            self._land_now()
            return
        r = self.land_clearance_m
        push = np.zeros(2)
        for aid, (b, _) in self.bus.latest().items():
            if aid == self.agent_id:  # a silent drone below is still there: no time-out
                continue
            d = pos[:2] - b.pos_enu_m[:2]
            dist = float(np.hypot(*d))
            if b.pos_enu_m[2] < pos[2] and dist < r:
                if dist < 1e-3:  # right above: a direction of its own, by id, clear of
                    d, dist = self._aside_direction(pos), 1.0  # the obstacles
                push += d / dist * (r - dist)
        if push.any():
            push = self._keep_off_obstacles(pos, push)
        if not push.any():
            log.info("agent %d: clear of the drones below: landing", self.agent_id)
            self._land_now()
            return
        if time.monotonic() > self.clearing_until:
            log.warning("agent %d: could not clear the drones below in %g s: landing anyway",
                        self.agent_id, LAND_CLEAR_TIMEOUT_S)
            self._land_now()
            return
        step = push / np.hypot(*push) * max(float(np.hypot(*push)), 0.3)  # ≥ 0.3 m per second
        u = np.array([*step, 0.0])
        lim = self.cfg.runtime.goto_speed_m_s
        speed = float(np.linalg.norm(u))
        self._stream(u * (lim / speed) if speed > lim else u, tel, now_m)

    def _aside_direction(self, pos: np.ndarray) -> np.ndarray:
        """Right above another drone: the direction to step aside in, its own by id (the
        golden angle, so that stacked drones part), turned in eighths of a turn to the first
        whose side-step ends clear of every obstacle's security distance (or, if none does,
        the one that ends furthest from them)."""
        base = 2.399963 * self.agent_id
        best, best_clear = None, -math.inf
        step = self.land_clearance_m
        for k in range(8):
            ang = base + k * math.pi / 4.0
            d = np.array([math.cos(ang), math.sin(ang)])
            if not self.obstacles.k:
                return d
            end = np.array([pos[0] + step * d[0], pos[1] + step * d[1], pos[2]])
            clear = float(self.obstacles.query(end[None])[0].min())
            if clear >= self.cfg.control.security_distance_m:
                return d
            if clear > best_clear:
                best, best_clear = d, clear
        return best

    def _keep_off_obstacles(self, pos: np.ndarray, push: np.ndarray) -> np.ndarray:
        """The side-step with its part into any obstacle nearer than its security distance
        (plus the step's own clearance) taken out: a drone stepping aside never steps into a
        column."""
        if not self.obstacles.k:
            return push
        signed, normal = self.obstacles.query(pos[None])
        reach = self.cfg.control.security_distance_m + self.land_clearance_m
        for s_k, n_k in zip(signed[0].tolist(), normal[0], strict=True):
            n_xy = n_k[:2]
            nn = float(np.hypot(*n_xy))
            if s_k >= reach or nn < 1e-9:
                continue
            n_xy = n_xy / nn
            into = float(push @ n_xy)
            if into < 0.0:  # towards the obstacle: drop that part
                size = float(np.hypot(*push))
                push = push - into * n_xy
                if float(np.hypot(*push)) < 1e-3 * max(size, 1e-9):  # straight at it: along
                    side = 1.0 if self.agent_id % 2 else -1.0  # it instead, a side by id
                    push = side * size * np.array([-n_xy[1], n_xy[0]])
        return push

    def begin_exit(self) -> None:
        """Stopping (SIGTERM/SIGINT, the launcher gone): leave the vehicle in
        `runtime.on_exit` through the normal paths — land with the side-step from drones
        below, or hold — while the loop keeps running (`exit_done` says when it may stop)."""
        tel = self.link.telemetry
        action = self.cfg.runtime.on_exit
        if self.state is Lifecycle.LANDING:
            action = "land"
        self.exiting, self.exit_since_m = action, time.monotonic()
        if not tel.connected or not tel.armed:
            return
        log.info("agent %d: stopping; leaving the vehicle in %s", self.agent_id, action)
        if action == "land":
            if self.state is not Lifecycle.LANDING:
                self._on_command(FleetCommand(cmd="land", id=f"exit-{self.agent_id}"),
                                 time.time())
        elif self.state is not Lifecycle.HOLD:
            self.link.hold()
            self.was_offboard = False
            self._enter(Lifecycle.HOLD)

    def exit_done(self) -> bool:
        """The vehicle is safe to leave: on the ground or disarmed, landing (AUTO.LAND), or
        holding (out of OFFBOARD) — or EXIT_TIMEOUT_S has passed (then asked once more)."""
        tel = self.link.telemetry
        if not tel.connected or not tel.armed or self.state is Lifecycle.LANDED:
            return True
        if self.exiting == "land":
            done = self.state is Lifecycle.LANDING and self.clearing_until is None and \
                tel.mode == "AUTO.LAND"
        else:
            done = tel.mode not in ("OFFBOARD", "")
            if not done and time.monotonic() - self.land_asked_m >= LAND_RETRY_S:
                self.land_asked_m = time.monotonic()
                self.link.hold()
        if not done and time.monotonic() - self.exit_since_m > EXIT_TIMEOUT_S:
            log.error("agent %d: vehicle not confirmed safe (%s) %g s after stopping; "
                      "asking once more", self.agent_id, tel.mode, EXIT_TIMEOUT_S)
            (self.link.land if self.exiting == "land" else self.link.hold)()
            return True
        return done
