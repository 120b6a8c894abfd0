"""Codecs: round trips from hand-made values and every validation error, no ROS graph needed."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from std_msgs.msg import Float32MultiArray, Int32MultiArray, MultiArrayDimension

from dhc_msgs_py import cdr, codecs, topics, values
from dhc_msgs_py.values import MessageError


def _comm(**kw) -> values.CommMessage:
    fields = {"episode": 3, "tick": 17, "round": 2, "sender": 5, "vector": np.arange(8, dtype=np.float32) / 7}
    fields.update(kw)
    return values.CommMessage(**fields)


def _sensing(**kw) -> values.Sensing:
    window = np.zeros((2, 9, 9), dtype=np.uint8)
    window[1, 0, :] = 1
    window[0, 4, 6] = 1
    fields = {
        "episode": 1,
        "tick": 4,
        "agent": 2,
        "position": np.array([7, 3]),
        "window": window,
        "others": [(0, 0, 2), (6, -5, 5)],
    }
    fields.update(kw)
    return values.Sensing(**fields)


# ------------------------------------------------------------------ round trips


def test_comm_round_trip():
    m = _comm()
    out = codecs.decode_comm(codecs.encode_comm(m), dim=8, num_agents=6, rounds=2, sender=5)
    assert (out.episode, out.tick, out.round, out.sender) == (3, 17, 2, 5)
    np.testing.assert_array_equal(out.vector, m.vector)
    assert out.vector.dtype == np.float32


def test_sensing_round_trip():
    s = _sensing()
    out = codecs.decode_sensing(codecs.encode_sensing(s), agent=2, num_agents=8, window=9, radius=5, map_shape=(10, 10))
    assert (out.episode, out.tick, out.agent) == (1, 4, 2)
    np.testing.assert_array_equal(out.position, [7, 3])
    np.testing.assert_array_equal(out.window, s.window)
    assert out.others == [(0, 0, 2), (6, -5, 5)]


def test_sensing_carries_the_goal_of_its_tick():
    assert codecs.decode_sensing(codecs.encode_sensing(_sensing())).goal is None  # not told
    told = codecs.encode_sensing(_sensing(goal=np.array([9, 0])))
    np.testing.assert_array_equal(codecs.decode_sensing(told, map_shape=(10, 10)).goal, [9, 0])
    raw = cdr.parse_multiarray(codecs.encode_sensing_raw(_sensing(goal=np.array([9, 0]))), np.int32)
    np.testing.assert_array_equal(codecs.decode_sensing(raw).goal, [9, 0])
    err = _err(codecs.decode_sensing, told, map_shape=(9, 10))
    assert err.field == "goal_row/goal_col" and "goal (9, 0) is off the 9x10 map" in str(err)


def test_sensing_without_others():
    out = codecs.decode_sensing(codecs.encode_sensing(_sensing(others=[])))
    assert out.others == []


def test_action_round_trip():
    a = values.ActionMessage(episode=2, tick=9, agent=4, action=3, skipped=1, received=7, malformed=2)
    assert codecs.decode_action(codecs.encode_action(a), agent=4) == a


def test_episode_round_trip():
    goals = np.array([[0, 1], [5, 6], [39, 0]])
    info = values.EpisodeInfo(7, 256, values.map_crc32(np.zeros((40, 40))), (40, 40), goals)
    out = codecs.decode_episode(codecs.encode_episode(info))
    assert (out.episode, out.max_steps, out.map_crc32, out.map_shape, out.num_agents) == (
        7,
        256,
        info.map_crc32,
        (40, 40),
        3,
    )
    np.testing.assert_array_equal(out.goals, goals)
    assert out.comm == "relay"


def test_episode_carries_the_comm_mode():
    info = values.EpisodeInfo(0, 10, 1, (4, 4), np.array([[3, 3]]), seed=5, comm="direct")
    msg = codecs.encode_episode(info)
    out = codecs.decode_episode(msg)
    assert (out.comm, out.seed) == ("direct", 5)
    # An agent ready for the relay announcement is not ready for the direct one.
    assert values.episode_key(out) != values.episode_key(values.EpisodeInfo(0, 10, 1, (4, 4), np.array([[3, 3]]), 5))
    next(d for d in msg.layout.dim if d.label == "comm").size = 2
    err = _err(codecs.decode_episode, msg)
    assert err.field == "comm" and "relay" in str(err)


def test_ready_round_trip():
    net = {"fingerprint": 0x7FFFFFFF, "message_dim": 256, "rounds": 2}
    for r in (values.Ready(3, -1, False, 1234, **net), values.Ready(0, 12, True, 1, key=0x7FFFFFFF, **net)):
        assert codecs.decode_ready(codecs.encode_ready(r), num_agents=4) == r


def test_status_round_trip():
    s = values.Status(1, 5, 64, 2, values.STATE_RUNNING, np.array([[1, 2], [3, 4]]))
    out = codecs.decode_status(codecs.encode_status(s))
    assert (out.episode, out.tick, out.max_steps, out.on_goal, out.state_name) == (1, 5, 64, 2, "running")
    np.testing.assert_array_equal(out.positions, s.positions)


def test_map_round_trip_and_frame():
    grid = (np.random.default_rng(0).random((5, 7)) < 0.3).astype(np.uint8)
    msg = codecs.encode_map(grid)
    assert msg.header.frame_id == "map"
    assert (msg.info.width, msg.info.height, msg.info.resolution) == (7, 5, 1.0)
    # Row-major from the origin: cell (row, col) is data[row * width + col].
    assert msg.data[1 * 7 + 2] == (100 if grid[1, 2] else 0)
    np.testing.assert_array_equal(codecs.decode_map(msg), grid)
    assert values.map_crc32(grid) == values.map_crc32(grid.astype(np.int64))


def test_result_round_trip():
    assert codecs.decode_result(codecs.encode_result({"a": [1, 2]})) == {"a": [1, 2]}


def test_topics():
    assert topics.comm(3) == "dhc/agent_3/comm"  # relative: resolved under the node's namespace
    assert topics.resolve(topics.comm(3)) == "/dhc/agent_3/comm"
    assert topics.parse_agent_topic("/dhc/agent_12/inbox") == (12, "inbox")
    assert topics.parse_agent_topic("/dhc/agent_x/inbox") is None
    assert topics.parse_agent_topic("/other/agent_1/comm") is None
    with pytest.raises(ValueError, match="unknown agent topic kind"):
        topics.agent_topic(1, "radio")


# ------------------------------------------------------------------ validation: each error names its field


def _err(fn, *args, **kw) -> MessageError:
    with pytest.raises(MessageError) as info:
        fn(*args, **kw)
    return info.value


def test_comm_errors():
    msg = codecs.encode_comm(_comm())
    e = _err(codecs.decode_comm, msg, sender=4)
    assert e.field == "sender" and "expected 4" in str(e)
    assert _err(codecs.decode_comm, msg, num_agents=5).field == "sender"
    assert _err(codecs.decode_comm, codecs.encode_comm(_comm(round=3)), rounds=2).field == "round"
    e = _err(codecs.decode_comm, msg, dim=256)
    assert e.field == "message" and e.sender == 5
    nan = codecs.encode_comm(_comm(vector=np.array([0.0, math.nan], dtype=np.float32)))
    assert "non-finite" in str(_err(codecs.decode_comm, nan))
    inf = codecs.encode_comm(_comm(vector=np.array([math.inf], dtype=np.float32)))
    assert _err(codecs.decode_comm, inf).field == "data"
    short = codecs.encode_comm(_comm())
    short.data = [1.0, 2.0]
    assert "layout says 8" in str(_err(codecs.decode_comm, short))


def test_comm_layout_errors():
    garbage = Float32MultiArray(data=[1.0, 2.0, 3.0])
    e = _err(codecs.decode_comm, garbage)
    assert e.field == "layout.dim" and e.sender is None
    msg = codecs.encode_comm(_comm())
    msg.layout.dim[1].label = "tock"
    assert "expected label 'tick'" in str(_err(codecs.decode_comm, msg))
    assert codecs.peek_sender(msg) == 5
    assert codecs.peek_sender(garbage) is None


def test_sensing_errors():
    msg = codecs.encode_sensing(_sensing())
    assert _err(codecs.decode_sensing, msg, agent=3).field == "agent"
    assert _err(codecs.decode_sensing, msg, num_agents=2).field == "agent"
    assert _err(codecs.decode_sensing, msg, window=7).field == "window"
    assert _err(codecs.decode_sensing, msg, radius=4).field == "others"
    assert _err(codecs.decode_sensing, msg, num_agents=5).field == "others"  # agent 6 listed
    assert _err(codecs.decode_sensing, msg, map_shape=(5, 5)).field == "row/col"
    self_listed = codecs.encode_sensing(_sensing(others=[(2, 0, 1)]))
    assert "receiver itself" in str(_err(codecs.decode_sensing, self_listed))
    bad_cell = codecs.encode_sensing(_sensing())
    data = list(bad_cell.data)
    data[0] = 7
    bad_cell.data = data
    assert _err(codecs.decode_sensing, bad_cell).field == "window"
    truncated = codecs.encode_sensing(_sensing())
    truncated.data = list(truncated.data)[:-1]
    assert _err(codecs.decode_sensing, truncated).field == "data"


def test_action_errors():
    good = values.ActionMessage(1, 2, 3, 4)
    assert _err(codecs.decode_action, codecs.encode_action(good), agent=2).field == "agent"
    bad = codecs.encode_action(values.ActionMessage(1, 2, 3, 0))
    bad.data = [5, 0, 0, 0, 0]
    assert _err(codecs.decode_action, bad).field == "action"
    bad.data = [1, -1, 0, 0, 0]
    assert _err(codecs.decode_action, bad).field == "report"
    bad.data = [1, 0, 0, 0, 2]  # escaped is a flag of this tick
    assert _err(codecs.decode_action, bad).field == "report"
    bad.data = [1, 0, 0, 0]  # the 4-value report of before the escape flag
    assert _err(codecs.decode_action, bad).field == "report"
    bad.data = [1]
    assert _err(codecs.decode_action, bad).field == "report"
    assert _err(codecs.decode_action, Int32MultiArray(data=[1, 2])).field == "layout.dim"


def test_episode_ready_status_map_result_errors():
    info = values.EpisodeInfo(0, 10, 1, (4, 4), np.array([[3, 3]]))
    off = codecs.encode_episode(info)
    off.data = [4, 0]
    assert _err(codecs.decode_episode, off).field == "goals"
    ready = codecs.encode_ready(values.Ready(1, 0, True, message_dim=256, rounds=2))
    ready.data = [0, 2, 0, 0, 0, 256, 2]
    assert _err(codecs.decode_ready, ready).field == "fields"
    ready.data = [0, 1, 0, -5, 0, 256, 2]  # a key is a 31-bit checksum
    assert _err(codecs.decode_ready, ready).field == "fields"
    ready.data = [0, 1, 0, 5, 0, 0, 2]  # no network sends empty messages
    assert _err(codecs.decode_ready, ready).field == "message_dim/rounds"
    ready.data = [0, 1, 0, 0]  # the 4-field readiness of before network fingerprints
    assert "expected 7 values" in str(_err(codecs.decode_ready, ready))
    assert _err(codecs.decode_ready, codecs.encode_ready(values.Ready(9, 0, True)), num_agents=4).field == "agent"
    status = codecs.encode_status(values.Status(0, 0, 1, 0, 9, np.zeros((1, 2))))
    assert _err(codecs.decode_status, status).field == "state"
    grid = codecs.encode_map(np.zeros((2, 2)))
    grid.data = [0, 50, 0, 0]
    assert _err(codecs.decode_map, grid).field == "data"
    from std_msgs.msg import String

    assert _err(codecs.decode_result, String(data="{nope")).field == "data"


def test_header_values_must_fit():
    with pytest.raises(ValueError, match="uint32"):
        codecs.encode_comm(_comm(tick=-1))
    dim = MultiArrayDimension(label="episode", size=1, stride=0)
    assert dim.size == 1


def test_echo_formats_messages_readably():
    from dhc_ros.tools import echo

    text = echo.format_sensing(_sensing())
    lines = text.splitlines()
    assert lines[0] == "episode 1 tick 4 agent 2 at (row 7, col 3)"
    assert lines[1] == "  #########" and lines[5][6] == "@" and lines[5][8] == "A"
    assert "0@(+0,+2)" in lines[-1] and "6@(-5,+5)" in lines[-1]
    assert "round 2 sender 5" in echo.format_comm(_comm())
    action = values.ActionMessage(episode=0, tick=3, agent=1, action=4)
    assert "agent 1: right" in echo.format_action(action)
    with pytest.raises(ValueError, match="not a dhc topic"):
        echo.handler_for("/chatter")


# ------------------------------------------------------------------ inbox bundles


def _bundle(senders=(1, 4), dim=8) -> values.InboxBundle:
    vectors = np.arange(len(senders) * dim, dtype=np.float32).reshape(len(senders), dim) / (3 * len(senders) * dim)
    return values.InboxBundle(3, 17, 2, list(senders), vectors)


def test_inbox_bundle_round_trip():
    b = _bundle()
    out = codecs.decode_inbox(codecs.encode_inbox(b), dim=8, num_agents=6, rounds=2, receiver=0)
    assert [(m.episode, m.tick, m.round, m.sender) for m in out] == [(3, 17, 2, 1), (3, 17, 2, 4)]
    np.testing.assert_array_equal(np.stack([m.vector for m in out]), b.vectors)
    joined = values.bundle(out)
    assert joined.senders == [1, 4] and np.array_equal(joined.vectors, b.vectors)
    # One message in the comm layout is an inbox of one.
    (single,) = codecs.decode_inbox(codecs.encode_comm(_comm()), dim=8)
    assert single.sender == 5 and np.array_equal(single.vector, _comm().vector)


def test_inbox_errors():
    msg = codecs.encode_inbox(_bundle())
    assert _err(codecs.decode_inbox, msg, receiver=4).field == "sender"
    assert _err(codecs.decode_inbox, msg, num_agents=3).field == "sender"
    assert _err(codecs.decode_inbox, msg, dim=16).field == "message"
    assert _err(codecs.decode_inbox, codecs.encode_inbox(_bundle()), rounds=1).field == "round"
    twice = codecs.encode_inbox(_bundle(senders=(2, 2)))
    assert "distinct" in str(_err(codecs.decode_inbox, twice))
    count = codecs.encode_inbox(_bundle())
    count.layout.dim[-2].size = 3
    assert _err(codecs.decode_inbox, count).field == "sender"
    nan = codecs.encode_inbox(_bundle())
    nan.data = [math.nan] * 16
    assert "non-finite" in str(_err(codecs.decode_inbox, nan))
    short = codecs.encode_inbox(_bundle())
    short.data = [1.0] * 15
    assert _err(codecs.decode_inbox, short).field == "data"
    assert _err(codecs.decode_inbox, Float32MultiArray(data=[1.0])).field == "layout.dim"
    with pytest.raises(ValueError, match="one episode, tick and round"):
        values.bundle([_comm(), _comm(round=1)])


# ------------------------------------------------------------------ serialized fast path


def _same(a, b) -> None:
    assert [(d.label, d.size, d.stride) for d in a.layout.dim] == [(d.label, d.size, d.stride) for d in b.layout.dim]
    np.testing.assert_array_equal(np.asarray(a.data), np.asarray(b.data))


def test_raw_bytes_are_rclpys_cdr_both_ways():
    from rclpy.serialization import deserialize_message, serialize_message

    assert codecs.raw_supported()
    cases = [
        (codecs.encode_comm(_comm()), codecs.encode_comm_raw(_comm()), Float32MultiArray, np.float32),
        (codecs.encode_inbox(_bundle()), codecs.encode_inbox_raw(_bundle()), Float32MultiArray, np.float32),
        (codecs.encode_sensing(_sensing()), codecs.encode_sensing_raw(_sensing()), Int32MultiArray, np.int32),
        (
            codecs.encode_sensing(_sensing(others=[])),
            codecs.encode_sensing_raw(_sensing(others=[])),
            Int32MultiArray,
            np.int32,
        ),
    ]
    action = values.ActionMessage(2, 9, 4, 3, 1, 7, 2)
    cases.append((codecs.encode_action(action), codecs.encode_action_raw(action), Int32MultiArray, np.int32))
    for msg, raw, cls, dtype in cases:
        _same(deserialize_message(raw, cls), msg)  # our bytes read by rclpy
        _same(cdr.parse_multiarray(serialize_message(msg), dtype), msg)  # rclpy's bytes read by us


def test_decoders_take_parsed_bytes():
    comm = codecs.decode_comm(cdr.parse_multiarray(codecs.encode_comm_raw(_comm()), np.float32), dim=8, sender=5)
    np.testing.assert_array_equal(comm.vector, _comm().vector)
    s = codecs.decode_sensing(cdr.parse_multiarray(codecs.encode_sensing_raw(_sensing()), np.int32), agent=2)
    assert s.others == [(0, 0, 2), (6, -5, 5)] and s.window.dtype == np.uint8
    action = values.ActionMessage(2, 9, 4, 3, 1, 7, 2)
    assert codecs.decode_action(cdr.parse_multiarray(codecs.encode_action_raw(action), np.int32)) == action
    inbox = codecs.decode_inbox(cdr.parse_multiarray(codecs.encode_inbox_raw(_bundle()), np.float32))
    assert [m.sender for m in inbox] == [1, 4]
    assert codecs.peek_sender(codecs.encode_comm_raw(_comm())) == 5
    assert codecs.peek_sender(b"junk") is None


def test_unreadable_bytes_are_message_errors():
    raw = codecs.encode_comm_raw(_comm())
    assert _err(cdr.parse_multiarray, b"\x00\x00\x00\x00" + raw[4:], np.float32).field == "encoding"
    for cut in (6, 20, len(raw) - 3):
        assert isinstance(_err(cdr.parse_multiarray, raw[:cut], np.float32), MessageError)
    bad_label = bytearray(raw)
    bad_label[12] = 0xFF  # inside the first label: not UTF-8
    assert _err(cdr.parse_multiarray, bytes(bad_label), np.float32).field == "encoding"


def test_bounds_a_receiver_checks():
    """Finite but impossible values: a message value no GRU state takes, counters beyond one tick, a shared goal."""
    vec = np.zeros(8, np.float32)
    vec[3] = 3e38
    comm = codecs.encode_comm(values.CommMessage(0, 1, 1, 2, vec))
    assert "magnitude 3e+38" in str(_err(codecs.decode_comm, comm, dim=8))
    vec[3] = 1.0  # a GRU state's extreme is fine
    assert codecs.decode_comm(codecs.encode_comm(values.CommMessage(0, 1, 1, 2, vec)), dim=8).vector[3] == 1.0
    bounds = {"agent": 1, "num_agents": 4, "rounds": 2}
    ok = values.ActionMessage(0, 1, 1, 2, skipped=6, received=7, malformed=values.MAX_REPORTED_MALFORMED)
    assert codecs.decode_action(codecs.encode_action(ok), **bounds) == ok
    for lie in ({"skipped": 7}, {"received": 8}, {"malformed": values.MAX_REPORTED_MALFORMED + 1}):
        bad = dataclasses.replace(ok, **lie)
        assert _err(codecs.decode_action, codecs.encode_action(bad), **bounds).field == "report"
    shared = codecs.encode_episode(values.EpisodeInfo(0, 10, 1, (4, 4), np.array([[1, 1], [1, 1]])))
    assert "share a goal" in str(_err(codecs.decode_episode, shared))
    huge = codecs.encode_episode(values.EpisodeInfo(0, 10, 1, (5000, 4), np.array([[1, 1]])))
    assert _err(codecs.decode_episode, huge).field == "map_rows/map_cols"
