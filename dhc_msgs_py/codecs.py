"""Codecs between the stack's values and standard ROS message types, with validation.

The one description of every layout. Multi-array messages carry their header in
`layout.dim`: a header entry is a `MultiArrayDimension` whose `label` names the field
and whose `size` holds its value (`stride` 0); the body's dimensions follow, with the
usual row-major `size`/`stride`. Header values are unsigned (ids, ticks), so anything
that may be negative travels in `data`.

Layouts (type: layout.dim header ; body dims -> data):
- comm, inbox: Float32MultiArray: episode, tick, round, sender ; message D -> the D floats of the message.
- sensing: Int32MultiArray: episode, tick, agent, row, col ; window 2, row k, col k, others m, field 3
  -> 2*k*k window cells (channel 0 other agents, 1 obstacles; 0/1), then m rows (id, d_row, d_col).
- action: Int32MultiArray: episode, tick, agent ; report 4 -> action, neighbour messages skipped,
  messages received, malformed messages received (this tick).
- episode: Int32MultiArray: episode, max_steps, map_crc32, map_rows, map_cols ; goals n, field 2
  -> n rows (goal row, goal col).
- ready: Int32MultiArray: agent ; fields 3 -> episode ready for (-1: none), linked (0/1: it sees a
  peer on each of its topics), pid.
- status: Int32MultiArray: episode, tick, max_steps, on_goal, state ; agents n, field 2 -> n rows (row, col).
- map: nav_msgs/OccupancyGrid, frame `map`, 1 m cells, cell (row, col) at x = col, y = row; 0 free, 100 obstacle.
- result: std_msgs/String, a JSON summary of an episode.

Every tick message carries episode and tick (and round), so a late message is never
used for the wrong step. Decoders raise `MessageError` naming the field; the nodes
count those and drop the message.
"""

from __future__ import annotations

import dataclasses
import json
import zlib
from collections.abc import Sequence

import numpy as np
from nav_msgs.msg import OccupancyGrid
from std_msgs.msg import Float32MultiArray, Int32MultiArray, MultiArrayDimension, String

MAP_FRAME = "map"
OCCUPIED = 100
UINT32_MAX = 2**32 - 1

# Status states.
STATE_JOINING = 0  # waiting for every agent to be ready for this episode
STATE_RUNNING = 1
STATE_EPISODE_DONE = 2
STATE_ALL_DONE = 3
STATE_NAMES = ("joining", "running", "episode done", "all done")


class MessageError(ValueError):
    """A message that cannot be used; `field` names what is wrong, `sender` is known or None."""

    def __init__(self, kind: str, field: str, problem: str, sender: int | None = None):
        self.kind = kind
        self.field = field
        self.sender = sender
        who = f" from agent {sender}" if sender is not None else ""
        super().__init__(f"{kind} message{who}: field '{field}': {problem}")


# --------------------------------------------------------------------------- layout helpers


def _header_dims(fields: Sequence[tuple[str, int]]) -> list[MultiArrayDimension]:
    dims = []
    for label, value in fields:
        if not 0 <= int(value) <= UINT32_MAX:
            raise ValueError(f"header field '{label}' must fit in uint32, got {value}")
        dims.append(MultiArrayDimension(label=label, size=int(value), stride=0))
    return dims


def _body_dims(fields: Sequence[tuple[str, int]]) -> list[MultiArrayDimension]:
    sizes = [int(s) for _, s in fields]
    strides = [int(np.prod(sizes[i:])) for i in range(len(sizes))]
    return [
        MultiArrayDimension(label=lab, size=s, stride=st)
        for (lab, _), s, st in zip(fields, sizes, strides, strict=True)
    ]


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


# --------------------------------------------------------------------------- comm (agent messages)


@dataclasses.dataclass
class CommMessage:
    """One agent's message of one communication round (round 1 carries e, round 2 carries e')."""

    episode: int
    tick: int
    round: int
    sender: int
    vector: np.ndarray  # (D,) float32


def encode_comm(m: CommMessage) -> Float32MultiArray:
    vec = np.asarray(m.vector, dtype=np.float32).reshape(-1)
    msg = Float32MultiArray()
    msg.layout.dim = _header_dims(
        [("episode", m.episode), ("tick", m.tick), ("round", m.round), ("sender", m.sender)]
    ) + _body_dims([("message", vec.size)])
    msg.data = vec  # rclpy accepts a float32 array without a Python list in between
    return msg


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
    vec = np.asarray(msg.data, dtype=np.float32)
    if vec.size != size:
        raise MessageError(kind, "data", f"has {vec.size} values, layout says {size}", who_ok)
    if not np.isfinite(vec).all():
        raise MessageError(kind, "data", "holds non-finite values", who_ok)
    return CommMessage(episode, tick, rnd, who, vec)


