"""Ports a launch has picked but its processes have not bound yet, claimed on this machine.

A launch picks free ports (the vehicles' UDP blocks, its Zenoh endpoints) well before the mock,
the agents and the router bind them; two launches started at the same moment would otherwise
pick the same ones. A claim is a file named after the port in a per-user directory, created
with O_EXCL (atomic), holding the claiming process's pid; a claim whose process is gone is
stale and taken over. `PortClaims.release()` drops a launch's claims when it ends.
"""

from __future__ import annotations

import os
import socket
import tempfile
from pathlib import Path

CLAIMS_DIR = Path(tempfile.gettempdir()) / f"fleetgcs-ports-{os.getuid()}"


def _pid(path: Path) -> int | None:
    """The claiming pid (a claim is written whole before it is linked into place), or None
    if the claim is gone."""
    try:
        return int(path.read_text().strip())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return -1  # unreadable: never taken over


def process_alive(pid: int) -> bool:
    """Whether process `pid` runs (a negative pid: an unknown owner, taken to run)."""
    if pid <= 0:
        return pid < 0
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def bindable(kind: int, port: int, host: str = "127.0.0.1") -> bool:
    """Whether `port` can be bound now (kind: socket.SOCK_DGRAM or socket.SOCK_STREAM)."""
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


class PortClaims:
    def __init__(self, directory: Path = CLAIMS_DIR):
        self.dir = directory
        self.held: list[Path] = []

    def claim(self, proto: str, port: int) -> bool:
        """Claim `proto`/`port` for this process; False if a live process holds it."""
        self.dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        path = self.dir / f"{proto}-{port}"
        mine = self.dir / f".{proto}-{port}.{os.getpid()}"
        mine.write_text(str(os.getpid()))
        try:
            for _ in range(3):
                try:
                    os.link(mine, path)
                except FileExistsError:
                    pid = _pid(path)
                    if pid is not None and (pid == os.getpid() or process_alive(pid)):
                        return False
                    if pid is not None and not self._bury(path, pid):
                        return False
                    continue
                self.held.append(path)
                return True
            return False
        finally:
            mine.unlink(missing_ok=True)

    def _bury(self, path: Path, stale_pid: int) -> bool:
        """Move a dead process's claim out of the way; False if what was moved turned out to
        be another process's fresh claim (then it is put back)."""
        grave = self.dir / f".grave-{path.name}.{os.getpid()}"
        try:
            os.rename(path, grave)
        except FileNotFoundError:
            return True  # someone else moved it first: try again
        if _pid(grave) == stale_pid:
            grave.unlink(missing_ok=True)
            return True
        try:
            os.link(grave, path)  # a live claim that came in between: restore it
        except FileExistsError:
            pass
        grave.unlink(missing_ok=True)
        return False

    def udp_block(self, count: int, starts) -> int:
        """The first base in `starts` whose `count` ports are bindable and claimed."""
        for base in starts:
            if not all(bindable(socket.SOCK_DGRAM, base + k) for k in range(count)):
                continue
            got = []
            for k in range(count):
                if not self.claim("udp", base + k):
                    break
                got.append(base + k)
            if len(got) == count:
                return base
            self._drop("udp", got)
        raise OSError(f"no block of {count} free UDP ports")

    def tcp_port(self, preferred: int | None = None) -> int:
        """`preferred` if it is bindable and unclaimed, else a free port the kernel gives."""
        if preferred and bindable(socket.SOCK_STREAM, preferred) and \
                self.claim("tcp", preferred):
            return preferred
        for _ in range(20):
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            if self.claim("tcp", port):
                return port
        raise OSError("no free TCP port")

    def _drop(self, proto: str, ports: list[int]) -> None:
        for p in ports:
            path = self.dir / f"{proto}-{p}"
            if path in self.held:
                self.held.remove(path)
                path.unlink(missing_ok=True)

    def release(self) -> None:
        for path in self.held:
            path.unlink(missing_ok=True)
        self.held = []
