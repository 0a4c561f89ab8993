"""A fleet across three hosts on one machine: network namespaces joined by veth pairs.

    ground (10.9.1.1, 10.9.2.1) ── veth ── host a (10.9.1.2): agents 1..3, their vehicles
                                └─ veth ── host b (10.9.2.2): agents 4..6, their vehicles

Every host runs what a real one would (docs/deploy.md): the ground a `gcs router` on
tcp/0.0.0.0:7448 and `gcs launch --remote-agents`; each agent host a `gcs router` of its own
joined to the ground's, its vehicles (`sitl_mock` for its part of the fleet) and one
`fleet-agent` for its drones, a Zenoh client of its router. Impairments, inside the
namespaces: loss with iptables' `statistic` match on a host's link; delay with
`tests/delayproxy.py` between the host's router and the ground's (this kernel has no
`sch_netem`); a partition with iptables DROP both ways on the host's link.

Used by tests/test_netns.py and bench/netns_fleet.py. Needs root (`ip netns`, iptables).
"""

from __future__ import annotations

import atexit
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import psutil

from agents.config import load

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
ROUTER_PORT = 7448
HOSTS = {"a": ("10.9.1.1", "10.9.1.2"), "b": ("10.9.2.1", "10.9.2.2")}  # ground side, host side


def unavailable() -> str | None:
    """Why namespaces cannot be made here, or None."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return f"`{tool}` is not installed (Debian: iproute2, iptables)"
    probe = f"fleetprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    try:
        rule = subprocess.run(["ip", "netns", "exec", probe, "iptables", "-A", "INPUT", "-m",
                               "statistic", "--mode", "random", "--probability", "0.1", "-j",
                               "DROP"], capture_output=True, text=True)
        if rule.returncode:
            return f"iptables' statistic match does not work here: {rule.stderr.strip()}"
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _sh(*cmd: str) -> str:
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode:
        raise RuntimeError(f"{' '.join(cmd)}: {p.stderr.strip()}")
    return p.stdout


class Testbed:
    """The three namespaces and what runs in them; `close()` stops every process and removes
    the namespaces (and with them their veths and rules)."""

    def __init__(self, out: Path) -> None:
        self.out = out
        out.mkdir(parents=True, exist_ok=True)
        tag = uuid.uuid4().hex[:5]
        self.ns = {k: f"fleet{k}{tag}" for k in ("g", "a", "b")}
        self.dev = {}  # host -> (its device in the ground namespace, its own)
        self.procs: dict[str, subprocess.Popen] = {}
        self.veths: list[str] = []  # their ends made in this namespace (gone once moved)
        self.closed = False
        atexit.register(self.close)  # a test that is interrupted still cleans up
        try:
            for where, name in self.ns.items():
                _sh("ip", "netns", "add", name)
                self.exec(where, "ip", "link", "set", "lo", "up")
            for host, (g_ip, h_ip) in HOSTS.items():
                gd, hd = f"vg{host}{tag}", f"vh{host}{tag}"
                _sh("ip", "link", "add", gd, "type", "veth", "peer", "name", hd)
                self.veths.append(gd)
                _sh("ip", "link", "set", gd, "netns", self.ns["g"])
                _sh("ip", "link", "set", hd, "netns", self.ns[host])
                self.exec("g", "ip", "addr", "add", f"{g_ip}/24", "dev", gd)
                self.exec(host, "ip", "addr", "add", f"{h_ip}/24", "dev", hd)
                self.exec("g", "ip", "link", "set", gd, "up")
                self.exec(host, "ip", "link", "set", hd, "up")
                self.dev[host] = (gd, hd)
        except BaseException:
            self.close()
            raise

    def exec(self, where: str, *cmd: str) -> str:
        return _sh("ip", "netns", "exec", self.ns[where], *cmd)

    def start(self, name: str, where: str, *cmd: str, ready: str | None = None,
              timeout: float = 60.0) -> subprocess.Popen:
        """Start `cmd` in namespace `where`, its output in OUT/NAME.log; with `ready`, wait
        until a line of its output starts with it."""
        log = self.out / f"{name}.log"
        p = subprocess.Popen(["ip", "netns", "exec", self.ns[where], *cmd], cwd=ROOT,
                             stdout=log.open("w"), stderr=subprocess.STDOUT,
                             start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1",
                                  "COLUMNS": "250"})
        self.procs[name] = p
        if ready is not None:
            self.wait_log(name, ready, timeout)
        return p

    def log(self, name: str) -> str:
        return (self.out / f"{name}.log").read_text(errors="replace")

    def wait_log(self, name: str, text: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.log(name):
                return
            if self.procs[name].poll() is not None:
                raise RuntimeError(f"{name} exited {self.procs[name].returncode} before "
                                   f"{text!r}:\n{self.log(name)[-3000:]}")
            time.sleep(0.1)
        raise TimeoutError(f"{name}: no {text!r} within {timeout:g} s:\n"
                           f"{self.log(name)[-3000:]}")

    # impairments, on a host's own end of its link
    def _rules(self, host: str, op: str, *match: str) -> None:
        hd = self.dev[host][1]
        self.exec(host, "iptables", op, "INPUT", "-i", hd, *match, "-j", "DROP")
        self.exec(host, "iptables", op, "OUTPUT", "-o", hd, *match, "-j", "DROP")

    def loss(self, host: str, share: float) -> None:
        self._rules(host, "-A", "-m", "statistic", "--mode", "random", "--probability",
                    f"{share:g}")

    def partition(self, host: str, cut: bool) -> None:
        self._rules(host, "-I" if cut else "-D")

    def dropped(self, host: str) -> int:
        """Packets the host's DROP rules have dropped, both ways."""
        out = self.exec(host, "iptables", "-L", "-v", "-n", "-x")
        rows = [line.split() for line in out.splitlines()]
        return sum(int(r[0]) for r in rows if len(r) > 2 and r[2] == "DROP" and r[0].isdigit())

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 15
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for name in self.ns.values():
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
        for dev in self.veths:  # a pair made and not moved yet (deleting one end: both)
            subprocess.run(["ip", "link", "del", dev], capture_output=True)


