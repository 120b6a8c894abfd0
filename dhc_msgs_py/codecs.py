"""Codecs between the stack's values and standard ROS message types, with validation.

The one description of every layout. Multi-array messages carry their header in
`layout.dim`: a header entry is a `MultiArrayDimension` whose `label` names the field
and whose `size` holds its value (`stride` 0); the body's dimensions follow, with the
usual row-major `size`/`stride`. Header values are unsigned (ids, ticks), so anything
that may be negative travels in `data`.

Layouts (type: layout.dim header ; body dims -> data):
- comm: Float32MultiArray: episode, tick, round, sender ; message D -> the D floats of the message.
- inbox: Float32MultiArray: episode, tick, round, sender x m (one `sender` entry per message, m >= 1) ;
  messages m, message D -> m x D floats, row k from the k-th sender. The relay bundles the round-r
  messages of the agents in range of one receiver into one sample. A single message in the comm
  layout is accepted on an inbox too.
- sensing: Int32MultiArray: episode, tick, agent, row, col, goal_row, goal_col (2^32-1 both: not told) ;
  window 2, row k, col k, others m, field 3
  -> 2*k*k window cells (channel 0 other agents, 1 obstacles; 0/1), then m rows (id, d_row, d_col).
- action: Int32MultiArray: episode, tick, agent ; report 5 -> action, neighbour messages skipped,
  messages received, malformed messages received (this tick), escaped (1: an escape draw, not the argmax).
- episode: Int32MultiArray: episode, max_steps, map_crc32, map_rows, map_cols, seed, comm, run ; goals n,
  field 2 -> n rows (goal row, goal col). The seed keys the agents' action-selection draws; comm is the
  index of the world's mode in `values.COMM_MODES` (0 relay, 1 direct); run is the world run's id.
- ready: Int32MultiArray: agent ; fields 7 -> episode ready for (-1: none), linked (0/1: it sees a
  peer on each of its topics), pid, key (episode_key of that announcement), the network's fingerprint,
  message length and rounds (the world refuses an agent whose messages the others cannot read).
- status: Int32MultiArray: episode, tick, max_steps, on_goal, state ; agents n, field 2 -> n rows (row, col).
- map: nav_msgs/OccupancyGrid, frame `map`, 1 m cells, cell (row, col) at x = col, y = row; 0 free, 100 obstacle.
- result: std_msgs/String, a JSON summary of an episode.

Every tick message carries episode and tick (and round), so a late message is never
used for the wrong step. Decoders check shape, size, range and finiteness (bounds in
`values`: a message value beyond `MESSAGE_LIMIT`, an agent's counter beyond what one tick
allows) and raise `MessageError` naming the field; the nodes count those per topic and
sender and drop the message. With a shared key (`dhc_msgs_py.auth`) every multi-array ends
with one more header entry, `hmac:<64 hex digits>` (size 0), which is checked and removed
before the decoder sees the message; encoders add it through their `sign` argument.

Fast path: the tick traffic (comm, inbox, sensing, action) can also travel serialized.
`encode_*_raw` write the CDR bytes of the same message directly, `cdr.parse_multiarray` reads
them into a stand-in with the message's `layout.dim` and `data`, which every decoder takes
as it takes the message. Publishers and subscriptions created with `raw=True` then skip
rclpy's conversion between Python objects and C structs, which costs more than the rest of
a message's handling. `raw_supported()` checks once that the bytes equal what rclpy's own
serializer writes (little-endian CDR), so a node can fall back to message objects if not.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Sequence

import numpy as np
from nav_msgs.msg import OccupancyGrid
from std_msgs.msg import Float32MultiArray, Int32MultiArray, MultiArrayDimension, String

from dhc_msgs_py.cdr import (
    Triple,
    body_triples,
    header_triples,
    parse_multiarray,
    serialize_multiarray,
)
from dhc_msgs_py.values import (
    COMM_MODES,
    MAX_MAP_SIDE,
    MAX_MESSAGE_DIM,
    MAX_REPORTED_MALFORMED,
    MESSAGE_LIMIT,
    STATE_NAMES,
    ActionMessage,
    CommMessage,
    EpisodeInfo,
    InboxBundle,
    MessageError,
    Ready,
    Sensing,
    Status,
)

MAP_FRAME = "map"
OCCUPIED = 100

# An encoder's optional last step: `(triples, data) -> triple` appends one more header entry (the
# message authentication tag, `dhc_msgs_py.auth`) computed over everything before it.
Signer = Callable[[list[Triple], np.ndarray], Triple]


def _signed(triples: list[Triple], data: np.ndarray, sign: Signer | None) -> list[Triple]:
    return [*triples, sign(triples, data)] if sign is not None else triples


# --------------------------------------------------------------------------- layout helpers


def _dims(triples: Sequence[Triple]) -> list[MultiArrayDimension]:
    return [MultiArrayDimension(label=lab, size=size, stride=stride) for lab, size, stride in triples]


def _header_dims(fields: Sequence[tuple[str, int]]) -> list[MultiArrayDimension]:
    return _dims(header_triples(fields))


def _body_dims(fields: Sequence[tuple[str, int]]) -> list[MultiArrayDimension]:
    return _dims(body_triples(fields))


def _read_layout(kind: str, msg, header: Sequence[str], body: Sequence[str]) -> tuple[list[int], list[int]]:
    """Header values and body sizes, checking labels in order."""
    dims = list(msg.layout.dim)
    names = [*header, *body]
    if len(dims) != len(names):
        raise MessageError(kind, "layout.dim", f"expected {len(names)} entries {names}, got {len(dims)}")
    for d, name in zip(dims, names, strict=True):
        if d.label != name:
            raise MessageError(kind, "layout.dim", f"expected label '{name}', got '{d.label}'")
    return [int(d.size) for d in dims[: len(header)]], [int(d.size) for d in dims[len(header) :]]


def _check_id(kind: str, field: str, value: int, num_agents: int | None, sender: int | None = None) -> None:
    if num_agents is not None and not 0 <= value < num_agents:
        raise MessageError(kind, field, f"agent id {value} outside 0..{num_agents - 1}", sender)


def _check_expected(kind: str, field: str, value: int, expected: int | None, sender: int | None = None) -> None:
    if expected is not None and value != expected:
        raise MessageError(kind, field, f"is {value}, expected {expected}", sender)


def _check_messages(kind: str, data: np.ndarray, sender: int | None = None) -> None:
    """Finite, and within the range a GRU state can take (`MESSAGE_LIMIT`)."""
    if not data.size:
        return
    if not np.isfinite(data).all():
        raise MessageError(kind, "data", "holds non-finite values", sender)
    peak = float(np.abs(data).max())
    if peak > MESSAGE_LIMIT:
        raise MessageError(kind, "data", f"holds a value of magnitude {peak:.3g}, beyond {MESSAGE_LIMIT}", sender)


# --------------------------------------------------------------------------- comm (agent messages)


def _comm_layout(m: CommMessage) -> tuple[list[Triple], np.ndarray]:
    vec = np.asarray(m.vector, dtype=np.float32).reshape(-1)
    header = header_triples([("episode", m.episode), ("tick", m.tick), ("round", m.round), ("sender", m.sender)])
    return header + body_triples([("message", vec.size)]), vec


def encode_comm(m: CommMessage, sign: Signer | None = None) -> Float32MultiArray:
    triples, vec = _comm_layout(m)
    msg = Float32MultiArray()
    msg.layout.dim = _dims(_signed(triples, vec, sign))
    msg.data = vec  # rclpy accepts a float32 array without a Python list in between
    return msg


def encode_comm_raw(m: CommMessage, sign: Signer | None = None) -> bytes:
    """`encode_comm` as serialized bytes (for a publisher: `publish(bytes)`)."""
    triples, vec = _comm_layout(m)
    return serialize_multiarray(_signed(triples, vec, sign), vec, np.float32)


def decode_comm(
    msg: Float32MultiArray,
    dim: int | None = None,
    num_agents: int | None = None,
    rounds: int | None = None,
    sender: int | None = None,
) -> CommMessage:
    """Validate and decode; `sender` is the id the topic implies (a message must not claim another)."""
    kind = "comm"
    (episode, tick, rnd, who), (size,) = _read_layout(kind, msg, ("episode", "tick", "round", "sender"), ("message",))
    _check_id(kind, "sender", who, num_agents)
    _check_expected(kind, "sender", who, sender, sender)
    who_ok = who if num_agents is None or who < num_agents else None
    if rounds is not None and not 1 <= rnd <= rounds:
        raise MessageError(kind, "round", f"{rnd} outside 1..{rounds}", who_ok)
    if dim is not None and size != dim:
        raise MessageError(kind, "message", f"declares length {size}, expected {dim}", who_ok)
    if not 1 <= size <= MAX_MESSAGE_DIM:
        raise MessageError(kind, "message", f"declares length {size}, outside 1..{MAX_MESSAGE_DIM}", who_ok)
    vec = np.asarray(msg.data, dtype=np.float32)
    if vec.size != size:
        raise MessageError(kind, "data", f"has {vec.size} values, layout says {size}", who_ok)
    _check_messages(kind, vec, who_ok)
    return CommMessage(episode, tick, rnd, who, vec)


def peek_sender(msg) -> int | None:
    """The `sender`/`agent` header value of a message (or its serialized bytes), if its layout has one
    (for counting garbage)."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        try:
            msg = parse_multiarray(msg, np.uint8)
        except MessageError:
            return None
    layout = getattr(msg, "layout", None)  # an OccupancyGrid or a String has none
    for d in getattr(layout, "dim", ()):
        if getattr(d, "label", None) in ("sender", "agent"):
            return int(d.size)
    return None


