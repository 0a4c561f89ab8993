"""A fleet's keys: one directory per fleet, made by `gcs keys init CONFIG` (or by `gcs launch`
on first use), named by the fleet file's `security.keys_dir`; never inside the YAML.

    operator.key, operator.pub   Ed25519 (PEM): fleet commands are signed by the operator
                                 (`agents.signed`); an agent holds the public half alone
    agent-<id>.key, agent-<id>.pub
                                 Ed25519 (PEM): agent <id>'s beacons are signed by a session key
                                 this key endorses (`agents.beaconseal`); its host holds the
                                 private half, every other host, the ground and the dashboard
                                 the public half
    vehicle-<id>.mavlink         32 random bytes (hex): the MAVLink 2 signing secret shared by
                                 agent <id>'s link and its vehicle

Private files are 0600, operator.pub 0644 and a directory made here 0700; a private file
readable by others, or a public one writable by others (the trust anchor: whoever may write it
may command the fleet), is refused when loaded, as ssh refuses them.
"""

from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Iterable
from pathlib import Path

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

ENV_KEYS = "FLEETGCS_KEYS"  # where default key directories go (one per fleet name)
DEFAULT_ROOT = "~/.local/share/fleetgcs/keys"


class KeyFileError(Exception):
    """A key that is missing, unreadable, too open, or not a key (the message says which)."""


def default_keys_dir(fleet_name: str) -> Path:
    return Path(os.environ.get(ENV_KEYS, DEFAULT_ROOT)).expanduser() / fleet_name


def _write_private(path: Path, data: bytes, mode: int = 0o600) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), mode)  # whatever the umask
        f.write(data)


def init_keys(directory: Path, vehicle_ids: Iterable[int],
              agent_ids: Iterable[int] = ()) -> list[Path]:
    """Create what is missing in `directory` (an existing key is never replaced): the
    operator's key pair, a key pair per agent of `agent_ids` and a MAVLink key per vehicle of
    `vehicle_ids`; returns the files made."""
    if not directory.is_dir():  # one that exists is the user's: left as it is
        directory.mkdir(parents=True, mode=0o700)
        os.chmod(directory, 0o700)
    made = []
    made += _init_pair(directory, "operator")
    for i in agent_ids:
        made += _init_pair(directory, f"agent-{i}")
    for i in vehicle_ids:
        p = directory / f"vehicle-{i}.mavlink"
        if not p.exists():
            _write_private(p, secrets.token_hex(32).encode() + b"\n")
            made.append(p)
    return made


def _init_pair(directory: Path, name: str) -> list[Path]:
    """`name`.key (0600) and `name`.pub (0644), where missing (a lost public half is made
    again from the private one)."""
    made = []
    key_path, pub_path = directory / f"{name}.key", directory / f"{name}.pub"
    if not key_path.exists():
        key = Ed25519PrivateKey.generate()
        _write_private(key_path, key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption()))
        pub_path.unlink(missing_ok=True)
        made.append(key_path)
    if not pub_path.exists():
        _write_private(pub_path, load_private(key_path).public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo), 0o644)
        made.append(pub_path)
    return made


def load_agent_keys(directory: Path, agent_ids: Iterable[int]) -> dict[int, Ed25519PrivateKey]:
    """The private keys of the agents a host runs (raises KeyFileError)."""
    return {int(a): load_private(directory / f"agent-{a}.key") for a in agent_ids}


def load_agent_pubs(directory: Path, agent_ids: Iterable[int]) -> dict[int, Ed25519PublicKey]:
    """The public keys of a fleet's agents (raises KeyFileError)."""
    return {int(a): load_public(directory / f"agent-{a}.pub") for a in agent_ids}


def _mode_checked(path: Path, forbidden: int, why: str) -> None:
    """Refuse a key file that is missing or whose mode has any `forbidden` bit (`why` says
    what to do), as ssh refuses them."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise KeyFileError(f"{path}: missing (make it with `gcs keys init CONFIG`)") from None
    if st.st_mode & forbidden:
        raise KeyFileError(f"{path}: " + why.replace("{mode}", f"{stat.S_IMODE(st.st_mode):o}"))


def _read_private(path: Path) -> bytes:
    _mode_checked(path, stat.S_IRWXG | stat.S_IRWXO,
                  f"readable by others (mode {{mode}}); chmod 600 {path}")
    return _read(path)


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"{path}: {exc.strerror}") from None


def load_private(path: Path) -> Ed25519PrivateKey:
    try:
        key = serialization.load_pem_private_key(_read_private(path), password=None)
    except TypeError:
        raise KeyFileError(f"{path}: encrypted; fleetgcs reads an unencrypted key "
                           "(keep it in a directory only you can read)") from None
    except ValueError as exc:
        raise KeyFileError(f"{path}: not a PEM private key ({exc})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(f"{path}: not an Ed25519 key")
    return key


def load_public(path: Path) -> Ed25519PublicKey:
    _mode_checked(path, stat.S_IWGRP | stat.S_IWOTH,
                  f"writable by others (mode {{mode}}): whoever may write it may command the "
                  f"fleet; chmod 644 {path}")
    try:
        key = serialization.load_pem_public_key(_read(path))
    except ValueError as exc:
        raise KeyFileError(f"{path}: not a PEM public key ({exc})") from None
    if not isinstance(key, Ed25519PublicKey):
        raise KeyFileError(f"{path}: not an Ed25519 key")
    return key


def load_mavlink_key(directory: Path, vehicle_id: int) -> bytes:
    path = directory / f"vehicle-{vehicle_id}.mavlink"
    text = _read_private(path).strip()
    try:
        key = bytes.fromhex(text.decode())
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != 32:
        raise KeyFileError(f"{path}: want 64 hex digits (a 32-byte MAVLink 2 signing key)")
    return key
