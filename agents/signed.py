"""Signed fleet commands: the command's JSON in an envelope, signed by the operator (Ed25519).

On the wire (`fleet/<fleet>/cmd`)::

    {"signed": "<the command as JSON text>", "by": "operator", "sig": "<base64, 64 bytes>"}

The signature is over the UTF-8 of the text in "signed", exactly as sent: nothing is
re-serialised to check it. The command inside carries `sent_s` (wall clock when first sent,
the same on every copy); a receiver refuses one older than MAX_AGE_S (the ground stops sending
copies after 10 s, `gcs.ground.RESEND_FOR_S`) or more than MAX_FUTURE_S ahead of its own clock,
so a recorded command cannot be played back later. Within that window a replay is a copy of a
command already answered (by id: `agents.commands`), and a motion command first sent before a
stop the agent has acted on is refused.

With security off (`bus.insecure: true`) a plain command is taken as it is, and an envelope's
command unchecked.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

MAX_AGE_S = 15.0
MAX_FUTURE_S = 1.0
SIGNER = "operator"  # the one signer of commands today (keys: agents/keys.py)


class Unsealed(Exception):
    """A command refused before its content is read: `cause` counts it (`unsigned`, `bad
    signature`, `unknown signer`, `stale`, `from the future`), the message says why."""

    def __init__(self, cause: str, reason: str, body: Any = None):
        super().__init__(reason)
        self.cause, self.reason, self.body = cause, reason, body


def seal(command: dict[str, Any], key: Ed25519PrivateKey) -> bytes:
    text = json.dumps(command, separators=(",", ":"))
    sig = base64.b64encode(key.sign(text.encode())).decode()
    return json.dumps({"signed": text, "by": SIGNER, "sig": sig}).encode()


def is_envelope(obj: Any) -> bool:
    return isinstance(obj, dict) and set(obj) == {"signed", "by", "sig"} and all(
        isinstance(obj[k], str) for k in ("signed", "by", "sig"))


def _body(text: str) -> Any:
    try:
        return json.loads(text)
    except (ValueError, RecursionError):
        return None


def unseal(obj: Any, key: Ed25519PublicKey | None) -> Any:
    """The command inside a payload's JSON (`obj`): checked against `key` (the operator's
    public key), or, with None (security off), as it is. Raises `Unsealed`."""
    if not is_envelope(obj):
        if key is None:
            return obj
        raise Unsealed("unsigned", "unsigned: this fleet takes commands signed by its operator "
                       "(gcs keys init; bus.insecure: true turns that off)", obj)
    if key is None:
        return _body(obj["signed"])
    if obj["by"] != SIGNER:
        raise Unsealed("unknown signer", f"signed by {obj['by'][:32]!r}, not the operator")
    try:
        sig = base64.b64decode(obj["sig"], validate=True)
        key.verify(sig, obj["signed"].encode())
    except (InvalidSignature, binascii.Error, ValueError):
        raise Unsealed("bad signature", "the operator's signature does not match") from None
    return _body(obj["signed"])


def check_fresh(sent_s: float | None, now_w: float) -> None:
    """A signed command's first-sent time against this clock (see the module)."""
    if sent_s is None or not math.isfinite(sent_s):
        raise Unsealed("stale", "a signed command needs sent_s (wall-clock seconds)")
    if now_w - sent_s > MAX_AGE_S:
        raise Unsealed("stale", f"sent {now_w - sent_s:.0f} s ago (more than {MAX_AGE_S:g} s)")
    if sent_s - now_w > MAX_FUTURE_S:
        raise Unsealed("from the future",
                       f"sent {sent_s - now_w:.1f} s ahead of this clock (more than "
                       f"{MAX_FUTURE_S:g} s)")
