"""Zenoh over TLS with client certificates (mTLS) and access control (`bus.tls: true`).

The fleet's key directory (`agents.keys`) then also holds a certificate authority and a
certificate per bus member, ECDSA P-256, made by `gcs keys init` and `gcs launch`:

    tls-ca.pem (0644), tls-ca.key (0600)   the fleet's CA; its key stays on the ground
    tls-ground.pem, tls-ground.key         the ground's tools: launch's router, dashboard,
                                           gcs status | hold | land | abort
    tls-agent-<id>.pem, .key               an agent host that runs agent <id> alone (one per
                                           companion computer)
    tls-host-<runs of ids>.pem, .key       an agent host of several agents (`gcs launch` makes
                                           the ones its hosts need, `gcs keys init --host`
                                           those of hosts on other machines)
    tls-router-<name>.pem, .key            `gcs router --name NAME` on an agent machine
                                           (may serve; the ground's router holds it to the
                                           keys of the agents behind it). The ground's own
                                           `gcs router` presents tls-ground

Each session presents its certificate and takes only peers whose certificate the fleet's CA
signed: a process without one cannot even connect. The ground's router also enforces access
control by the certificate's common name (every router: the launch's and each `gcs router`):
the ground may put anything; an agent machine's router only what the agents behind it may; an
agent host may put on its own agents' keys
(``agent/<id>/…``: status, acknowledgements, anchors, to-neighbours) and on its own host key
space (``host/<its ids>/…``: beacon batches and its endorsement), and nowhere else — not
``cmd``, not another host's batches. Name checks on connect are off: a member is known by
its certificate, not by the address it is reached at.
"""

from __future__ import annotations

import datetime
import hashlib
import ipaddress
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from agents.keys import KeyFileError, _read, _read_private, _write_private

VALID_DAYS = 5 * 365
GROUND = "ground"


def router_name(name: str) -> str:
    """The certificate name of `gcs router --name NAME` (an agent machine's router): it may
    serve, and the ground's router lets it put only what the agents behind it may."""
    if not name or not all(c.isalnum() or c in "-_." for c in name):
        raise ValueError(f"router name {name!r}: letters, digits, '-', '_' or '.'")
    return f"router-{name}"


def serves(name: str) -> bool:
    """Whether certificate `name` may serve (a router): the ground's and routers'."""
    return name == GROUND or name.startswith("router-")
CA = "tls-ca"


MAX_NAME = 48  # a certificate's common name is at most 64 characters (X.509), a file name 255