# --------------------------------------------------------------------------- inbox (the relay's bundles)


def _inbox_layout(b: InboxBundle) -> tuple[list[Triple], np.ndarray]:
    vectors = np.asarray(b.vectors, dtype=np.float32)
    m = len(b.senders)
    if m < 1 or vectors.ndim != 2 or vectors.shape[0] != m:
        raise ValueError(f"inbox bundle: {m} senders for vectors of shape {vectors.shape}")
    header = header_triples(
        [("episode", b.episode), ("tick", b.tick), ("round", b.round), *(("sender", s) for s in b.senders)]
    )
    return header + body_triples([("messages", m), ("message", vectors.shape[1])]), vectors.reshape(-1)


def encode_inbox(b: InboxBundle, sign: Signer | None = None) -> Float32MultiArray:
    triples, data = _inbox_layout(b)
    msg = Float32MultiArray()
    msg.layout.dim = _dims(_signed(triples, data, sign))
    msg.data = data
    return msg


def encode_inbox_raw(b: InboxBundle, sign: Signer | None = None) -> bytes:
    """`encode_inbox` as serialized bytes."""
    triples, data = _inbox_layout(b)
    return serialize_multiarray(_signed(triples, data, sign), data, np.float32)


def decode_inbox(
    msg: Float32MultiArray,
    dim: int | None = None,
    num_agents: int | None = None,
    rounds: int | None = None,
    receiver: int | None = None,
) -> list[CommMessage]:
    """Validate and decode a bundle (or one message in the comm layout) into its messages.

    `receiver`: the inbox's owner, which must not appear as a sender."""
    kind = "inbox"
    dims = list(msg.layout.dim)
    if dims and dims[-1].label == "message" and not (len(dims) >= 2 and dims[-2].label == "messages"):
        out = [decode_comm(msg, dim, num_agents, rounds)]
    else:
        fixed = ("episode", "tick", "round")
        if len(dims) < 6 or [d.label for d in dims[:3]] != list(fixed):
            raise MessageError(kind, "layout.dim", f"expected {list(fixed)}, 'sender' x m, 'messages', 'message'")
        senders = [d for d in dims[3:-2]]
        if any(d.label != "sender" for d in senders) or [d.label for d in dims[-2:]] != ["messages", "message"]:
            raise MessageError(kind, "layout.dim", "expected 'sender' x m, then 'messages', 'message'")
        episode, tick, rnd = (int(d.size) for d in dims[:3])
        ids = [int(d.size) for d in senders]
        m, size = int(dims[-2].size), int(dims[-1].size)
        for who in ids:
            _check_id(kind, "sender", who, num_agents)
        if m != len(ids) or len(set(ids)) != len(ids):
            raise MessageError(kind, "sender", f"{len(ids)} sender entries {ids} for {m} messages (distinct ids)")
        if rounds is not None and not 1 <= rnd <= rounds:
            raise MessageError(kind, "round", f"{rnd} outside 1..{rounds}")
        if dim is not None and size != dim:
            raise MessageError(kind, "message", f"declares length {size}, expected {dim}")
        if not 1 <= size <= MAX_MESSAGE_DIM:
            raise MessageError(kind, "message", f"declares length {size}, outside 1..{MAX_MESSAGE_DIM}")
        data = np.asarray(msg.data, dtype=np.float32)
        if data.size != m * size:
            raise MessageError(kind, "data", f"has {data.size} values, layout says {m} x {size}")
        _check_messages(kind, data)
        vectors = data.reshape(m, size)
        out = [CommMessage(episode, tick, rnd, who, vectors[k]) for k, who in enumerate(ids)]
    if receiver is not None and any(c.sender == receiver for c in out):
        raise MessageError(kind, "sender", "is this agent itself", receiver)
    return out