def peek_sender(msg) -> int | None:
    """The `sender`/`agent` header value of a message, if its layout has one (for counting garbage)."""
    for d in msg.layout.dim:
        if d.label in ("sender", "agent"):
            return int(d.size)
    return None


# --------------------------------------------------------------------------- sensing


@dataclasses.dataclass
class Sensing:
    """What the world tells one agent at a tick: its own window and the agents near it."""

    episode: int
    tick: int
    agent: int
    position: np.ndarray  # (2,) int64 (row, col)
    window: np.ndarray  # (2, k, k) uint8: channel 0 other agents, 1 obstacles
    others: list[tuple[int, int, int]]  # (id, d_row, d_col) within Chebyshev sensing radius


def encode_sensing(s: Sensing) -> Int32MultiArray:
    window = np.asarray(s.window).astype(np.int32)
    c, k, k2 = window.shape
    others = np.asarray(s.others, dtype=np.int32).reshape(-1, 3)
    msg = Int32MultiArray()
    header = [
        ("episode", s.episode),
        ("tick", s.tick),
        ("agent", s.agent),
        ("row", s.position[0]),
        ("col", s.position[1]),
    ]
    msg.layout.dim = [
        *_header_dims(header),
        *_body_dims([("window", c), ("row", k), ("col", k2)]),
        *_body_dims([("others", len(others)), ("field", 3)]),
    ]
    msg.data = np.concatenate([window.reshape(-1), others.reshape(-1)]).astype(np.int32)
    return msg


def decode_sensing(
    msg: Int32MultiArray,
    agent: int | None = None,
    num_agents: int | None = None,
    window: int | None = None,
    radius: int | None = None,
    map_shape: tuple[int, int] | None = None,
) -> Sensing:
    """Validate and decode. `radius` bounds the others' relative positions (Chebyshev)."""
    kind = "sensing"
    (episode, tick, who, row, col), (c, k, k2, m, f) = _read_layout(
        kind, msg, ("episode", "tick", "agent", "row", "col"), ("window", "row", "col", "others", "field")
    )
    _check_expected(kind, "agent", who, agent)
    _check_id(kind, "agent", who, num_agents)
    if c != 2 or k != k2 or (window is not None and k != window):
        raise MessageError(kind, "window", f"shape ({c}, {k}, {k2}), expected (2, {window or 'k'}, {window or 'k'})")
    if f != 3:
        raise MessageError(kind, "field", f"others rows have {f} fields, expected 3 (id, d_row, d_col)")
    if map_shape is not None and not (row < map_shape[0] and col < map_shape[1]):
        raise MessageError(kind, "row/col", f"position ({row}, {col}) is off the {map_shape[0]}x{map_shape[1]} map")
    data = np.asarray(msg.data, dtype=np.int64)
    n_win = c * k * k
    if data.size != n_win + 3 * m:
        raise MessageError(kind, "data", f"has {data.size} values, layout says {n_win} + 3*{m}")
    win = data[:n_win].reshape(c, k, k)
    if not np.isin(win, (0, 1)).all():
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
    )


# --------------------------------------------------------------------------- action (+ the agent's per-tick report)


@dataclasses.dataclass
class ActionMessage:
    """An agent's action for a tick and its counters for that tick."""

    episode: int
    tick: int
    agent: int
    action: int
    skipped: int = 0  # neighbour messages that did not come within the timeout
    received: int = 0  # messages the agent received for this tick (sensing + inbox)
    malformed: int = 0  # malformed messages it dropped since its last report


def encode_action(a: ActionMessage) -> Int32MultiArray:
    msg = Int32MultiArray()
    msg.layout.dim = _header_dims([("episode", a.episode), ("tick", a.tick), ("agent", a.agent)]) + _body_dims(
        [("report", 4)]
    )
    msg.data = [int(a.action), int(a.skipped), int(a.received), int(a.malformed)]
    return msg


