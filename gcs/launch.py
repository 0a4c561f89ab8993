"""`gcs launch`: a whole fleet from one fleet file, supervised, landed and stopped on exit.

Starts what the file asks for — one `sitl-mock` process for `vehicles.backend: mock`, nothing
for `px4_sitl`/`mavlink` (the vehicles are already out there) — and one `fleet-agent` per
drone, each in its own process group, logging to DIR/logs/. Then flies the mission: wait for
every agent to be healthy (naming any that is not), take off, go to the start positions, start
the formation at a common t0 a little in the future, hold `runtime.hold_s` after convergence,
land, stop everything (SIGTERM, then SIGKILL after a timeout). Ctrl-C at any moment holds and
lands the fleet first.

The run's metrics (DIR/metrics.json, the same keys as `gcs sim`, times from t0) are computed
by `gcs.metrics` from the vehicles' telemetry as the agents relay it in their beacons, and the
flight they judge is kept as DIR/trajectory.npz (`gcs.trajectory`, for `gcs report DIR`); every
vehicle's MAVLink stream on the GCS link is kept as DIR/tlogs/vehicle-<sysid>.tlog.

With `remote_agents` the agents and their vehicles already run elsewhere (companion computers,
other agent hosts: docs/deploy.md): the launch starts neither, listens for them at the
config's `bus.listen` in the config's `bus.namespace`, and flies the same mission over the bus.
"""

from __future__ import annotations

import json
import logging
import math
import secrets
import signal
import sys
import time
from pathlib import Path

import numpy as np
import yaml
import zenoh

from agents.assemble import mission_plan, obstacle_shapes
from agents.bus.tls import access_control, init_tls, member_name
from agents.config import ConfigError, load
from agents.keys import KeyFileError
from agents.tracking_start import START_LEAD_S
from agents.wire import Lifecycle
from gcs import state
from gcs.flight import flight_metrics, live_trajectory, missed_deadlines, with_mission_offsets
from gcs.ground import DEFAULT_PORT, Ground, ground_tls, session
from gcs.journal import CommandJournal
from gcs.keyscmd import beacon_verifier, operator_signer, vehicle_keys
from gcs.metrics import loop_figures, mission_steps, without_lost
from gcs.mission_watch import (
    MISSION_SETTLE_MAX_S,
    Losses,
    MissionAgreement,
    Reserves,
    SlotReassignment,
    acked,
    mission_phase,
)
from gcs.portclaim import PortClaims
from gcs.procs import DISPLAY_NICE, Fleet, die_with_parent  # noqa: F401  (die_with_parent: re-exported)
from gcs.report import FLOWN
from gcs.starts import random_start_config
from gcs.supervise import (
    LAND_WAIT_S,
    MissionFailed,
    OperatorHold,
    OperatorStop,
    Watch,
    check_alive,
    check_faults,
    check_heard,
    check_operator,
    current_error,
    formation_wait_s,
    hold_until_told,
    land_all,
    wait_states,
)
from gcs.tlog import TlogRecorder
from gcs.trajectory import FIGURES, save_trajectory

log = logging.getLogger(__name__)
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_OPERATOR, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
REMOTE_SILENT_S = 10.0  # a remote agent unheard this long in formation ends the mission


def _free_udp_block(claims: PortClaims, count: int, start: int) -> int:
    try:
        return claims.udp_block(count, [start, *range(20000, 60000, 97)])
    except OSError:
        raise MissionFailed("no free block of UDP ports for the mock vehicles") from None


def host_groups(ids: list[int], processes: int) -> list[list[int]]:
    """The agents split into `processes` agent hosts (round robin by id)."""
    k = max(1, min(processes, len(ids)))
    return [ids[j::k] for j in range(k)]


def launch(config: Path, out: Path, **kw) -> int:
    """Fly the fleet of `config`; returns the exit code (see `_launch`). The ports it picks are
    claimed (`gcs.portclaim`) until it ends, so a launch started at the same moment picks
    others; a launch that cannot start (its ports, its bus) says why in one line and leaves
    nothing running."""
    claims = PortClaims()
    try:
        return _launch(config, out, claims, **kw)
    except (MissionFailed, OSError, zenoh.ZError) as exc:
        reason = str(exc)  # most often before anything flew: a port, the bus
        log.error("launch failed: %s", reason)
        out.mkdir(parents=True, exist_ok=True)
        (out / "result.txt").write_text(f"exit {EXIT_FAILED}: {reason}\n")
        return EXIT_FAILED
    finally:
        claims.release()