# --------------------------------------------------------------------------- sensing


NO_GOAL = 2**32 - 1  # a sensing's goal_row and goal_col when it does not say the goal (header sizes are uint32)


def _sensing_layout(s: Sensing) -> tuple[list[Triple], np.ndarray]:
    window = np.asarray(s.window).astype(np.int32)
    c, k, k2 = window.shape
    others = np.asarray(s.others, dtype=np.int32).reshape(-1, 3)
    goal = (NO_GOAL, NO_GOAL) if s.goal is None else (int(s.goal[0]), int(s.goal[1]))
    header = [
        ("episode", s.episode),
        ("tick", s.tick),
        ("agent", s.agent),
        ("row", s.position[0]),
        ("col", s.position[1]),
        ("goal_row", goal[0]),
        ("goal_col", goal[1]),
    ]
    triples = [
        *header_triples(header),
        *body_triples([("window", c), ("row", k), ("col", k2)]),
        *body_triples([("others", len(others)), ("field", 3)]),
    ]
    return triples, np.concatenate([window.reshape(-1), others.reshape(-1)]).astype(np.int32)


def encode_sensing(s: Sensing, sign: Signer | None = None) -> Int32MultiArray:
    triples, data = _sensing_layout(s)
    msg = Int32MultiArray()
    msg.layout.dim = _dims(_signed(triples, data, sign))
    msg.data = data
    return msg


