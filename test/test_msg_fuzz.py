"""Every decoder against random and mutated messages of its topic type, as message objects and as
serialized bytes: only `MessageError` may come out, and whatever decodes is valid."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import OccupancyGrid
from std_msgs.msg import Float32MultiArray, Int32MultiArray, MultiArrayDimension, String

from dhc_msgs_py import codecs, values
from dhc_msgs_py.cdr import parse_multiarray, serialize_multiarray
from dhc_msgs_py.values import MESSAGE_LIMIT, MessageError

N, DIM, ROUNDS, WINDOW, RADIUS, MAP = 6, 8, 2, 9, 5, (20, 20)
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _finite_messages(v) -> bool:
    return np.isfinite(v).all() and (np.abs(v) <= MESSAGE_LIMIT).all()


def _valid_comm(m: values.CommMessage, sender: int | None = 3) -> bool:
    return (
        m.vector.shape == (DIM,)
        and _finite_messages(m.vector)
        and 1 <= m.round <= ROUNDS
        and 0 <= m.sender < N
        and (sender is None or m.sender == sender)
    )


def _valid_inbox(ms: list[values.CommMessage]) -> bool:
    senders = [m.sender for m in ms]
    return bool(ms) and len(set(senders)) == len(senders) and 0 not in senders and all(_valid_comm(m, None) for m in ms)


def _valid_sensing(s: values.Sensing) -> bool:
    ids = [o[0] for o in s.others]
    return (
        s.agent == 2
        and s.window.shape == (2, WINDOW, WINDOW)
        and set(np.unique(s.window)) <= {0, 1}
        and 0 <= s.position[0] < MAP[0]
        and 0 <= s.position[1] < MAP[1]
        and len(set(ids)) == len(ids)
        and all(0 <= i < N and i != 2 and max(abs(dr), abs(dc)) <= RADIUS for i, dr, dc in s.others)
    )


def _valid_action(a: values.ActionMessage) -> bool:
    most = ROUNDS * (N - 1)
    return (
        a.agent == 1
        and 0 <= a.action < 5
        and 0 <= a.skipped <= most
        and 0 <= a.received <= most + 1
        and 0 <= a.malformed <= values.MAX_REPORTED_MALFORMED
        and a.escaped in (0, 1)
    )


def _valid_episode(e: values.EpisodeInfo) -> bool:
    rows, cols = e.map_shape
    g = e.goals
    return (
        e.max_steps >= 1
        and 1 <= rows <= values.MAX_MAP_SIDE
        and 1 <= cols <= values.MAX_MAP_SIDE
        and g.ndim == 2
        and g.shape[1] == 2
        and len(g) >= 1
        and (g >= 0).all()
        and (g[:, 0] < rows).all()
        and (g[:, 1] < cols).all()
        and len({tuple(x) for x in g.tolist()}) == len(g)
    )


def _valid_ready(r: values.Ready) -> bool:
    return (
        0 <= r.agent < N
        and r.episode >= -1
        and min(r.pid, r.key, r.fingerprint) >= 0
        and 1 <= r.message_dim <= values.MAX_MESSAGE_DIM
        and r.rounds >= 1
    )


def _valid_status(s: values.Status) -> bool:
    return 0 <= s.state < len(values.STATE_NAMES) and s.on_goal <= len(s.positions) and (s.positions >= 0).all()


# kind -> (dtype, decoder with the bounds a receiver knows, validity of what it returns)
DECODERS = {
    "comm": (
        np.float32,
        lambda m: codecs.decode_comm(m, dim=DIM, num_agents=N, rounds=ROUNDS, sender=3),
        _valid_comm,
    ),
    "inbox": (
        np.float32,
        lambda m: codecs.decode_inbox(m, dim=DIM, num_agents=N, rounds=ROUNDS, receiver=0),
        _valid_inbox,
    ),
    "sensing": (
        np.int32,
        lambda m: codecs.decode_sensing(m, agent=2, num_agents=N, window=WINDOW, radius=RADIUS, map_shape=MAP),
        _valid_sensing,
    ),
    "action": (np.int32, lambda m: codecs.decode_action(m, agent=1, num_agents=N, rounds=ROUNDS), _valid_action),
    "episode": (np.int32, codecs.decode_episode, _valid_episode),
    "ready": (np.int32, lambda m: codecs.decode_ready(m, num_agents=N), _valid_ready),
    "status": (np.int32, codecs.decode_status, _valid_status),
}
LABELS = sorted(
    {
        "episode", "tick", "round", "sender", "agent", "row", "col", "message", "messages", "window", "others",
        "field", "report", "max_steps", "map_crc32", "map_rows", "map_cols", "seed", "goals", "fields",
        "on_goal", "state", "agents", "hmac:00", "", "x",
    }
)  # fmt: skip


def _valid_example(kind: str, rng: np.random.Generator):
    """A valid message of `kind` as (triples, data), from its own encoder."""
    vec = (rng.random(DIM, dtype=np.float32) * 2 - 1).astype(np.float32)
    if kind == "comm":
        raw = codecs.encode_comm_raw(values.CommMessage(1, 4, 2, 3, vec))
    elif kind == "inbox":
        vectors = (rng.random((2, DIM), dtype=np.float32) * 2 - 1).astype(np.float32)
        raw = codecs.encode_inbox_raw(values.InboxBundle(1, 4, 1, [1, 5], vectors))
    elif kind == "sensing":
        window = (rng.random((2, WINDOW, WINDOW)) < 0.3).astype(np.uint8)
        raw = codecs.encode_sensing_raw(values.Sensing(1, 4, 2, np.array([3, 7]), window, [(0, -1, 2), (4, 5, 0)]))
    elif kind == "action":
        raw = codecs.encode_action_raw(values.ActionMessage(1, 4, 1, 3, 1, 4, 0, 1))
    else:
        msg = {
            "episode": lambda: codecs.encode_episode(values.EpisodeInfo(2, 30, 77, MAP, np.array([[1, 2], [3, 4]]))),
            "ready": lambda: codecs.encode_ready(values.Ready(4, 2, True, 99, 12, 5, 256, 2)),
            "status": lambda: codecs.encode_status(values.Status(2, 3, 30, 1, 1, np.array([[1, 2], [3, 4]]))),
        }[kind]()
        triples = [(d.label, d.size, d.stride) for d in msg.layout.dim]
        return triples, np.asarray(msg.data, dtype=np.int32)
    parsed = parse_multiarray(raw, DECODERS[kind][0])
    return [(d.label, d.size, d.stride) for d in parsed.layout.dim], np.array(parsed.data)


U32 = st.one_of(st.integers(0, 12), st.integers(0, 2**32 - 1))


@st.composite
def _mutated(draw, kind: str):
    """A valid message of `kind` with a few random changes to its layout and data (or none)."""
    dtype = DECODERS[kind][0]
    triples, data = _valid_example(kind, np.random.default_rng(draw(st.integers(0, 2**16))))
    triples, data = list(triples), data.astype(dtype).copy()
    if dtype == np.float32:
        value = st.one_of(
            st.floats(-2.0, 2.0, width=32),
            st.sampled_from([np.nan, np.inf, -np.inf, 3e38, -3e38, 1.0011, 1.0]),
        )
    else:
        value = st.one_of(st.integers(-3, 30), st.integers(-(2**31), 2**31 - 1))
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["size", "label", "drop_dim", "add_dim", "value", "drop_value", "add_value"]))
        if op == "size" and triples:
            k = draw(st.integers(0, len(triples) - 1))
            triples[k] = (triples[k][0], draw(U32), triples[k][2])
        elif op == "label" and triples:
            k = draw(st.integers(0, len(triples) - 1))
            triples[k] = (draw(st.sampled_from(LABELS)), triples[k][1], triples[k][2])
        elif op == "drop_dim" and triples:
            del triples[draw(st.integers(0, len(triples) - 1))]
        elif op == "add_dim":
            triples.insert(draw(st.integers(0, len(triples))), (draw(st.sampled_from(LABELS)), draw(U32), 0))
        elif op == "value" and data.size:
            data[draw(st.integers(0, data.size - 1))] = draw(value)
        elif op == "drop_value" and data.size:
            data = np.delete(data, draw(st.integers(0, data.size - 1)))
        elif op == "add_value":
            data = np.append(data, np.array([draw(value)], dtype=dtype))
    return triples, data


@st.composite
def _random_multiarray(draw, kind: str):
    """Layout and data from scratch: labels of every layout, any sizes, any values."""
    dtype = DECODERS[kind][0]
    triples = draw(st.lists(st.tuples(st.sampled_from(LABELS), U32, U32), max_size=9))
    if dtype == np.float32:
        items = st.floats(width=32, allow_nan=True, allow_infinity=True)
    else:
        items = st.integers(-(2**31), 2**31 - 1)
    data = np.array(draw(st.lists(items, max_size=200)), dtype=dtype)
    return triples, data


def _as_message(kind: str, triples, data):
    cls = Float32MultiArray if DECODERS[kind][0] == np.float32 else Int32MultiArray
    msg = cls()
    msg.layout.dim = [MultiArrayDimension(label=lab, size=size, stride=stride) for lab, size, stride in triples]
    msg.data = data.tolist() if cls is Int32MultiArray else data
    return msg


def _check(kind: str, msg) -> None:
    _dtype, decode, valid = DECODERS[kind]
    try:
        out = decode(msg)
    except MessageError:
        return
    assert valid(out), (kind, out)


def _check_both_paths(kind: str, triples, data, flip: int | None = None, cut: int | None = None) -> None:
    _check(kind, _as_message(kind, triples, data))
    raw = bytearray(serialize_multiarray(triples, data, DECODERS[kind][0]))
    if flip is not None:
        raw[flip % len(raw)] ^= 0xFF
    if cut is not None:
        raw = raw[: cut % (len(raw) + 1)]
    try:
        parsed = parse_multiarray(bytes(raw), DECODERS[kind][0], kind)
    except MessageError:
        return
    _check(kind, parsed)


@pytest.mark.parametrize("kind", sorted(DECODERS))
@FUZZ
@given(data=st.data())
def test_mutated_messages_decode_valid_or_raise_message_error(kind, data):
    triples, values_ = data.draw(_mutated(kind))
    flip = data.draw(st.none() | st.integers(0, 10_000))
    cut = data.draw(st.none() | st.integers(0, 10_000))
    _check_both_paths(kind, triples, values_, flip, cut)


@pytest.mark.parametrize("kind", sorted(DECODERS))
@FUZZ
@given(data=st.data())
def test_random_messages_decode_valid_or_raise_message_error(kind, data):
    triples, values_ = data.draw(_random_multiarray(kind))
    _check_both_paths(kind, triples, values_)


@FUZZ
@given(raw=st.binary(max_size=600), kind=st.sampled_from(sorted(DECODERS)))
def test_random_bytes_parse_or_raise_message_error(raw, kind):
    try:
        parsed = parse_multiarray(b"\x00\x01\x00\x00" + raw, DECODERS[kind][0], kind)
    except MessageError:
        return
    _check(kind, parsed)


@FUZZ
@given(
    height=st.integers(0, 5000),
    width=st.integers(0, 5000),
    cells=st.lists(st.integers(-128, 127), max_size=80),
    fill=st.sampled_from([None, 0, 100, -1]),
)
def test_random_maps_decode_valid_or_raise_message_error(height, width, cells, fill):
    msg = OccupancyGrid()
    msg.info.height, msg.info.width = height, width
    if fill is not None and 0 < height * width <= 400:
        cells = [fill] * (height * width)  # the right size: only the values can be wrong (-1 is unknown)
    msg.data = cells
    try:
        grid = codecs.decode_map(msg)
    except MessageError:
        return
    assert grid.shape == (height, width) and set(np.unique(grid)) <= {0, 1}


@FUZZ
@given(text=st.text(max_size=60))
def test_random_results_decode_to_a_dict_or_raise_message_error(text):
    with contextlib.suppress(MessageError):
        assert isinstance(codecs.decode_result(String(data=text)), dict)


def test_the_fuzzed_decoders_accept_their_valid_examples():
    """Precondition: the unmutated examples decode, so the mutations start from valid messages."""
    rng = np.random.default_rng(0)
    for kind, (_dtype, decode, valid) in DECODERS.items():
        triples, data = _valid_example(kind, rng)
        assert valid(decode(_as_message(kind, triples, data))), kind
        assert valid(decode(parse_multiarray(serialize_multiarray(triples, data, _dtype), _dtype))), kind


def test_a_map_message_or_a_string_is_not_mistaken_for_a_multiarray():
    """peek_sender (the drop counter's) on messages without a layout: the crash that killed every agent."""
    grid = OccupancyGrid()
    grid.data = [-1, 0, 100]
    assert codecs.peek_sender(grid) is None
    assert codecs.peek_sender(String(data="x")) is None
    assert codecs.peek_sender(b"\x00\x01") is None