def _launch(config: Path, out: Path, claims: PortClaims, *, headless: bool = True,
            duration_s: float | None = None, no_land: bool = False, view=None,
            dashboard: dict | None = None, link: str | None = None,
            agent_processes: int = 1, random_start: int | None = None,
            remote_agents: bool = False) -> int:
    """Fly the fleet of `config`; returns the exit code. `view(ground, t0)` draws the status.

    `dashboard`: start `gcs dashboard` beside the fleet, recording DIR/run.rrd, with these
    options (`web`, `viewer`, `web_port`, `grpc_port`); None: no dashboard. `link` overrides
    the config's `vehicles.link`. `agent_processes`: how many agent hosts run the agents
    (1: one process for the whole fleet, the cheapest; the fleet's size: one per drone).
    `random_start`: fly that random start of the config's start box (`gcs.starts`).
    `remote_agents`: start no agents and no vehicles; wait for them on the bus."""
    cfg = load(config)
    data = yaml.safe_load(Path(config).read_text())
    if random_start is not None:
        if cfg.vehicles.backend != "mock" or remote_agents:  # where they were put
            raise MissionFailed("--random-start flies the mock only")
        try:
            cfg, data = random_start_config(cfg, data, random_start, str(config))
        except (ValueError, RuntimeError, ConfigError) as exc:
            raise MissionFailed(f"random start {random_start}: {exc}") from None
    out.mkdir(parents=True, exist_ok=True)
    # a run directory used again: nothing of the last run may pass for this one's
    for old in ("metrics.json", "trajectory.npz", "result.txt",
                *(f"{n}.png" for n in FIGURES)):
        (out / old).unlink(missing_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    (out / "tlogs").mkdir(exist_ok=True)
    if link is not None:
        data.setdefault("vehicles", {})["link"] = link
    ids, n = cfg.ids, len(cfg.ids)
    v = cfg.vehicles

    # the bus: the ground's router-mode session here (commands out; statuses and beacons in,
    # for the metrics and for `gcs status|dashboard` sessions that connect to it). Over TLS
    # (the default) the agent hosts are clients of this router, which holds them to their own
    # keys (agents/bus/tls.py), so several hosts' beacons pass through it; on a plain bus
    # they are peers that reach each other directly (each listens on its own port and
    # connects to the hosts before it), so the neighbour exchange never passes through here
    tls = cfg.bus.launch_tls(remote_agents)
    if cfg.bus.tls is None and not tls and not cfg.bus.insecure:
        log.warning("the bus is plain TCP, not TLS (%s): commands and beacons are still "
                    "signed, but any process that reaches the router may connect",
                    "the agents on other machines read the fleet file: bus.tls: true there, "
                    "and gcs router --config, for TLS" if remote_agents else
                    "bus.multicast_scouting" if cfg.bus.multicast_scouting else
                    "bus.listen names the router's endpoint")
    if cfg.bus.listen:
        endpoint = cfg.bus.listen[0]
    else:
        endpoint = f"{'tls' if tls else 'tcp'}/127.0.0.1:{claims.tcp_port(DEFAULT_PORT)}"
    if (link or v.link) == "mavsdk" and agent_processes < n:
        log.info("the MAVSDK link needs one process per vehicle: %d agent processes", n)
        agent_processes = n
    groups = [] if remote_agents else host_groups(ids, agent_processes)
    host_eps = [f"tcp/127.0.0.1:{claims.tcp_port()}" for _ in groups] \
        if len(groups) > 1 and not tls else []
    # this launch's own key space: two launches of one config never hear each other, even
    # on a shared router
    # (remote agents have the fleet file's namespace: they read the same file)
    namespace = cfg.bus.namespace or (None if remote_agents else f"run-{secrets.token_hex(4)}")
    if not remote_agents:
        data["bus"] = {**data.get("bus", {}), "mode": "client" if tls else "peer",
                       "connect": [endpoint], "listen": [], "namespace": namespace,
                       "tls": tls}
    gcs_port = 14550
    if v.backend == "mock" and not remote_agents:
        # PX4 SITL's ports where free (the agents' 14540+i, the GCS 14550, the vehicles'
        # 14580+i and 18570+i), else free blocks elsewhere, so two fleets can run side by side
        # (one agent port per vehicle, then the GCS port: 11 for up to 10 vehicles, as PX4)
        m = max(n + v.first_instance, 10)
        base = v.base_port
        if "base_port" not in v.model_fields_set:
            base = _free_udp_block(claims, m + 1, v.base_port)
        onboard = _free_udp_block(claims, m, 14580 if base == 14540 and m == 10
                                  else base + m + 30)
        gcs_vehicle = _free_udp_block(claims, m, 18570 if base == 14540 and m == 10
                                      else onboard + m + 10)
        gcs_port = base + m
        data.setdefault("vehicles", {})["base_port"] = base
    if v.mavlink_signing == "on" and (link or v.link) == "mavsdk":
        raise MissionFailed("vehicles.mavlink_signing: on, but MAVSDK cannot sign MAVLink: "
                            "--link pymavlink, or mavlink_signing: off")
    try:
        signer = operator_signer(cfg, data, link=link)
        mav_keys = vehicle_keys(cfg, link)
        verifier = beacon_verifier(cfg, namespace)
        if tls:  # the certificates of this launch's hosts, and the router's rules
            members = {member_name(g): g for g in groups} if groups else \
                {member_name([a]): [a] for a in ids}
            try:
                init_tls(cfg.keys_dir(), list(members))
            except OSError as exc:
                raise KeyFileError(f"{cfg.keys_dir()}: {exc.strerror}") from None
            # (agents on other machines: behind the ground station's `gcs router`, which
            # presents the ground's certificate and holds their routers to their agents' keys)
            router_tls = {"tls": ground_tls(cfg, [endpoint]),
                          "acl": access_control(cfg.fleet.name, namespace, members)}
        else:
            router_tls = {}
    except KeyFileError as exc:
        raise MissionFailed(f"the fleet's keys: {exc}") from None
    used = out / "config.yaml"
    used.write_text(yaml.safe_dump(data, sort_keys=False))
    (out / "zenoh_endpoint.txt").write_text(endpoint + "\n")
    # (remote: also joined to the fleet file's routers, where the agents are)
    zs = session(mode="router", listen=[endpoint], namespace=namespace,
                 connect=cfg.bus.connect if remote_agents else (), **router_tls)
    try:
        ground = Ground(cfg.fleet.name, zs, ids=cfg.ids, signer=signer, origin="gcs launch",
                        journal=CommandJournal(out / "operator.log", signer is not None),
                        verifier=verifier)
        try:
            recorder = TlogRecorder(gcs_port, out / "tlogs", keys=mav_keys)
        except OSError as exc:
            if not remote_agents:
                ground.close()
                raise MissionFailed(f"the GCS link's UDP port {gcs_port}: {exc}") from None
            # remote vehicles may send their GCS link here (as PX4 does to a ground
            # station); the mission needs only the bus
            log.warning("no tlogs: the GCS link's UDP port %d: %s", gcs_port, exc)
            recorder = None
    except BaseException:  # nothing started yet: close the bus, or its threads keep us alive
        zs.close()
        raise
    fleet = Fleet()
    # found by `gcs status | hold | land | abort | dashboard` without the run directory
    registered = state.register(cfg.fleet.name, out, endpoint, namespace)
    log.info("bus %s (namespace %s); from another terminal: gcs status %s", endpoint,
             namespace, out)
    interrupted: list[int] = []
    old = signal.signal(signal.SIGINT, lambda *_: interrupted.append(1))
    old_term = signal.signal(signal.SIGTERM, lambda *_: interrupted.append(1))
    code, reason, t0 = EXIT_FAILED, "", None
    metrics, land_at, flight = None, None, None
    phase = ["vehicles healthy"]  # what the terminal view says the mission is doing
    py = sys.executable
    try:
        if remote_agents:
            log.info("waiting for agents %s on the bus (%s, namespace %s)",
                     ",".join(map(str, ids)), endpoint, namespace)
        elif v.backend == "mock":
            fleet.start("mock", [py, "-m", "sitl_mock", "--config", str(used), "--count",
                                 str(n), "--first-instance", str(v.first_instance),
                                 "--onboard-port", str(onboard), "--onboard-target", str(base),
                                 "--gcs-port", str(gcs_vehicle), "--gcs-target", str(gcs_port),
                                 "--one-port-per-vehicle",
                                 *(["--keys-dir", str(cfg.keys_dir())] if mav_keys else []),
                                 "--boot-time", str(v.mock_boot_time_s),
                                 *([] if v.mock_noise_seed is None
                                   else ["--noise-seed", str(v.mock_noise_seed)]),
                                 *(f"--airframe={k}={x!r}" for k, x in v.mock_airframe.items())],
                        out / "logs" / "mock.log")
        if dashboard is not None:
            _start_dashboard(fleet, py, used, endpoint, out, dashboard)
        for k, group in enumerate(groups):
            cmd = [py, "-m", "agents", "--config", str(used)]
            if host_eps:
                cmd += ["--listen", host_eps[k]]
                for ep in host_eps[:k]:
                    cmd += ["--connect", ep]
            for aid in group:
                cmd += ["--id", str(aid)]
            name = f"agent {group[0]}" if len(group) == 1 else \
                "agents " + ",".join(map(str, group))
            fleet.start(name, cmd, out / "logs" / (f"agent-{group[0]}.log" if len(group) == 1
                                                   else f"agents-{k + 1}.log"))
            fleet.agent_proc.update(dict.fromkeys(group, name))

        watch = Watch(cfg)
        plan, losses = mission_plan(cfg), None

        def tick() -> None:
            if interrupted:
                raise KeyboardInterrupt
            if view:
                view(ground, t0, phase[0])
            if phase[0] not in ("vehicles healthy", "take-off"):  # on or just off the ground
                # contact, obstacle, geofence: the mission ends
                watch.check(ground, phase[0], losses.gone if losses is not None else ())

        wait_states(ground, ids, {"HEALTHY"}, v.health_timeout_s + (30 if remote_agents
                                                                    else 10),
                    fleet, "vehicles healthy", tick)
        # a mission's reserves stay on the ground until `gcs join` (agents.join); they keep
        # the fleet's t0 (start_formation goes to every agent)
        reserves = Reserves(cfg)
        flying = [i for i in ids if i not in reserves.ids]
        only = {"agents": flying} if reserves.ids else {}
        ground.send("takeoff", **only)
        phase[0] = "take-off"
        wait_states(ground, flying, {"HOLD"}, 90, fleet, "takeoff", tick)
        ground.send("goto_start", **only)
        phase[0] = "start positions"
        wait_states(ground, flying, {"READY"}, 90, fleet, "start positions", tick)
        # the tracking law agrees and plans before t0 (agents.tracking_start): a longer lead
        # (remote: through routers, and maybe a lossy link)
        t0 = time.time() + (START_LEAD_S if cfg.control.law == "tracking" else 2.0) + \
            (1.0 if remote_agents else 0.0)
        ground.send("start_formation", t0=t0)
        phase[0] = "formation"
        early: list = []  # an operator's amendment heard while the agents enter FORMATION
        wait_states(ground, flying, {"FORMATION"}, 5, fleet, "formation start", tick, early)
        limit = formation_wait_s(cfg, duration_s) if plan is None else None
        tol = cfg.vehicles.live_tolerance_m(cfg.simulation.tolerance_m)
        agreed = MissionAgreement(cfg, t0) if plan is not None else None
        losses = Losses(ground, fleet, ids, recorder, {
            a: cfg.vehicles.instance_of(cfg.index_of(a)) + 1 for a in ids}) \
            if plan is not None and cfg.on_agent_loss == "continue" else None
        reassign = SlotReassignment(cfg, ground, t0) if losses is not None and \
            cfg.reassign_slots else None
        settled_since = None
        while True:
            tick()
            now = time.time() - t0
            reserves.update(ground, now)
            if losses is not None:
                losses.check(now, "mission")
                if reassign is not None:
                    reassign.check(losses, agreed)
            else:
                check_alive(fleet)
            if remote_agents:  # no process to watch: their beacons
                check_heard(ground, [i for i in ids if losses is None or i not in losses.lost],
                            REMOTE_SILENT_S, "formation")
            if losses is None:
                check_faults(ground, ids, "formation")
            amends = check_operator(ground)
            if plan is not None:
                agreed.follow(early + amends, acked(ground))
                early = []
                agreed.check(ground, ids, losses.lost if losses is not None else ())
                plan = agreed.plan
                phase[0] = mission_phase(plan, now)
                err = current_error(cfg, ground, plan.steps[plan.index_at(now)].offsets,
                                    set(losses.lost if losses is not None else ()) |
                                    reserves.out)
                done = now >= plan.end_s  # the mission flown: then settled at its last step
            else:
                err = current_error(cfg, ground)
                done = now > 0
            if err is not None and err <= tol and done:
                settled_since = settled_since or time.monotonic()
                if time.monotonic() - settled_since >= cfg.runtime.hold_s:
                    break
            else:
                settled_since = None
            if now > (limit if plan is None else  # (an amendment moves a mission's end)
                       (duration_s or plan.end_s + MISSION_SETTLE_MAX_S)):
                if duration_s or plan is not None:  # a mission is judged step by step
                    break
                raise MissionFailed(f"no formation within {limit:g} s of t0 "
                                    f"(formation error {err if err is not None else '?'} m)")
            time.sleep(0.05)
        flight = live_trajectory(cfg, ground, t0, v.backend)
        if plan is not None:
            flight = with_mission_offsets(flight, plan)
        metrics = flight_metrics(cfg, flight)
        if plan is not None:
            metrics["mission"] = mission_steps(
                plan, flight.t, flight.q, flight.u,
                np.array([a.body_radius_m for a in cfg.agents]), obstacle_shapes(cfg), ids,
                losses.lost if losses is not None else None,
                joined_at_s={i: reserves.joined.get(i, math.inf) for i in reserves.ids})
            metrics["agents_lost"] = {str(i): round(t, 2) for i, t in
                                      (losses.lost.items() if losses is not None else ())}
            if reserves.ids:
                metrics["agents_joined"] = {str(i): round(t, 2) for i, t in
                                            reserves.joined.items()}
            # the run's formation figures over the agents in it all along: none lost, no
            # reserve (a joiner comes from the ground)
            apart = set(reserves.ids) | set(losses.lost if losses is not None else ())
            if apart:
                metrics = without_lost(metrics, flight.t, flight.q, flight.offsets, ids,
                                       apart, metrics["tolerance_m"], cfg.control.tf_s)
            metrics["collisions"] = [c for st in metrics["mission"]
                                     for c in st.get("contacts", [])]
            if agreed.steps is not cfg.mission:  # amended in flight: what `gcs report` draws
                (out / FLOWN).write_text(yaml.safe_dump({"mission": [
                    st.model_dump(mode="json") for st in agreed.steps]}, sort_keys=False))
        land_at = time.time()
        if metrics["collisions"]:
            reason = f"collision: {metrics['collisions'][0]}"
            code = EXIT_FAILED
        else:
            code = EXIT_OK
    except MissionFailed as exc:
        reason, code = str(exc), EXIT_FAILED
    except OperatorStop as exc:
        reason, code = str(exc), EXIT_OPERATOR
        log.warning("%s: the mission ends, the fleet is landed", reason)
    except OperatorHold as exc:
        code = EXIT_OPERATOR
        phase[0] = "held by the operator"
        if plan is not None:  # a mission's reference moves on: the whole fleet holds, not
            # only the agents named (their neighbours would pause, the others fly away)
            ground.send("hold")
        try:
            reason = hold_until_told(ground, fleet, ids, tick, str(exc), out)
        except KeyboardInterrupt:
            reason, code = f"{exc}, then interrupted", EXIT_INTERRUPTED
    except KeyboardInterrupt:
        reason, code = "interrupted", EXIT_INTERRUPTED
    finally:
        try:
            if t0 is not None and metrics is None:  # judged as it stood, before any landing
                try:
                    flight = live_trajectory(cfg, ground, t0, v.backend)
                    metrics = flight_metrics(cfg, flight)
                except MissionFailed:
                    metrics = None
            land_at = land_at or time.time()
            if not (no_land and code == EXIT_OK):
                up = land_all(ground, fleet, ids, recorder,
                              {a: cfg.vehicles.instance_of(cfg.index_of(a)) + 1 for a in ids},
                              on_tick=(lambda: view(ground, t0, "landing")) if view else None,
                              reserves=[a.id for a in cfg.agents if a.reserve])
                if up:
                    not_down = "; ".join(f"agent {i}: {w}" for i, w in up.items())
                    log.error("NOT LANDED after %g s: %s — take these vehicles over",
                              LAND_WAIT_S, not_down)
                    reason = (reason + "; " if reason else "") + f"not landed: {not_down}"
                    code = EXIT_FAILED if code == EXIT_OK else code
            if metrics is not None:
                lost = [(round(w - t0, 2), sysid) for w, sysid, _ in
                        (recorder.left_offboard if recorder else []) if t0 <= w < land_at]
                metrics.update({"dynamics": f"live ({v.backend})", "exit_reason": reason or "ok",
                                "t0_unix_s": t0, "offboard_losses": lost,
                                "agent_processes": "remote" if remote_agents else len(groups),
                                "missed_deadlines": missed_deadlines(ground, ids),
                                **loop_figures(ground.track_records(), t0, land_at,
                                               cfg.control.rate_hz, int(Lifecycle.FORMATION))})
                if random_start is not None:
                    metrics["random_start_seed"] = random_start  # as `gcs sim` records it
                if verifier is not None:  # beacons the ground did not believe, by cause
                    metrics["beacons_refused_by"] = dict(verifier.refused)
                    metrics["endorsements_refused_by"] = dict(verifier.endorsements_refused)
                if cfg.vehicles.response.identify:  # what each agent measured and flew
                    metrics["vehicle_response"] = {str(i): ground.status.get(i, {}).get(
                        "response") for i in ids}
                (out / "metrics.json").write_text(json.dumps(metrics, indent=2,
                                                             allow_nan=False) + "\n")
            if flight is not None:  # the flight that metrics.json judges, for `gcs report DIR`
                try:
                    save_trajectory(flight, out / "trajectory.npz")
                except Exception:  # never at the cost of the results and the exit code
                    log.exception("the trajectory was not saved")
        finally:
            state.unregister(registered)
            fleet.stop()
            if recorder is not None:
                recorder.close()
                if recorder.rejected:
                    log.warning("GCS link: %d frames for signing vehicles not signed by their "
                                "keys (dropped, not in the tlogs)", recorder.rejected)
            ground.close()
            zs.close()
            signal.signal(signal.SIGINT, old)
            signal.signal(signal.SIGTERM, old_term)
    if reason:
        log.error("launch failed: %s", reason)
    (out / "result.txt").write_text(f"exit {code}: {reason or 'ok'}\n")
    return code


def _start_dashboard(fleet: Fleet, py: str, config: Path, endpoint: str, out: Path,
                     opts: dict) -> None:
    """`gcs dashboard` as one more supervised process; with `web`, wait for its URL and say it."""
    cmd = [py, "-m", "gcs", "dashboard", str(config), "--connect", endpoint,
           "--rrd", str(out / "run.rrd")]
    for flag in ("web", "viewer"):
        if opts.get(flag):
            cmd.append(f"--{flag}")
    for k in ("web_port", "grpc_port"):
        if opts.get(k):
            cmd += [f"--{k.replace('_', '-')}", str(opts[k])]
    logf = out / "logs" / "dashboard.log"
    fleet.start("dashboard", cmd, logf, nice=DISPLAY_NICE)
    if not opts.get("web"):
        return
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        for line in logf.read_text(errors="replace").splitlines():
            if line.startswith("WEB_VIEWER_URL "):
                url = line.split(" ", 1)[1]
                (out / "viewer_url.txt").write_text(url + "\n")
                log.info("web viewer: %s", url)
                return
        if fleet.procs["dashboard"].poll() is not None:
            break
        time.sleep(0.1)
    log.warning("the dashboard did not report its web viewer's URL (see %s)", logf)