def encode_sensing_raw(s: Sensing, sign: Signer | None = None) -> bytes:
    """`encode_sensing` as serialized bytes."""
    triples, data = _sensing_layout(s)
    return serialize_multiarray(_signed(triples, data, sign), data, np.int32)


# Many parameters on purpose: each bound the receiver knows is one optional check.
def decode_sensing(  # noqa: PLR0913, PLR0917
    msg: Int32MultiArray,
    agent: int | None = None,
    num_agents: int | None = None,
    window: int | None = None,
    radius: int | None = None,
    map_shape: tuple[int, int] | None = None,
) -> Sensing:
    """Validate and decode. `radius` bounds the others' relative positions (Chebyshev)."""
    kind = "sensing"
    (episode, tick, who, row, col, goal_row, goal_col), (c, k, k2, m, f) = _read_layout(
        kind,
        msg,
        ("episode", "tick", "agent", "row", "col", "goal_row", "goal_col"),
        ("window", "row", "col", "others", "field"),
    )
    _check_expected(kind, "agent", who, agent)
    _check_id(kind, "agent", who, num_agents)
    if c != 2 or k != k2 or (window is not None and k != window):
        raise MessageError(kind, "window", f"shape ({c}, {k}, {k2}), expected (2, {window or 'k'}, {window or 'k'})")
    if f != 3:
        raise MessageError(kind, "field", f"others rows have {f} fields, expected 3 (id, d_row, d_col)")
    if map_shape is not None and not (row < map_shape[0] and col < map_shape[1]):
        raise MessageError(kind, "row/col", f"position ({row}, {col}) is off the {map_shape[0]}x{map_shape[1]} map")
    goal = None if (goal_row, goal_col) == (NO_GOAL, NO_GOAL) else np.array([goal_row, goal_col], dtype=np.int64)
    if goal is not None and map_shape is not None and not (goal_row < map_shape[0] and goal_col < map_shape[1]):
        where = f"goal ({goal_row}, {goal_col})"
        raise MessageError(kind, "goal_row/goal_col", f"{where} is off the {map_shape[0]}x{map_shape[1]} map")
    data = np.asarray(msg.data, dtype=np.int64)
    n_win = c * k * k
    if data.size != n_win + 3 * m:
        raise MessageError(kind, "data", f"has {data.size} values, layout says {n_win} + 3*{m}")
    win = data[:n_win].reshape(c, k, k)
    if n_win and (win.min() < 0 or win.max() > 1):
        raise MessageError(kind, "window", "cells must be 0 or 1")
    others = data[n_win:].reshape(m, 3)
    seen = set()
    for aid, dr, dc in others.tolist():
        if aid == who or aid in seen:
            raise MessageError(kind, "others", f"agent id {aid} is the receiver itself or repeated")
        _check_id(kind, "others", aid, num_agents)
        if aid < 0:
            raise MessageError(kind, "others", f"negative agent id {aid}")
        if radius is not None and max(abs(dr), abs(dc)) > radius:
            raise MessageError(kind, "others", f"agent {aid} at ({dr}, {dc}) is beyond the sensing radius {radius}")
        seen.add(aid)
    return Sensing(
        episode,
        tick,
        who,
        np.array([row, col], dtype=np.int64),
        win.astype(np.uint8),
        [tuple(o) for o in others.tolist()],
        goal,
    )


