"""Fleet keys and signed commands (`agents.keys`, `agents.signed`, the intake with security on):
only the operator's fresh commands are taken; every other one is refused by its cause."""

from __future__ import annotations

import base64
import json
import os
import stat
import subprocess
import sys
import time

import pytest
from conftest import CONFIGS, ROOT
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from test_host import CFG, FakeLink, MemBus

from agents.intake import CommandIntake, FleetCommand, Refusal
from agents.keys import KeyFileError, init_keys, load_mavlink_key, load_private, load_public
from agents.runtime import AgentRuntime
from agents.signed import MAX_AGE_S, seal
from agents.wire import Lifecycle


def test_keys_are_made_once_private_and_refused_when_open(tmp_path) -> None:
    d = tmp_path / "keys"
    made = init_keys(d, [1, 2])
    assert sorted(p.name for p in made) == ["operator.key", "operator.pub",
                                            "vehicle-1.mavlink", "vehicle-2.mavlink"]
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for p in made:
        assert stat.S_IMODE(p.stat().st_mode) == (0o644 if p.suffix == ".pub" else 0o600), p
    before = {p.name: p.read_bytes() for p in made}
    assert init_keys(d, [1, 2, 3]) == [d / "vehicle-3.mavlink"]  # none replaced
    assert {p: (d / p).read_bytes() for p in before} == before
    key = load_private(d / "operator.key")
    assert load_public(d / "operator.pub").public_bytes_raw() == \
        key.public_key().public_bytes_raw()
    assert len(load_mavlink_key(d, 1)) == 32 and load_mavlink_key(d, 1) != load_mavlink_key(d, 2)
    os.chmod(d / "operator.key", 0o644)
    with pytest.raises(KeyFileError, match="readable by others"):
        load_private(d / "operator.key")
    os.chmod(d / "operator.pub", 0o664)  # the trust anchor: whoever writes it commands
    with pytest.raises(KeyFileError, match="writable by others"):
        load_public(d / "operator.pub")
    mine = tmp_path / "mine"  # a directory of the user's own is left as it is
    mine.mkdir(mode=0o755)
    os.chmod(mine, 0o755)
    init_keys(mine, [1])
    assert stat.S_IMODE(mine.stat().st_mode) == 0o755
    with pytest.raises(KeyFileError, match="missing"):
        load_mavlink_key(d, 9)
    (d / "vehicle-2.mavlink").write_text("abcd\n")
    with pytest.raises(KeyFileError, match="64 hex digits"):
        load_mavlink_key(d, 2)


def test_only_the_operators_fresh_commands_are_taken() -> None:
    op, other = Ed25519PrivateKey.generate(), Ed25519PrivateKey.generate()
    intake = CommandIntake(op.public_key())
    now = 1_000_000.0

    clock = iter(range(1000))  # a second between payloads: every bucket full again

    def take(payload: bytes, at: float = now):
        return intake.take(payload, float(next(clock)), at)

    good = {"cmd": "hold", "id": "h1", "sent_s": now - 1.0}
    assert take(seal(good, op)) == FleetCommand(cmd="hold", id="h1", sent_s=now - 1.0)
    env = json.loads(seal(good, op))
    tampered = dict(env, signed=env["signed"].replace("hold", "land"))
    flipped = dict(env, sig=base64.b64encode(bytes(64)).decode())
    cases = {
        "unsigned": json.dumps(good).encode(),
        "bad signature": [seal(good, other), json.dumps(tampered).encode(),
                          json.dumps(flipped).encode(),
                          json.dumps(dict(env, sig="not base64!")).encode()],
        "unknown signer": json.dumps(dict(env, by="agent-3")).encode(),
        "stale": [seal({**good, "sent_s": now - MAX_AGE_S - 1}, op),
                  seal({"cmd": "hold", "id": "h2"}, op)],  # no sent_s: cannot be aged
        "from the future": seal({**good, "sent_s": now + 5.0}, op),
        "malformed": [seal({"cmd": "hold", "id": "h3", "sent_s": now, "agents": 5}, op),
                      b"{not json"],
    }
    for cause, payloads in cases.items():
        for p in payloads if isinstance(payloads, list) else [payloads]:
            before = intake.causes[cause]
            r = take(p)
            assert not isinstance(r, FleetCommand), (cause, p)
            assert intake.causes[cause] == before + 1, (cause, dict(intake.causes), p)
    # an unsigned command with an id is answered (why it was refused); a forged one is not read
    r = take(json.dumps({**good, "id": "u1"}).encode(), now + 0.2)
    assert isinstance(r, Refusal) and r.reason.startswith("unsigned")
    assert (r.id, r.of) == (None, "u1")  # what anyone can write answers no id of the operator
    assert take(seal({**good, "id": "f1"}, other), now + 0.4) is None