def decode_action(msg: Int32MultiArray, agent: int | None = None, num_actions: int = 5) -> ActionMessage:
    kind = "action"
    (episode, tick, who), (size,) = _read_layout(kind, msg, ("episode", "tick", "agent"), ("report",))
    _check_expected(kind, "agent", who, agent, agent)
    data = list(msg.data)
    if size != 4 or len(data) != 4:
        raise MessageError(kind, "report", f"expected 4 values, layout {size}, data {len(data)}", agent)
    act, skipped, received, malformed = (int(v) for v in data)
    if not 0 <= act < num_actions:
        raise MessageError(kind, "action", f"{act} outside 0..{num_actions - 1}", agent)
    if min(skipped, received, malformed) < 0:
        raise MessageError(kind, "report", f"negative counter in {data[1:]}", agent)
    return ActionMessage(episode, tick, who, act, skipped, received, malformed)


# --------------------------------------------------------------------------- episode announcement


@dataclasses.dataclass
class EpisodeInfo:
    """What every agent needs before tick 0: the episode id, its map (by checksum) and the goals."""

    episode: int
    max_steps: int
    map_crc32: int
    map_shape: tuple[int, int]
    goals: np.ndarray  # (n, 2) int64

    @property
    def num_agents(self) -> int:
        return int(self.goals.shape[0])


def map_crc32(grid: np.ndarray) -> int:
    """Checksum that ties an episode announcement to its OccupancyGrid."""
    return zlib.crc32(np.ascontiguousarray(np.asarray(grid, dtype=np.uint8)).tobytes())


def encode_episode(info: EpisodeInfo) -> Int32MultiArray:
    goals = np.asarray(info.goals, dtype=np.int32).reshape(-1, 2)
    msg = Int32MultiArray()
    msg.layout.dim = _header_dims(
        [
            ("episode", info.episode),
            ("max_steps", info.max_steps),
            ("map_crc32", info.map_crc32),
            ("map_rows", info.map_shape[0]),
            ("map_cols", info.map_shape[1]),
        ]
    ) + _body_dims([("goals", len(goals)), ("field", 2)])
    msg.data = goals.reshape(-1)
    return msg


def decode_episode(msg: Int32MultiArray) -> EpisodeInfo:
    kind = "episode"
    (episode, max_steps, crc, rows, cols), (n, f) = _read_layout(
        kind, msg, ("episode", "max_steps", "map_crc32", "map_rows", "map_cols"), ("goals", "field")
    )
    if f != 2 or n < 1:
        raise MessageError(kind, "goals", f"shape ({n}, {f}), expected (n >= 1, 2)")
    data = np.asarray(msg.data, dtype=np.int64)
    if data.size != 2 * n:
        raise MessageError(kind, "data", f"has {data.size} values, expected {2 * n}")
    goals = data.reshape(n, 2)
    if (goals < 0).any() or (goals[:, 0] >= rows).any() or (goals[:, 1] >= cols).any():
        raise MessageError(kind, "goals", f"a goal is off the {rows}x{cols} map")
    return EpisodeInfo(episode, max_steps, crc, (rows, cols), goals)


# --------------------------------------------------------------------------- readiness


@dataclasses.dataclass
class Ready:
    agent: int
    episode: int  # the episode the agent has map + goal + heuristic for, -1 for none
    linked: bool  # it sees a peer on each of its topics (discovery done on its side)
    pid: int = 0


def encode_ready(r: Ready) -> Int32MultiArray:
    msg = Int32MultiArray()
    msg.layout.dim = _header_dims([("agent", r.agent)]) + _body_dims([("fields", 3)])
    msg.data = [int(r.episode), int(bool(r.linked)), int(r.pid)]
    return msg


def decode_ready(msg: Int32MultiArray, num_agents: int | None = None) -> Ready:
    kind = "ready"
    (agent,), (size,) = _read_layout(kind, msg, ("agent",), ("fields",))
    _check_id(kind, "agent", agent, num_agents)
    data = list(msg.data)
    if size != 3 or len(data) != 3:
        raise MessageError(kind, "fields", f"expected 3 values, got {len(data)}", agent)
    if data[1] not in (0, 1) or data[0] < -1:
        raise MessageError(kind, "fields", f"bad values {data}", agent)
    return Ready(agent, int(data[0]), bool(data[1]), int(data[2]))


# --------------------------------------------------------------------------- status


@dataclasses.dataclass
class Status:
    episode: int
    tick: int
    max_steps: int
    on_goal: int
    state: int
    positions: np.ndarray  # (n, 2)

    @property
    def state_name(self) -> str:
        return STATE_NAMES[self.state] if 0 <= self.state < len(STATE_NAMES) else f"?{self.state}"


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
    data = np.asarray(msg.data, dtype=np.int64)
    if h < 1 or w < 1 or data.size != h * w:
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