# --------------------------------------------------------------------------- action (+ the agent's per-tick report)


def _action_layout(a: ActionMessage) -> tuple[list[Triple], list[int]]:
    triples = header_triples([("episode", a.episode), ("tick", a.tick), ("agent", a.agent)]) + body_triples(
        [("report", 5)]
    )
    return triples, [int(a.action), int(a.skipped), int(a.received), int(a.malformed), int(a.escaped)]


def encode_action(a: ActionMessage, sign: Signer | None = None) -> Int32MultiArray:
    triples, data = _action_layout(a)
    msg = Int32MultiArray()
    msg.layout.dim = _dims(_signed(triples, np.asarray(data, dtype=np.int32), sign))
    msg.data = data
    return msg


def encode_action_raw(a: ActionMessage, sign: Signer | None = None) -> bytes:
    """`encode_action` as serialized bytes."""
    triples, data = _action_layout(a)
    values = np.asarray(data, dtype=np.int32)
    return serialize_multiarray(_signed(triples, values, sign), values, np.int32)


def decode_action(
    msg: Int32MultiArray,
    agent: int | None = None,
    num_actions: int = 5,
    num_agents: int | None = None,
    rounds: int | None = None,
) -> ActionMessage:
    """Validate and decode. With `num_agents` and `rounds` the agent's counters are range-checked too: in one
    tick it can skip at most each other agent once per round, and receive those messages plus its sensing."""
    kind = "action"
    (episode, tick, who), (size,) = _read_layout(kind, msg, ("episode", "tick", "agent"), ("report",))
    _check_expected(kind, "agent", who, agent, agent)
    data = list(msg.data)
    if size != 5 or len(data) != 5:
        raise MessageError(kind, "report", f"expected 5 values, layout {size}, data {len(data)}", agent)
    act, skipped, received, malformed, escaped = (int(v) for v in data)
    if not 0 <= act < num_actions:
        raise MessageError(kind, "action", f"{act} outside 0..{num_actions - 1}", agent)
    if min(skipped, received, malformed) < 0:
        raise MessageError(kind, "report", f"negative counter in {data[1:4]}", agent)
    if num_agents is not None and rounds is not None:
        most = rounds * (num_agents - 1)
        if skipped > most or received > most + 1:
            raise MessageError(
                kind, "report", f"skipped {skipped}, received {received}: beyond {most} / {most + 1} a tick", agent
            )
    if malformed > MAX_REPORTED_MALFORMED:
        raise MessageError(kind, "report", f"malformed {malformed} beyond {MAX_REPORTED_MALFORMED}", agent)
    if escaped not in (0, 1):
        raise MessageError(kind, "report", f"escaped must be 0 or 1, got {escaped}", agent)
    return ActionMessage(episode, tick, who, act, skipped, received, malformed, escaped)


# --------------------------------------------------------------------------- episode announcement


def encode_episode(info: EpisodeInfo, sign: Signer | None = None) -> Int32MultiArray:
    goals = np.asarray(info.goals, dtype=np.int32).reshape(-1, 2)
    triples = header_triples(
        [
            ("episode", info.episode),
            ("max_steps", info.max_steps),
            ("map_crc32", info.map_crc32),
            ("map_rows", info.map_shape[0]),
            ("map_cols", info.map_shape[1]),
            ("seed", info.seed),
            ("comm", COMM_MODES.index(info.comm)),
            ("run", info.run),
        ]
    ) + body_triples([("goals", len(goals)), ("field", 2)])
    msg = Int32MultiArray()
    msg.layout.dim = _dims(_signed(triples, goals.reshape(-1), sign))
    msg.data = goals.reshape(-1)
    return msg


