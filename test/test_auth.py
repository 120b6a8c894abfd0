"""The shared-key mode's tags: what verifies, what does not, and the key file's errors."""

from __future__ import annotations

import numpy as np
import pytest

from dhc_msgs_py import auth, codecs, values
from dhc_msgs_py.auth import Authenticator, AuthError
from dhc_msgs_py.cdr import parse_multiarray

KEY = b"k" * 32
TOPIC = "/dhc/agent_3/action"
CONTEXT = auth.episode_context(12345)


def _action(**change) -> values.ActionMessage:
    fields = {"episode": 1, "tick": 7, "agent": 3, "action": 2, "skipped": 0, "received": 3}
    return values.ActionMessage(**{**fields, **change})


def _signed_raw(a: values.ActionMessage, key=KEY, topic=TOPIC, context=CONTEXT):
    return parse_multiarray(codecs.encode_action_raw(a, sign=Authenticator(key).signer(topic, context)), np.int32)


def test_a_signed_message_verifies_on_both_paths_and_decodes_as_before():
    a = _action()
    body = Authenticator(KEY).verify("action", TOPIC, _signed_raw(a), [CONTEXT])
    assert codecs.decode_action(body, agent=3) == a
    msg = codecs.encode_action(a, sign=Authenticator(KEY).signer(TOPIC, CONTEXT))  # the message-object path
    msg.data = np.asarray(msg.data, dtype=np.int32)  # as rclpy hands it over: an int32 array
    assert codecs.decode_action(Authenticator(KEY).verify("action", TOPIC, msg, [CONTEXT]), agent=3) == a
    # The tag rides as one more header entry, so a node without the key refuses the message as malformed.
    with pytest.raises(values.MessageError, match=r"layout\.dim"):
        codecs.decode_action(_signed_raw(a), agent=3)


@pytest.mark.parametrize(
    "what",
    ["no tag", "another key", "another topic", "another announcement", "action changed", "tick changed"],
)
def test_what_does_not_verify(what):
    checker = Authenticator(KEY)
    if what == "no tag":
        msg = parse_multiarray(codecs.encode_action_raw(_action()), np.int32)
    elif what == "another key":
        msg = _signed_raw(_action(), key=b"x" * 32)
    elif what == "another topic":  # agent 3's action moved to agent 4's topic
        msg = _signed_raw(_action(), topic="/dhc/agent_4/action")
    elif what == "another announcement":  # the same message of another run or episode
        msg = _signed_raw(_action(), context=auth.episode_context(999))
    else:
        msg = _signed_raw(_action())
        data = np.array(msg.data)
        if what == "action changed":
            data[0] = 4
            msg.data = data
        else:
            dims = list(msg.layout.dim)
            dims[1].size = 8
    with pytest.raises(AuthError) as err:
        checker.verify("action", TOPIC, msg, [CONTEXT])
    assert err.value.field == "hmac"


def test_the_episode_tag_covers_its_map():
    grid = np.zeros((4, 4), np.uint8)
    info = values.EpisodeInfo(0, 10, values.map_crc32(grid), (4, 4), np.array([[3, 3]]))
    msg = codecs.encode_episode(info, sign=Authenticator(KEY).signer("/dhc/episode", auth.map_context(grid)))
    msg.data = np.asarray(msg.data, dtype=np.int32)
    body, tag = Authenticator.split("episode", msg)
    forged = grid.copy()
    forged[0, 0] = 1
    assert Authenticator(KEY).check("episode", "/dhc/episode", body, tag, [auth.map_context(grid)])
    with pytest.raises(AuthError):
        Authenticator(KEY).check("episode", "/dhc/episode", body, tag, [auth.map_context(forged)])


def test_key_file_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match=r"key file .*nope.key"):
        auth.load_key(str(tmp_path / "nope.key"))
    short = tmp_path / "short.key"
    short.write_text("abc\n")
    with pytest.raises(ValueError, match=r"short.key: 3 bytes, need at least 16"):
        auth.load_key(str(short))
    good = tmp_path / "good.key"
    good.write_text("0123456789abcdef0123\n")
    assert auth.load_key(str(good)) == b"0123456789abcdef0123"
    assert auth.from_file("") is None
