"""The bus over TLS with client certificates and access control (`bus.tls`, agents/bus/tls.py),
on real Zenoh sessions: a member with the fleet CA's certificate is heard; a process without
one, or with one another CA signed, cannot connect; an agent host's certificate may put only
its own agents' keys and the beacon batches, never a command or another agent's status."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
import yaml
import zenoh
from conftest import CONFIGS, ROOT, wait_for

from agents.beaconseal import endorse_key
from agents.bus.tls import access_control, init_tls, member_name, tls_block
from agents.bus.zenoh_bus import ZenohHost
from agents.config import BusConfig, parse
from agents.keys import init_keys
from agents.wire import StateBeacon, ack_key, batch_key, cmd_key, encode_state, status_key
from gcs.ground import Ground, free_tcp_port, session

_wait = wait_for


def test_only_members_connect_and_each_puts_only_its_own_keys(tmp_path) -> None:
    d, other = tmp_path / "keys", tmp_path / "other"
    init_keys(d, [], [1, 2])
    made = init_tls(d, ["ground", member_name([1]), member_name([2])])
    assert {p.name for p in made} >= {"tls-ca.pem", "tls-ca.key", "tls-agent-1.pem"}
    assert (d / "tls-ca.key").stat().st_mode & 0o777 == 0o600
    assert init_tls(d, ["ground"]) == []  # none replaced
    init_keys(other, [], [1])
    init_tls(other, [member_name([1])])  # the same name, another CA
    fleet = f"tls-{uuid.uuid4().hex[:6]}"
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    router = session(mode="router", listen=[ep], tls=tls_block(d, "ground"),
                     acl=access_control(fleet, None, {member_name([1]): [1],
                                                      member_name([2]): [2]}))
    g = Ground(fleet, router, keep_track=False)
    bus = BusConfig(mode="client", connect=[ep], tls=True)
    h1 = ZenohHost(fleet, [1], bus, fleet_ids=[1, 2], tls=tls_block(d, member_name([1])))
    two = session(mode="client", connect=[ep], tls=tls_block(d, member_name([2])))
    heard_cmd: list[bytes] = []
    two.declare_subscriber(cmd_key(fleet), lambda s: heard_cmd.append(s.payload.to_bytes()),
                           allowed_origin=zenoh.Locality.REMOTE)  # not its own puts
    try:
        # a member is heard: agent 1's beacon and status reach the ground
        p = np.array([1.0, 0.0, 2.0])
        assert _wait(lambda: (h1.publish_state(StateBeacon(1, 1, time.time(), 6, p,
                                                           np.zeros(3), p)),
                              h1.flush(), 1 in g.beacons)[-1])
        h1.publish_json(status_key(fleet, 1), {"agent": 1, "state": "FORMATION"})
        h1.flush()  # as the host's loop does every period (JSON goes with it, once it flushes)
        assert _wait(lambda: g.status.get(1, {}).get("state") == "FORMATION")
        # and hears the ground: a command reaches agent 2's session
        g.send("hold")
        assert _wait(lambda: len(heard_cmd) >= 1)
        # agent 2's certificate cannot speak for agent 1, nor command the fleet
        two.put(status_key(fleet, 1), json.dumps({"agent": 1, "state": "LANDED"}))
        two.put(ack_key(fleet, 1), json.dumps({"agent": 1, "id": "x", "ok": True}))
        seen = len(h1.ports[1].commands)
        two.put(cmd_key(fleet), json.dumps({"cmd": "land", "id": "rogue"}))
        # nor on its own key in agent 1's name
        two.put(status_key(fleet, 2), json.dumps({"agent": 1, "state": "LANDED"}))
        two.put(ack_key(fleet, 2), json.dumps({"agent": 1, "id": "y", "ok": True}))
        two.put(status_key(fleet, 2), json.dumps({"agent": 2, "state": "HOLD"}))  # its own
        # nor put a batch (or an endorsement) on agent 1's host keys, only on its own; this
        # ground checks no seals, so only the router's rules keep the lie from it
        far = np.array([50.0, 50.0, 9.0])
        two.put(batch_key(fleet, [1], "all"), encode_state(StateBeacon(
            1, 99, time.time(), 6, far, np.zeros(3), far)))
        two.put(endorse_key(fleet, [1]), b"{}")
        two.put(batch_key(fleet, [2], "all"), encode_state(StateBeacon(
            2, 1, time.time(), 6, far, np.zeros(3), far)))
        assert _wait(lambda: g.status.get(2, {}).get("state") == "HOLD" and 2 in g.beacons)
        time.sleep(0.3)
        assert g.status[1]["state"] == "FORMATION"
        assert np.allclose(g.beacons[1].pos_enu_m, p), g.beacons[1]
        assert not any(a.get("id") in ("x", "y") for a in g.acks)
        assert len(h1.ports[1].commands) == seen  # the rogue land never reached agent 1
        assert not any(d.get("id") == "rogue" for d in g.operator)  # not even at the router
        # no certificate, or one the fleet's CA did not sign: no session at all
        with pytest.raises(zenoh.ZError):
            session(mode="client", connect=[ep])
        with pytest.raises(zenoh.ZError):
            session(mode="client", connect=[ep], tls=tls_block(other, member_name([1])))
        # a member's certificate cannot serve: agent 2's standing in for the router
        fake = f"tls/127.0.0.1:{free_tcp_port()}"
        impostor = session(mode="router", listen=[fake], tls=tls_block(d, member_name([2])))
        try:
            with pytest.raises(zenoh.ZError):
                session(mode="client", connect=[fake], tls=tls_block(d, member_name([1])))
        finally:
            impostor.close()
    finally:
        h1.close()
        g.close()
        two.close()
        router.close()


def test_tls_with_insecure_or_tcp_endpoints_is_refused() -> None:
    from agents.config import ConfigError

    data = yaml.safe_load((CONFIGS / "triangle_live.yaml").read_text())
    for bad in ({"tls": True, "insecure": True},
                {"tls": True, "connect": ["tcp/127.0.0.1:7447"]}):
        with pytest.raises(ConfigError, match=r"bus\.tls"):
            parse({**data, "bus": {**data.get("bus", {}), **bad}})


def test_member_names_stay_short_and_distinct() -> None:
    """A host's certificate name (and file name) for any set of agents: a 100-agent host's
    was 300 characters ('File name too long'); a common name may have 64."""
    sets = [[1], [1, 2], [1, 3], [1, 2, 3], [1, 2, 3, 5], list(range(1, 101)),
            list(range(1, 200, 2)), list(range(2, 201, 2))]
    names = [member_name(s) for s in sets]
    assert names[:5] == ["agent-1", "host-1-2", "host-1_3", "host-1-3", "host-1-3_5"]
    assert names[5] == "host-1-100"
    assert len(set(names)) == len(names) and max(map(len, names)) <= 48, names
    assert member_name([3, 1, 2, 2]) == member_name([1, 2, 3])  # the set, not the order


def test_router_hosts_are_the_fleets_agents_each_in_one_host() -> None:
    from agents.bus.tls import parse_hosts

    assert parse_hosts(["3,1,2"], [1, 2, 3, 4, 5]) == [[1, 2, 3], [4], [5]]
    assert parse_hosts([], [2, 1]) == [[1], [2]]  # each alone: one per companion computer
    for bad in (["1,x"], ["9"], ["1,2", "2,3"], [","]):
        with pytest.raises(ValueError, match="--host"):
            parse_hosts(bad, [1, 2, 3])


def test_a_launch_is_tls_unless_told_or_unable() -> None:
    """`bus.tls` unset: `gcs launch` flies its own router over mTLS; not with security off,
    multicast scouting, a router endpoint of the file's own (`listen`), or agents on other
    machines (they read the fleet file: it must say `bus.tls: true` itself); set, as set."""
    assert BusConfig().launch_tls() is True
    assert BusConfig(tls=False).launch_tls() is False
    assert BusConfig(tls=True, connect=["tls/127.0.0.1:1"]).launch_tls(remote_agents=True)
    for plain in (BusConfig(insecure=True), BusConfig(multicast_scouting=True),
                  BusConfig(listen=["tcp/127.0.0.1:7447"])):
        assert plain.launch_tls() is False, plain
    assert BusConfig().launch_tls(remote_agents=True) is False


@pytest.mark.slow
def test_a_launch_told_bus_tls_false_flies_plain_tcp(tmp_path) -> None:
    """The README's main command with `bus.tls: false`: plain TCP (still signed), forms and
    lands; the run's config says so to the processes it starts."""
    data = yaml.safe_load((CONFIGS / "triangle_live.yaml").read_text())
    data["bus"] = {**data.get("bus", {}), "tls": False}
    data.setdefault("runtime", {})["hold_s"] = 1.0
    cfg = tmp_path / "fleet.yaml"
    cfg.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "gcs", "launch", str(cfg), "--headless",
                        "--no-figures", "--out", str(out)], cwd=ROOT, capture_output=True,
                       text=True, timeout=240)
    assert r.returncode == 0, (out / "result.txt").read_text() if (out / "result.txt").exists() \
        else r.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["collisions"] == [] and m["convergence_time_s"] is not None, m
    used = yaml.safe_load((out / "config.yaml").read_text())
    assert used["bus"]["connect"][0].startswith("tcp/127.0.0.1:"), used["bus"]
    assert used["bus"]["tls"] is False
    assert "beacons_refused_by" in m  # the beacons were sealed and checked all the same


