"""Shared-key message authentication: an HMAC-SHA256 tag on every message the stack acts on.

DDS Security (SROS2) is not in the wheels this project installs, so without this anyone in the
ROS domain is believed. With a key file given to every node (`-p key_file:=PATH`, `dhc-launch
--key-file PATH`), each multi-array message ends with one more `layout.dim` entry whose label is
`hmac:` and the 64 hex digits of

    HMAC-SHA256(key, topic, context, every layout entry before it, the data's little-endian bytes)

The header entries carry the sender and (episode, tick, round), so the tag binds those; `topic`
is the fully resolved name (a message cannot be moved to another agent's topic or namespace);
`context` binds what the message belongs to:

- tick traffic (sensing, comm, inbox, action): `episode_context` of the announcement it belongs
  to (its `episode_key`), so a message of another announcement does not verify;
- the episode announcement: `map_context` of its map (SHA-256 of the grid), so a forged map, even
  one with the announced CRC, is never used; the map itself carries no tag;
- readiness: nothing beyond the message.

Within an episode the receivers' tick bookkeeping already drops a replayed message (an old tick
is late, the same tick a duplicate); the tag keeps anyone without the key from making a new one.
Status, result and visualisation topics are not signed: only observers read them.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import struct
from collections.abc import Sequence

import numpy as np

from dhc_msgs_py.cdr import Triple
from dhc_msgs_py.values import MessageError

TAG_PREFIX = "hmac:"
MIN_KEY_BYTES = 16
# The ROS parameter of the world and the agents (one tuple, so both declare and list it alike).
KEY_FILE = (
    "key_file",
    "",
    "shared key file: sign every message and accept only signed ones (HMAC-SHA256); '' = off",
)
_DIM = struct.Struct("<II")


class AuthError(MessageError):
    """A message without a valid tag (no key, another key, forged or altered)."""


def load_key(path: str) -> bytes:
    """The key in `path` (surrounding whitespace stripped); ValueError naming the file and the problem."""
    try:
        with open(path, "rb") as f:
            key = f.read().strip()
    except OSError as err:
        raise ValueError(f"key file {path}: {err.strerror or err}") from None
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(
            f"key file {path}: {len(key)} bytes, need at least {MIN_KEY_BYTES} "
            "(make one with: python -c 'import secrets; print(secrets.token_hex(32))' > KEY)"
        )
    return key


def from_file(path: str) -> Authenticator | None:
    """An `Authenticator` for a key file, None for '' (authentication off)."""
    return Authenticator(load_key(os.path.expanduser(path))) if path else None


def episode_context(key: int) -> bytes:
    """Context of tick traffic: the `episode_key` of its announcement."""
    return struct.pack("<I", key & 0xFFFFFFFF)


def map_context(grid: np.ndarray) -> bytes:
    """Context of an episode announcement: its map's shape and cells."""
    cells = np.ascontiguousarray(np.asarray(grid, dtype=np.uint8))
    return hashlib.sha256(struct.pack("<II", *cells.shape) + cells.tobytes()).digest()


def strip_tag(msg) -> bool:
    """Remove a tag entry from `msg` if it has one (reading needs no key: dhc-echo); True if it had one."""
    dims = list(getattr(getattr(msg, "layout", None), "dim", ()))
    if dims and isinstance(dims[-1].label, str) and dims[-1].label.startswith(TAG_PREFIX):
        msg.layout.dim = dims[:-1]
        return True
    return False


class Authenticator:
    def __init__(self, key: bytes):
        if len(key) < MIN_KEY_BYTES:
            raise ValueError(f"a key needs at least {MIN_KEY_BYTES} bytes, got {len(key)}")
        self._key = key

    def _tag(self, topic: str, context: bytes, triples: Sequence[Triple], data: np.ndarray) -> str:
        mac = hmac.new(self._key, digestmod=hashlib.sha256)
        mac.update(topic.encode() + b"\0")
        mac.update(struct.pack("<I", len(context)) + context)
        mac.update(struct.pack("<I", len(triples)))
        for label, size, stride in triples:
            mac.update(label.encode() + b"\0" + _DIM.pack(size, stride))
        values = np.ascontiguousarray(data)
        mac.update(values.astype(values.dtype.newbyteorder("<"), copy=False).tobytes())
        return mac.hexdigest()

    def signer(self, topic: str, context: bytes = b""):
        """The `sign` argument of an encoder for a message on `topic` (resolved name) in `context`."""

        def sign(triples: list[Triple], data: np.ndarray) -> Triple:
            return (TAG_PREFIX + self._tag(topic, context, triples, data), 0, 0)

        return sign

    @staticmethod
    def split(kind: str, msg) -> tuple[object, str]:
        """`msg` with its tag entry removed (in place), and the tag; AuthError if it has none."""
        dims = list(getattr(getattr(msg, "layout", None), "dim", ()))
        if not strip_tag(msg):
            raise AuthError(kind, "hmac", "no authentication tag: sent without the key")
        return msg, dims[-1].label[len(TAG_PREFIX) :]

    def check(self, kind: str, topic: str, msg, tag: str, contexts: Sequence[bytes]) -> bytes:
        """The context in which `tag` is the tag of `msg` (without its tag entry); AuthError if none.
        The data is hashed in its own type (float32 or int32, as received)."""
        triples = [(d.label, int(d.size), int(d.stride)) for d in msg.layout.dim]
        data = np.asarray(msg.data)
        for context in contexts:
            if hmac.compare_digest(self._tag(topic, context, triples, data), tag):
                return context
        raise AuthError(kind, "hmac", "tag does not verify: another key, or a forged, altered or foreign message")

    def verify(self, kind: str, topic: str, msg, contexts: Sequence[bytes] = (b"",)):
        """`msg` without its tag once the tag verifies in one of `contexts`; AuthError otherwise."""
        body, tag = self.split(kind, msg)
        self.check(kind, topic, body, tag, contexts)
        return body