def decode_episode(msg: Int32MultiArray) -> EpisodeInfo:
    kind = "episode"
    (episode, max_steps, crc, rows, cols, seed, comm, run), (n, f) = _read_layout(
        kind,
        msg,
        ("episode", "max_steps", "map_crc32", "map_rows", "map_cols", "seed", "comm", "run"),
        ("goals", "field"),
    )
    if comm >= len(COMM_MODES):
        raise MessageError(kind, "comm", f"is {comm}, expected one of 0..{len(COMM_MODES) - 1} ({COMM_MODES})")
    if f != 2 or n < 1:
        raise MessageError(kind, "goals", f"shape ({n}, {f}), expected (n >= 1, 2)")
    if not (1 <= rows <= MAX_MAP_SIDE and 1 <= cols <= MAX_MAP_SIDE):
        raise MessageError(kind, "map_rows/map_cols", f"{rows}x{cols}, sides must be in 1..{MAX_MAP_SIDE}")
    if max_steps < 1:
        raise MessageError(kind, "max_steps", f"{max_steps}, expected >= 1")
    data = np.asarray(msg.data, dtype=np.int64)
    if data.size != 2 * n:
        raise MessageError(kind, "data", f"has {data.size} values, expected {2 * n}")
    goals = data.reshape(n, 2)
    if (goals < 0).any() or (goals[:, 0] >= rows).any() or (goals[:, 1] >= cols).any():
        raise MessageError(kind, "goals", f"a goal is off the {rows}x{cols} map")
    if len(np.unique(goals[:, 0] * cols + goals[:, 1])) != n:
        raise MessageError(kind, "goals", "two agents share a goal")
    return EpisodeInfo(episode, max_steps, crc, (rows, cols), goals, seed, COMM_MODES[comm], run)


# --------------------------------------------------------------------------- readiness


READY_FIELDS = ("episode", "linked", "pid", "key", "fingerprint", "message_dim", "rounds")


def encode_ready(r: Ready, sign: Signer | None = None) -> Int32MultiArray:
    triples = header_triples([("agent", r.agent)]) + body_triples([("fields", len(READY_FIELDS))])
    data = np.array(
        [r.episode, int(bool(r.linked)), r.pid, r.key, r.fingerprint, r.message_dim, r.rounds], dtype=np.int32
    )
    msg = Int32MultiArray()
    msg.layout.dim = _dims(_signed(triples, data, sign))
    msg.data = data.tolist()
    return msg


def decode_ready(msg: Int32MultiArray, num_agents: int | None = None) -> Ready:
    kind = "ready"
    (agent,), (size,) = _read_layout(kind, msg, ("agent",), ("fields",))
    _check_id(kind, "agent", agent, num_agents)
    data = [int(v) for v in msg.data]
    n = len(READY_FIELDS)
    if size != n or len(data) != n:
        raise MessageError(kind, "fields", f"expected {n} values {READY_FIELDS}, got {len(data)}", agent)
    episode, linked, pid, key, fingerprint, message_dim, rounds = data
    if linked not in (0, 1) or episode < -1 or min(pid, key, fingerprint) < 0:
        raise MessageError(kind, "fields", f"bad values {dict(zip(READY_FIELDS, data, strict=True))}", agent)
    if not (1 <= message_dim <= MAX_MESSAGE_DIM and rounds >= 1):
        raise MessageError(kind, "message_dim/rounds", f"{message_dim} / {rounds}: not a network's", agent)
    return Ready(agent, episode, bool(linked), pid, key, fingerprint, message_dim, rounds)


# --------------------------------------------------------------------------- status


def encode_status(s: Status) -> Int32MultiArray:
    pos = np.asarray(s.positions, dtype=np.int32).reshape(-1, 2)
    msg = Int32MultiArray()
    msg.layout.dim = _header_dims(
        [
            ("episode", s.episode),
            ("tick", s.tick),
            ("max_steps", s.max_steps),
            ("on_goal", s.on_goal),
            ("state", s.state),
        ]
    ) + _body_dims([("agents", len(pos)), ("field", 2)])
    msg.data = pos.reshape(-1)
    return msg


