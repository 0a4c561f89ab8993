"""CPU of a whole live fleet, per component and per drone, as a user runs it.

    python bench/fleet_cpu.py [CONFIG] [--runs 1] [--busy N] [--stop launcher:5,dashboard:5]
                              [--no-dashboard] [--before REV] [--out DIR]
                              [-- EXTRA gcs launch ARGS]

Runs the README's main command (`gcs launch CONFIG --headless --out DIR`, dashboard on unless
`--no-dashboard`; with `--no-figures`: the PNGs a launch draws once its fleet is down are not
the flight's cost) and samples every process of the launch with psutil twice a second: the
launcher, the mock (`sitl-mock`), the agent processes (`fleet-agent`, one per drone or hosts of
several), the dashboard. It prints, over the flight (from the first agent's start to the
launcher's exit), each component's average CPU in cores (1.00 = one core busy), the total, the
total per drone, and the launch's exit code and metrics (contacts, OFFBOARD losses).

Stressors, to judge the fleet the way users run it: `--busy N` starts N processes that spin at
normal priority for the whole flight (not counted in the fleet's CPU); `--stop NAME:S[@T]`
freezes a component with SIGSTOP for S seconds, T seconds after the formation starts (default
T = 3; NAME is launcher, dashboard, mock or agent<ID>, e.g. agent3:3).

Before and after in one run: `--before REV` flies the same config from a copy of revision REV
(`git archive`, its packages put first on PYTHONPATH) in turn with the working tree, `--runs`
times each, and prints each component's ratio, after / before, of the summed CPU. This
machine's speed drifts by up to 2x from minute to minute (shared hosts), so only ratios from
one run are worth quoting. REV 4660c5b is the revision issue 11 was filed against.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]


def _spin() -> None:  # a busy process at normal priority
    x = 0
    while True:
        x += 1


def component(p: psutil.Process, launcher_pid: int) -> str:
    if p.pid == launcher_pid:
        return "launcher"
    try:
        cmd = " ".join(p.cmdline())
        if cmd == " ".join(psutil.Process(launcher_pid).cmdline()):
            return "?"  # forked, not yet exec'd: read again at the next sample
    except psutil.Error:
        return "?"
    if "sitl_mock" in cmd:
        return "mock"
    if "-m agents" in cmd or "fleet-agent" in cmd:
        return "agents"
    if "dashboard" in cmd:
        return "dashboard"
    return "other"


class Sampler:
    """Cumulative CPU seconds (user + system) per process of the launch, sampled."""

    def __init__(self, launcher: psutil.Process):
        self.launcher = launcher
        self.cpu: dict[int, tuple[str, float, float]] = {}  # pid -> (component, first, last)
        self.first_agent_at: float | None = None
        self._stop = False
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def procs(self) -> list[psutil.Process]:
        try:
            return [self.launcher, *self.launcher.children(recursive=True)]
        except psutil.Error:
            return []

    def _run(self) -> None:
        while not self._stop:
            self.sample()
            time.sleep(0.5)

    def sample(self) -> None:
        for p in self.procs():
            try:
                t = p.cpu_times()
                used = t.user + t.system
            except psutil.Error:
                continue
            known = self.cpu.get(p.pid)
            # a process's component is read once, while its command line can be read (an
            # exiting process's cannot) and is its own: a child seen between its fork and its
            # exec has the launcher's (a 100-agent host counted as 'other' for a whole flight);
            # both are '?', read again
            name = known[0] if known and known[0] != "?" else component(p, self.launcher.pid)
            if name == "agents" and self.first_agent_at is None:
                self.first_agent_at = time.monotonic()
            first = known[1] if known else used
            self.cpu[p.pid] = (name, first, used)

    def stop(self) -> dict[str, float]:
        self._stop = True
        self.t.join()
        out: dict[str, float] = {}
        for name, first, last in self.cpu.values():
            # a process first seen after it started: its CPU before that first sample counts
            out[name] = out.get(name, 0.0) + (last if name != "launcher" else last - first)
        return out


def find(sampler: Sampler, name: str) -> list[psutil.Process]:
    procs = sampler.procs()
    if name.startswith("agent") and name != "agents":
        want = name[len("agent"):]
        return [p for p in procs if component(p, sampler.launcher.pid) == "agents" and
                want in _ids_of(p)]
    return [p for p in procs if component(p, sampler.launcher.pid) == name]


def _ids_of(p: psutil.Process) -> list[str]:
    """The agent ids a process hosts: every `--id X` (an agent host has one per agent) and
    `--ids X Y ...` of its command line. (Only the first flag's were read: `agent3` found no
    process in a host of agents 1-7, and its stop froze nothing.)"""
    cmd = p.cmdline()
    out = []
    for k, word in enumerate(cmd):
        if word in ("--id", "--ids"):
            j = k + 1
            while j < len(cmd) and not cmd[j].startswith("--"):
                out.append(cmd[j])
                j += 1
    return out


def freeze_later(sampler: Sampler, out: Path, name: str, seconds: float, after_s: float,
                 log: list[str]) -> None:
    """SIGSTOP `name`'s processes `after_s` after the formation starts, SIGCONT `seconds` on."""
    def run() -> None:
        metrics_t0 = None
        while metrics_t0 is None:
            log_path = out / "logs"
            text = ""
            for f in log_path.glob("agent*.log") if log_path.exists() else []:
                text += f.read_text(errors="replace")
            if "-> FORMATION" in text:
                metrics_t0 = time.monotonic()
                break
            if sampler._stop:
                return
            time.sleep(0.2)
        time.sleep(after_s)
        procs = find(sampler, name)
        for p in procs:
            p.send_signal(signal.SIGSTOP)
        log.append(f"SIGSTOP {name} (pids {[p.pid for p in procs]}) for {seconds:g} s")
        time.sleep(seconds)
        for p in procs:
            try:
                p.send_signal(signal.SIGCONT)
            except psutil.Error:
                pass
    threading.Thread(target=run, daemon=True).start()


