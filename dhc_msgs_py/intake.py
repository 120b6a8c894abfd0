"""Guarded subscription callbacks: a message a node cannot use is counted and dropped, never raised.

An exception out of an rclpy callback ends the executor's spin and with it the node: one bad
message on a latched topic would kill every node that subscribes, now and when it starts later.
`Intake.guard` wraps a node's handler so that any error handling a message (a `MessageError`
of a decoder, an `AuthError`, or anything unforeseen) is counted per (topic, sender), reported
to the node (`on_drop`) and logged once per topic and sender, with the traceback when the error
was not a `MessageError`. Only the shutdown of the node's context passes through.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable

import numpy as np

from dhc_msgs_py import codecs
from dhc_msgs_py.auth import TAG_PREFIX
from dhc_msgs_py.cdr import parse_multiarray
from dhc_msgs_py.values import MessageError


class Intake:
    def __init__(self, node, on_drop: Callable[[str, int | None, Exception], None]):
        self.node = node
        self.on_drop = on_drop
        self.dropped: dict[tuple[str, int | None], int] = {}  # (topic, claimed sender) -> messages dropped

    def guard(self, topic: str, handler: Callable[[object], None]) -> Callable[[object], None]:
        def callback(msg) -> None:
            try:
                handler(msg)
            except Exception as err:
                if not self.node.context.ok():
                    raise  # shutting down: the spin loop ends as it would without the guard
                self.drop(topic, msg, err)

        return callback

    def subscribe(self, msg_type, topic: str, handler: Callable[[object], None], qos_profile, **kwargs):
        """The node's subscription to `topic` with `handler` guarded under that same topic name."""
        return self.node.create_subscription(msg_type, topic, self.guard(topic, handler), qos_profile, **kwargs)

    def drop(self, topic: str, msg, err: Exception) -> None:
        sender = err.sender if isinstance(err, MessageError) else None
        if sender is None:
            try:
                sender = codecs.peek_sender(msg)
            except Exception:
                sender = None
        key = (topic, sender)
        first = key not in self.dropped
        self.dropped[key] = self.dropped.get(key, 0) + 1
        self.on_drop(topic, sender, err)
        if first:  # once per topic and sender: a flood must not flood the log
            who = f" (sender {sender})" if sender is not None else ""
            if isinstance(err, MessageError):
                what = str(err) + (" (it is signed: give this node the run's key_file)" if _signed(msg) else "")
            else:
                what = f"could not handle it: {type(err).__name__}: {err}\n{traceback.format_exc()}"
            self.node.get_logger().warning(
                f"dropped a message on {topic}{who}: {what} (further ones from it are counted silently)"
            )


def _signed(msg) -> bool:
    """Whether a message (or its serialized bytes) ends with an authentication tag entry."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        try:
            msg = parse_multiarray(msg, np.uint8)
        except MessageError:
            return False
    dims = getattr(getattr(msg, "layout", None), "dim", None)
    return bool(dims) and str(getattr(dims[-1], "label", "")).startswith(TAG_PREFIX)