def test_a_ca_whose_key_was_moved_away_is_kept(tmp_path) -> None:
    """The CA's key taken offline (docs/security.md): no new CA is made beside the one the
    members trust; a certificate that needs the key says so."""
    from agents.keys import KeyFileError

    d = tmp_path / "keys"
    init_keys(d, [], [1])
    init_tls(d, ["ground", member_name([1])])
    ca = (d / "tls-ca.pem").read_bytes()
    (d / "tls-ca.key").rename(tmp_path / "offline.key")
    assert init_tls(d, ["ground", member_name([1])]) == []
    assert (d / "tls-ca.pem").read_bytes() == ca
    with pytest.raises(KeyFileError, match=r"tls-ca\.key"):
        init_tls(d, [member_name([2])])


@pytest.mark.slow
@pytest.mark.xdist_group("heavy")  # six processes of a fleet across machines
def test_a_fleet_across_routers_flies_over_tls_and_each_router_holds_members_to_their_keys(
        tmp_path) -> None:
    """A fleet across machines, on loopback: `gcs launch --remote-agents` on the ground, a
    ground `gcs router` joined to it, a host `gcs router` joined to that, and behind it two
    agent hosts (agents 1-3 and 4-6) and their vehicles — every link mTLS with the fleet's
    certificates (`gcs keys init --host`), every router with the fleet's access control. The
    formation forms and lands; the certificate of agents 1-3's host is heard at the ground's
    router on agent 1's status key and not on agent 4's; router h's own certificate, used
    from elsewhere, only on its agents' keys (not on a host chunk of none of its hosts, not
    on any other key); a process without a certificate cannot join."""
    from gcs.portclaim import PortClaims

    claims = PortClaims()
    data = yaml.safe_load((CONFIGS / "two_hosts.yaml").read_text())
    data["bus"] = {**data["bus"], "tls": True, "namespace": f"tls-{uuid.uuid4().hex[:6]}"}
    agents = claims.udp_block(6, range(21000, 60000, 97))
    data["vehicles"] = {**data["vehicles"], "base_port": agents}
    data.setdefault("runtime", {})["hold_s"] = 1.0
    keys = tmp_path / "keys"
    data["security"] = {"keys_dir": str(keys)}
    cfg = tmp_path / "fleet.yaml"
    cfg.write_text(yaml.safe_dump(data))
    py = [sys.executable, "-m"]
    hosts = ["--host", "1,2,3", "--host", "4,5,6"]
    made = subprocess.run([*py, "gcs", "keys", "init", str(cfg), *hosts, "--router", "h"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    assert (keys / "tls-router-h.pem").exists() and (keys / "tls-host-1-3.pem").exists()
    procs: dict[str, subprocess.Popen] = {}

    def start(name, *cmd):
        procs[name] = subprocess.Popen([*py, *cmd], cwd=ROOT, stdout=open(
            tmp_path / f"{name}.log", "w"), stderr=subprocess.STDOUT, text=True)

    def ready(name, text, timeout=60):
        assert wait_for(lambda: text in (tmp_path / f"{name}.log").read_text() or
                        procs[name].poll() is not None, timeout), name
        assert procs[name].poll() is None, (tmp_path / f"{name}.log").read_text()[-2000:]

    out = tmp_path / "run"
    g_port, h_port = claims.tcp_port(), claims.tcp_port()
    ground_router, host_router = f"tls/127.0.0.1:{g_port}", f"tls/127.0.0.1:{h_port}"
    fleet = data["fleet"]["name"]
    try:
        start("launch", "gcs", "launch", str(cfg), "--remote-agents", "--headless",
              "--no-dashboard", "--no-figures", "--out", str(out))
        ready("launch", "waiting for agents")
        launch_ep = (out / "zenoh_endpoint.txt").read_text().strip()
        assert launch_ep.startswith("tls/127.0.0.1:")
        # the ground station's router presents the ground's certificate and holds the agent
        # machine's router h to the keys of the agents behind it
        start("router-g", "gcs", "router", "--config", str(cfg), *hosts, "--router",
              "h=1,2,3,4,5,6", "--listen", ground_router, "--connect", launch_ep)
        ready("router-g", "ROUTER_READY")
        start("router-h", "gcs", "router", "--config", str(cfg), "--name", "h", *hosts,
              "--listen", host_router, "--connect", ground_router)
        ready("router-h", "ROUTER_READY")
        start("mock", "sitl_mock", "--config", str(cfg), "--count", "6", "--first-instance",
              "0", "--onboard-port", str(claims.udp_block(10, range(30000, 60000, 89))),
              "--onboard-target", str(agents), "--one-port-per-vehicle", "--gcs-port",
              str(claims.udp_block(10, range(40000, 60000, 83))), "--gcs-target",
              str(claims.udp_block(1, range(50000, 60000, 79))), "--keys-dir", str(keys))
        for ids in ("1 2 3", "4 5 6"):
            start(f"agents-{ids[0]}", "agents", "--config", str(cfg),
                  *(x for i in ids.split() for x in ("--id", i)), "--connect", host_router)
        # a member's certificate at the host router (agents 1-3's host): its own keys only
        heard: list[dict] = []
        watch = session(mode="client", connect=[ground_router],
                        namespace=data["bus"]["namespace"], tls=tls_block(keys, "ground"))
        watch.declare_subscriber(f"fleet/{fleet}/agent/*/status",
                                 lambda s: heard.append(json.loads(s.payload.to_bytes())))
        one = session(mode="client", connect=[host_router], namespace=data["bus"]["namespace"],
                      tls=tls_block(keys, member_name([1, 2, 3])))
        # router h's own certificate, stolen from its machine, at the ground's router: it
        # may put what agents 1-6's hosts may, no more (not another chunk, not a command)
        raw: list[str] = []
        watch.declare_subscriber(f"fleet/{fleet}/probe/**", lambda s: raw.append("probe"))
        watch.declare_subscriber(f"fleet/{fleet}/host/1-2/**", lambda s: raw.append("chunk"))
        stolen = session(mode="client", connect=[ground_router],
                         namespace=data["bus"]["namespace"], tls=tls_block(keys, "router-h"))
        try:
            assert wait_for(lambda: any(d.get("agent") == 4 for d in heard), 60)
            for _ in range(5):
                one.put(status_key(fleet, 1), json.dumps({"agent": 1, "probe": "own"}))
                one.put(status_key(fleet, 4), json.dumps({"agent": 4, "probe": "other"}))
                time.sleep(0.1)
            assert wait_for(lambda: any(d.get("probe") == "own" for d in heard), 10)
            for _ in range(5):
                stolen.put(status_key(fleet, 2), json.dumps({"agent": 2, "probe": "router"}))
                stolen.put(f"fleet/{fleet}/probe/x", b"1")
                stolen.put(f"fleet/{fleet}/host/1-2/states/all", b"flood")
                time.sleep(0.1)
            assert wait_for(lambda: any(d.get("probe") == "router" for d in heard), 10)
            time.sleep(0.5)
            assert not any(d.get("probe") == "other" for d in heard)
            assert raw == [], raw
            with pytest.raises(zenoh.ZError):
                session(mode="client", connect=[host_router])
        finally:
            stolen.close()
            one.close()
            watch.close()
        assert procs["launch"].wait(timeout=200) == 0, \
            (out / "result.txt").read_text() if (out / "result.txt").exists() else \
            (tmp_path / "launch.log").read_text()[-3000:]
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        claims.release()
    m = json.loads((out / "metrics.json").read_text())
    assert m["collisions"] == [] and m["convergence_time_s"] is not None, m
    assert m["agent_processes"] == "remote", m
    assert "mTLS" in (tmp_path / "router-h.log").read_text()
    # a router said to stand for agents outside the fleet is refused
    bad = subprocess.run([*py, "gcs", "router", "--config", str(cfg), "--router", "h=9",
                          "--listen", f"tls/127.0.0.1:{claims.tcp_port()}", "--duration",
                          "1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--router" in bad.stderr, bad.stderr