def member_name(agent_ids: Iterable[int]) -> str:
    """The certificate name of the agent host that runs `agent_ids`: agent-<id> for one,
    host-<runs of ids> for several (1-7 for 1..7, 1-3_5 for 1, 2, 3, 5), a digest of the
    ids where that is longer than MAX_NAME. Names only: what each may put, the router's
    rules say (`access_control`, from the ids)."""
    ids = sorted({int(a) for a in agent_ids})
    if len(ids) == 1:
        return f"agent-{ids[0]}"
    runs = []  # [first, last] of each run of consecutive ids
    for a in ids:
        if runs and a == runs[-1][1] + 1:
            runs[-1][1] = a
        else:
            runs.append([a, a])
    name = "host-" + "_".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)
    if len(name) > MAX_NAME:
        name = "host-" + hashlib.sha256(",".join(map(str, ids)).encode()).hexdigest()[:24]
    return name


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _ca(directory: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    try:
        cert = x509.load_pem_x509_certificate(_read(directory / f"{CA}.pem"))
        key = serialization.load_pem_private_key(_read_private(directory / f"{CA}.key"), None)
    except ValueError as exc:
        raise KeyFileError(f"{directory / CA}.pem/.key: not a certificate and key ({exc})") \
            from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise KeyFileError(f"{directory / CA}.key: not an EC key")
    return cert, key


def init_tls(directory: Path, names: Iterable[str]) -> list[Path]:
    """The CA where missing, and a certificate for each member of `names` where missing
    (none is replaced); returns the files made. Needs the CA's key for a new certificate."""
    made = []
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=VALID_DAYS)
    if not (directory / f"{CA}.pem").exists():  # never a new CA beside the one members trust
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(_name("fleetgcs CA"))
                .issuer_name(_name("fleetgcs CA")).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                .add_extension(x509.KeyUsage(
                    digital_signature=True, key_cert_sign=True, crl_sign=True,
                    content_commitment=False, key_encipherment=False, data_encipherment=False,
                    key_agreement=False, encipher_only=False, decipher_only=False),
                    critical=True)
                .sign(key, hashes.SHA256()))
        (directory / f"{CA}.key").unlink(missing_ok=True)
        _write_private(directory / f"{CA}.key", _pem_key(key))
        _write_private(directory / f"{CA}.pem", cert.public_bytes(serialization.Encoding.PEM),
                       0o644)
        made += [directory / f"{CA}.key", directory / f"{CA}.pem"]
    ca_cert = ca_key = None
    for name in names:
        pem, keyp = directory / f"tls-{name}.pem", directory / f"tls-{name}.key"
        if pem.exists() and keyp.exists():
            continue
        if ca_key is None:  # asked for only where a certificate is to be made
            ca_cert, ca_key = _ca(directory)
        end = min(end, ca_cert.not_valid_after_utc)  # never outliving its CA
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(_name(name))
                .issuer_name(ca_cert.subject).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.SubjectAlternativeName([
                    x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                    critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                # only the ground and the routers may serve: a member's certificate cannot
                # stand in for a router, nor open a listener members would take
                .add_extension(x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                    if serves(name) else [ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        pem.unlink(missing_ok=True)
        keyp.unlink(missing_ok=True)
        _write_private(keyp, _pem_key(key))
        _write_private(pem, cert.public_bytes(serialization.Encoding.PEM), 0o644)
        made += [keyp, pem]
    return made


def tls_block(directory: Path, name: str) -> dict[str, Any]:
    """Zenoh's ``transport/link/tls`` for member `name` (raises KeyFileError where one of its
    files is missing or open to others)."""
    ca, pem, key = (directory / f"{CA}.pem", directory / f"tls-{name}.pem",
                    directory / f"tls-{name}.key")
    _read(ca), _read(pem), _read_private(key)  # missing, unreadable, too open: said here
    return {"root_ca_certificate": str(ca), "enable_mtls": True,
            "listen_private_key": str(key), "listen_certificate": str(pem),
            "connect_private_key": str(key), "connect_certificate": str(pem),
            "verify_name_on_connect": False}


def hosts_of(groups: Iterable[Iterable[int]]) -> dict[str, list[int]]:
    """Certificate name → agent ids, for agent hosts that run `groups` of agents."""
    return {member_name(g): sorted(int(a) for a in g) for g in groups}


def parse_hosts(specs: Iterable[str], fleet_ids: Iterable[int]) -> list[list[int]]:
    """`--host 1,2,3` arguments: the agents of each agent host (every agent of the fleet
    not named: a host of its own, as on a companion computer). Raises ValueError."""
    fleet, groups, seen = set(fleet_ids), [], set()
    for spec in specs:
        try:
            ids = sorted({int(x) for x in spec.split(",") if x.strip()})
        except ValueError:
            raise ValueError(f"--host {spec!r}: agent ids separated by commas, e.g. 1,2,3") \
                from None
        if not ids or not set(ids) <= fleet or seen & set(ids):
            raise ValueError(f"--host {spec!r}: ids of the fleet ({sorted(fleet)}), each in "
                             "one host only")
        seen |= set(ids)
        groups.append(ids)
    return groups + [[a] for a in sorted(fleet - seen)]


def add_host_option(parser, what: str) -> None:
    """The `--host IDS` option of `gcs keys init` and `gcs router` (read by `parse_hosts`)."""
    parser.add_argument("--host", action="append", default=[], metavar="IDS",
                        help=f"{what}: the agents of one agent host of several on another "
                        "machine, e.g. 1,2,3 (repeatable; the others each run alone)")


def parse_routers(specs: Iterable[str], fleet_ids: Iterable[int]) -> dict[str, list[int]]:
    """`--router NAME=IDS` arguments (the routers that join this one, and the agents behind
    each): certificate name → agent ids. Raises ValueError."""
    fleet, out = set(fleet_ids), {}
    for spec in specs:
        name, _, ids_s = spec.partition("=")
        try:
            ids = sorted({int(x) for x in ids_s.split(",") if x.strip()})
        except ValueError:
            ids = []
        if not ids or not set(ids) <= fleet:
            raise ValueError(f"--router {spec!r}: NAME=IDS, the fleet's agents behind it, "
                             "e.g. a=1,2,3")
        out[router_name(name)] = ids
    return out


def host_chunk(ids: Iterable[int]) -> str:
    """The key chunk of a host's batches and endorsement (`agents.bus.cells.CellBook`,
    `agents.beaconseal.endorse_key`): its agents' ids, sorted, joined by '-'."""
    return "-".join(map(str, sorted(int(a) for a in ids)))


def access_control(fleet: str, namespace: str | None,
                   hosts: Mapping[str, Iterable[int]],
                   routers: Mapping[str, Iterable[int]] | None = None) -> dict[str, Any]:
    """A router's rules: `hosts`, certificate name → the agents that host runs; `routers`,
    certificate name of an agent machine's router → the agents behind it (it may put what
    the hosts among them may: their host key spaces, their agents' keys). Only the ground's
    certificate may put anything."""
    pre = f"{namespace}/fleet/{fleet}" if namespace else f"fleet/{fleet}"
    rules: list[dict[str, Any]] = [
        {"id": "ground", "messages": ["put", "delete", "declare_subscriber", "query", "reply",
                                      "declare_queryable", "liveliness_token",
                                      "declare_liveliness_subscriber", "liveliness_query"],
         "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": ["**"]},
        {"id": "hear", "messages": ["declare_subscriber", "put"], "flows": ["egress"],
         "permission": "allow", "key_exprs": ["**"]},
        {"id": "listen", "messages": ["declare_subscriber"], "flows": ["ingress"],
         "permission": "allow", "key_exprs": [f"{pre}/**"]},
    ]
    subjects = [{"id": "ground", "cert_common_names": [GROUND]}]
    policies = [{"rules": ["ground"], "subjects": ["ground"]}]
    for name, ids in hosts.items():
        rid = f"speak-{name}"
        rules.append({"id": rid, "messages": ["put"], "flows": ["ingress"],
                      "permission": "allow",
                      "key_exprs": [f"{pre}/host/{host_chunk(ids)}/**",
                                    *(f"{pre}/agent/{a}/**" for a in ids)]})
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"rules": [rid, "hear", "listen"], "subjects": [name]})
    for name, behind in (routers or {}).items():
        behind = {int(a) for a in behind}
        chunks = [host_chunk(ids) for ids in hosts.values() if set(ids) <= behind]
        rid = f"forward-{name}"
        rules.append({"id": rid, "messages": ["put"], "flows": ["ingress"],
                      "permission": "allow",
                      "key_exprs": [*(f"{pre}/host/{c}/**" for c in chunks),
                                    *(f"{pre}/agent/{a}/**" for a in sorted(behind))]})
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"rules": [rid, "hear", "listen"], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}