class CpuSampler(threading.Thread):
    """Each process's CPU seconds (user + system), read every second while it runs: the last
    reading stands for a process that has ended."""

    def __init__(self, procs: dict[str, subprocess.Popen]) -> None:
        super().__init__(daemon=True)
        self.procs, self.cpu_s, self.stop = procs, {}, threading.Event()
        self.t_start = time.monotonic()

    def run(self) -> None:
        while not self.stop.wait(1.0):
            for name, p in list(self.procs.items()):
                try:
                    c = psutil.Process(p.pid).cpu_times()
                    self.cpu_s[name] = c.user + c.system
                except psutil.Error:
                    pass


# after the agents enter FORMATION, `gcs launch --remote-agents` starts the formation this
# much later (its 2 s lead, and 1 s more for the routers)
T0_AFTER_FORMATION_S = 3.0


def fly(out: Path, config: Path, *, loss: float = 0.0, delay_s: float = 0.0,
        partition: tuple[float, float] | None = None, launch_timeout: float = 240.0) -> dict:
    """Fly `config` (6 agents: 1..3 on host a, 4..6 on host b) across the testbed. `loss` and
    `delay_s` impair host a's link from the start; `partition` = (t, d) cuts host b off for d
    seconds from about t0 + t. Returns what was seen: the launch's exit code, the partition's
    wall times, packets dropped on host a, bytes through the delay, CPU seconds per process
    (`cpu_s`) over `wall_s`."""
    bed = Testbed(out)
    seen: dict = {"partition_wall_s": None}
    cpu = CpuSampler(bed.procs)
    cpu.start()
    try:
        launch = bed.start("launch", "g", PY, "-m", "gcs", "launch", str(config),
                           "--remote-agents", "--headless", "--no-dashboard", "--no-figures",
                           "--out", str(out / "run"))
        bed.wait_log("launch", "waiting for agents", 60)
        ground = (out / "run" / "zenoh_endpoint.txt").read_text().strip()  # on loopback
        bed.start("router-g", "g", PY, "-m", "gcs", "router", "--listen",
                  f"tcp/0.0.0.0:{ROUTER_PORT}", "--connect", ground, ready="ROUTER_READY")
        if loss:
            bed.loss("a", loss)
        for host, (g_ip, _) in HOSTS.items():
            upstream = f"tcp/{g_ip}:{ROUTER_PORT}"
            if host == "a" and delay_s:
                bed.start("delay-a", "a", PY, str(ROOT / "tests" / "delayproxy.py"),
                          "--listen", "127.0.0.1:7449", "--to", f"{g_ip}:{ROUTER_PORT}",
                          "--delay", f"{delay_s:g}", ready="PROXY_READY")
                upstream = "tcp/127.0.0.1:7449"
            bed.start(f"router-{host}", host, PY, "-m", "gcs", "router", "--listen",
                      f"tcp/127.0.0.1:{ROUTER_PORT}", "--connect", upstream,
                      ready="ROUTER_READY")
            first = 0 if host == "a" else 3
            bed.start(f"mock-{host}", host, PY, "-m", "sitl_mock", "--config", str(config),
                      "--first-instance", str(first), "--count", "3",
                      # the vehicles sign MAVLink with the keys the launch made
                      "--keys-dir", str(load(config).keys_dir()))
            ids = [str(i) for i in range(first + 1, first + 4)]
            bed.start(f"agents-{host}", host, PY, "-m", "agents", "--config", str(config),
                      *(x for i in ids for x in ("--id", i)),
                      "--connect", f"tcp/127.0.0.1:{ROUTER_PORT}")
        if partition is not None:
            bed.wait_log("agents-b", "-> FORMATION", 150)
            time.sleep(T0_AFTER_FORMATION_S + partition[0])
            bed.partition("b", True)
            cut = time.time()
            time.sleep(partition[1])
            bed.partition("b", False)
            seen["partition_wall_s"] = (cut, time.time())
        seen["launch_rc"] = launch.wait(timeout=launch_timeout)
        seen["dropped_a"] = bed.dropped("a")
    finally:
        cpu.stop.set()
        seen["cpu_s"], seen["wall_s"] = dict(cpu.cpu_s), time.monotonic() - cpu.t_start
        bed.close()
    if delay_s:
        last = [line for line in bed.log("delay-a").splitlines()
                if line.startswith("PROXY_BYTES")]
        seen["delayed_bytes"] = [int(x) for x in last[-1].split()[1:]] if last else None
    return seen