def checkout(rev: str) -> Path:
    """Revision `rev` of this repository, unpacked in a temporary directory."""
    where = Path(tempfile.mkdtemp(prefix=f"fleet_cpu_{rev}_"))
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev],
                         check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(where)], input=tar, check=True)
    return where


def fly(config: str, out: Path, args, extra: list[str], tree: Path | None = None) -> dict:
    """One launch; from the copy `tree` of another revision if given (its config of the
    same name, its packages first on PYTHONPATH)."""
    env = None
    if tree is not None:
        try:
            config = str(tree / Path(config).resolve().relative_to(ROOT))
        except ValueError:
            pass  # a config outside the repository: the same file for both
        env = {**os.environ, "PYTHONPATH": str(tree)}
    # the flight only: the figures a launch draws once every process of the fleet is down are
    # not the fleet's cost (a revision from before they were drawn has no such option)
    cli = ((tree or ROOT) / "gcs" / "cli.py").read_text()
    no_figures = ["--no-figures"] if 'la.add_argument("--no-figures"' in cli else []
    cmd = [sys.executable, "-m", "gcs", "launch", config, "--headless", "--out", str(out),
           *([] if not args.no_dashboard else ["--no-dashboard"]), *no_figures, *extra]
    stops = []  # read before the launch starts: a bad one must not leave a fleet behind
    for spec in args.stop:
        name, _, rest = spec.partition(":")
        secs, _, at = rest.partition("@")
        try:
            stops.append((name, float(secs or 5), float(at or 3)))
        except ValueError:
            raise SystemExit(f"--stop {spec!r}: NAME:S[@T], one per --stop") from None
    busy = [mp.Process(target=_spin, daemon=True) for _ in range(args.busy)]
    for b in busy:
        b.start()
    w0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=tree)
    sampler = Sampler(psutil.Process(proc.pid))
    events: list[str] = []
    for name, secs, at in stops:
        freeze_later(sampler, out, name, secs, at, events)
    text, _ = proc.communicate()
    wall_end = time.monotonic()
    cpu = sampler.stop()
    for b in busy:
        b.terminate()
    start = sampler.first_agent_at or w0
    wall = wall_end - start
    metrics = {}
    if (out / "metrics.json").exists():
        metrics = json.loads((out / "metrics.json").read_text())
    # the times a vehicle left OFFBOARD in formation, as the launch's metrics list them (the
    # ground's tlog of the GCS links); this counted "left OFFBOARD" in the agents' logs,
    # which say it only where the agent faults, and missed every loss an agent took back
    losses = metrics.get("offboard_losses")
    return {"code": proc.returncode, "wall_s": wall, "cpu_s": cpu, "events": events,
            "metrics": metrics, "offboard_losses": None if losses is None else len(losses),
            "tail": text.strip().splitlines()[-3:]}