def decode_status(msg: Int32MultiArray) -> Status:
    kind = "status"
    (episode, tick, max_steps, on_goal, state), (n, f) = _read_layout(
        kind, msg, ("episode", "tick", "max_steps", "on_goal", "state"), ("agents", "field")
    )
    data = np.asarray(msg.data, dtype=np.int64)
    if f != 2 or data.size != 2 * n:
        raise MessageError(kind, "data", f"has {data.size} values, expected {n} x 2")
    if state >= len(STATE_NAMES):
        raise MessageError(kind, "state", f"{state} unknown")
    if on_goal > n or (data < 0).any():
        raise MessageError(kind, "data", f"{on_goal} of {n} agents on goal, or a negative position")
    return Status(episode, tick, max_steps, on_goal, state, data.reshape(n, 2))


# --------------------------------------------------------------------------- map


def encode_map(grid: np.ndarray, stamp=None) -> OccupancyGrid:
    """OccupancyGrid in frame `map`: cell (row, col) at x = col, y = row, 1 m cells."""
    grid = np.asarray(grid, dtype=np.uint8)
    msg = OccupancyGrid()
    msg.header.frame_id = MAP_FRAME
    if stamp is not None:
        msg.header.stamp = stamp
    msg.info.resolution = 1.0
    msg.info.height, msg.info.width = (int(v) for v in grid.shape)
    msg.info.origin.orientation.w = 1.0
    msg.data = (grid.reshape(-1).astype(np.int8) * OCCUPIED).tolist()
    return msg


def decode_map(msg: OccupancyGrid) -> np.ndarray:
    """`(H, W)` uint8, 1 = obstacle. Unknown cells (-1) are refused: the world knows its map."""
    kind = "map"
    h, w = int(msg.info.height), int(msg.info.width)
    if not (1 <= h <= MAX_MAP_SIDE and 1 <= w <= MAX_MAP_SIDE):
        raise MessageError(kind, "info", f"{h}x{w} cells, sides must be in 1..{MAX_MAP_SIDE}")
    data = np.asarray(msg.data, dtype=np.int64)
    if data.size != h * w:
        raise MessageError(kind, "data", f"has {data.size} cells, info says {h}x{w}")
    if not np.isin(data, (0, OCCUPIED)).all():
        raise MessageError(kind, "data", f"cells must be 0 (free) or {OCCUPIED} (obstacle)")
    return (data.reshape(h, w) == OCCUPIED).astype(np.uint8)


# --------------------------------------------------------------------------- result


def encode_result(summary: dict) -> String:
    return String(data=json.dumps(summary, sort_keys=True))


def decode_result(msg: String) -> dict:
    try:
        value = json.loads(msg.data)
    except json.JSONDecodeError as exc:
        raise MessageError("result", "data", f"not JSON ({exc})") from None
    if not isinstance(value, dict):
        raise MessageError("result", "data", "expected a JSON object")
    return value


# --------------------------------------------------------------------------- serialized (CDR) fast path


def _same_multiarray(a, b) -> bool:
    dims_a = [(d.label, int(d.size), int(d.stride)) for d in a.layout.dim]
    dims_b = [(d.label, int(d.size), int(d.stride)) for d in b.layout.dim]
    return dims_a == dims_b and np.array_equal(np.asarray(a.data), np.asarray(b.data))


@functools.cache
def raw_supported() -> bool:
    """Whether this middleware's serialized multi-arrays are the CDR that `serialize_multiarray` writes and
    `parse_multiarray` reads (both ways; padding bytes may differ, they carry nothing)."""
    from rclpy.serialization import deserialize_message, serialize_message

    comm = encode_comm(CommMessage(1, 2, 1, 3, np.array([0.5, -1.0, 3.25], dtype=np.float32)))
    sensing = encode_sensing(Sensing(1, 2, 3, np.array([4, 5]), np.ones((2, 3, 3), np.uint8), [(0, -1, 2)]))
    try:
        for msg, cls, dtype in ((comm, Float32MultiArray, np.float32), (sensing, Int32MultiArray, np.int32)):
            triples = [(d.label, d.size, d.stride) for d in msg.layout.dim]
            ours = serialize_multiarray(triples, np.asarray(msg.data), dtype)
            if not _same_multiarray(deserialize_message(ours, cls), msg):
                return False
            if not _same_multiarray(parse_multiarray(serialize_message(msg), dtype), msg):
                return False
    except Exception:
        return False
    return True