def test_a_copy_that_fails_a_check_never_stands_for_the_genuine_command() -> None:
    """Review of issue 16: an unsigned copy of the id the operator sends, written first by
    anyone on the bus, was answered and remembered under that id, so the operator's signed
    command was answered with the forgery's refusal and never acted on; and the refusals
    filled the memory of ids acted on, so a captured signed command could be played back and
    acted on again while still fresh. A command refused as from the future is taken once
    inside the window."""
    op = Ed25519PrivateKey.generate()
    intake = CommandIntake(op.public_key())
    a = AgentRuntime(CFG, 1, MemBus(), FakeLink(CFG.agents[0].start_enu_m))
    a.state = Lifecycle.FORMATION
    asked: list[str] = []  # what the vehicle was told
    a.link.hold, a.link.land = (lambda: asked.append("hold")), (lambda: asked.append("land"))
    acks: list[dict] = []
    a.bus.publish_ack = acks.append
    now, clock = time.time(), iter(range(10_000))

    def deliver(payload: bytes, at: float = now) -> None:
        item = intake.take(payload, float(next(clock)), at)  # a second apart: buckets full
        if item is not None:
            a._on_command(item, at)

    hold = {"cmd": "hold", "id": "h1", "sent_s": now}
    deliver(json.dumps(hold).encode())  # the forger's, first
    assert a.state is Lifecycle.FORMATION
    assert acks[-1]["id"] is None and acks[-1]["of"] == "h1" and not acks[-1]["ok"]
    deliver(seal(hold, op))
    assert a.state is Lifecycle.HOLD
    genuine = acks[-1]
    assert genuine["id"] == "h1" and genuine["ok"], genuine
    for k in range(300):  # refusals with ids of their own: none is remembered
        deliver(json.dumps({"cmd": "takeoff", "id": f"u{k}", "sent_s": now}).encode())
    assert list(a.answered) == ["h1"]
    deliver(seal(hold, op), now + 10.0)  # the operator's own copy, played back: answered again
    assert acks[-1] == genuine and a.state is Lifecycle.HOLD
    land = {"cmd": "land", "id": "l1", "sent_s": now + 3.0}
    deliver(seal(land, op))
    assert a.state is Lifecycle.HOLD and "ahead" in acks[-1]["reason"], acks[-1]
    deliver(seal(land, op), now + 3.0)
    assert acks[-1]["id"] == "l1" and acks[-1]["ok"], acks[-1]
    assert asked == ["hold", "land"], asked


def test_security_off_takes_plain_commands() -> None:
    intake = CommandIntake(None)
    assert take_ok(intake, json.dumps({"cmd": "land", "id": "a"}).encode())
    assert take_ok(intake, seal({"cmd": "land", "id": "b"}, Ed25519PrivateKey.generate()))


def take_ok(intake: CommandIntake, payload: bytes) -> bool:
    return isinstance(intake.take(payload, 0.0, time.time()), FleetCommand)


def test_gcs_keys_init_makes_the_keys_the_fleet_file_names(tmp_path) -> None:
    cfg = tmp_path / "fleet.yaml"
    cfg.write_text((CONFIGS / "triangle_live.yaml").read_text() +
                   "\nsecurity: {keys_dir: my-keys}\n")
    run = [sys.executable, "-m", "gcs", "keys", "init", str(cfg)]
    first = subprocess.run(run, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert first.returncode == 0, first.stderr
    d = tmp_path / "my-keys"  # relative to the fleet file, not to where gcs ran
    assert sorted(p.name for p in d.iterdir()) == [
        *(f"agent-{i}.{e}" for i in (1, 2, 3) for e in ("key", "pub")),
        "operator.key", "operator.pub",
        # the bus's TLS (a launch's default): the CA, the ground's and each agent's certificate
        *(f"tls-{m}.{e}" for m in ("agent-1", "agent-2", "agent-3", "ca", "ground")
          for e in ("key", "pem")),
        "vehicle-1.mavlink", "vehicle-2.mavlink", "vehicle-3.mavlink"]
    again = subprocess.run(run, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and "none replaced" in again.stderr