def report(r: dict, n: int) -> None:
    wall = r["wall_s"]
    print(f"exit {r['code']} after {wall:.1f} s of flight " + " ".join(r["events"]))
    total = 0.0
    for name in ("launcher", "mock", "agents", "dashboard", "other", "?"):
        if name in r["cpu_s"]:
            cores = r["cpu_s"][name] / wall
            total += cores
            print(f"  {name:10s} {cores:6.3f} cores  "
                  f"({cores / n * 100:5.2f} % of a core per drone)")
    print(f"  {'total':10s} {total:6.3f} cores  ({total / n * 100:5.2f} % of a core per drone)")
    m = r["metrics"]
    if m:
        print(f"  collisions {len(m.get('collisions', []))}, offboard losses "
              f"{r['offboard_losses']}, min agent distance {m.get('min_agent_distance_m')}, "
              f"min clearance {m.get('min_obstacle_clearance_m')}, converged at "
              f"{m.get('convergence_time_s')} s, reason {m.get('exit_reason')}")
    for line in r["tail"]:
        print("  | " + line)


def main() -> None:
    argv = sys.argv[1:]
    extra: list[str] = []
    if "--" in argv:
        k = argv.index("--")
        argv, extra = argv[:k], argv[k + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs/paper_predefined_live.yaml"))
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--busy", type=int, default=0)
    ap.add_argument("--stop", action="append", default=[], metavar="NAME:S[@T]")
    ap.add_argument("--no-dashboard", action="store_true")
    ap.add_argument("--before", metavar="REV", help="also fly revision REV, in turn")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    from agents.config import load

    n = len(load(args.config).ids)
    base = args.out or Path(tempfile.mkdtemp(prefix="fleet_cpu_"))
    print(f"{args.config}: {n} drones, {os.cpu_count()} cores, busy {args.busy}, "
          f"stops {args.stop or 'none'}, out {base}")
    if not args.before:
        for k in range(args.runs):
            report(fly(args.config, base / f"run{k}", args, extra), n)
        return
    tree = checkout(args.before)
    sums: dict[str, dict[str, float]] = {"before": {}, "after": {}}
    for k in range(args.runs):
        for label, t in (("before", tree), ("after", None)):
            print(f"--- run {k}, {label} ({args.before if t else 'working tree'})")
            r = fly(args.config, base / f"run{k}-{label}", args, extra, t)
            report(r, n)
            for name, cpu in r["cpu_s"].items():
                s = sums[label]
                s[name] = s.get(name, 0.0) + cpu / r["wall_s"] / args.runs
            sums[label]["total"] = sum(v for c, v in sums[label].items() if c != "total")
    print(f"--- mean over {args.runs} run(s) each, cores: before ({args.before}) -> after, "
          "ratio after/before")
    for name in ("launcher", "mock", "agents", "dashboard", "total"):
        b, a = sums["before"].get(name, 0.0), sums["after"].get(name, 0.0)
        print(f"  {name:10s} {b:6.3f} -> {a:6.3f}   x{a / b if b else float('nan'):.2f}")


if __name__ == "__main__":
    main()
