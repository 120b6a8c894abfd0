"""Hostile and broken messages published into running episodes (real world and agent processes over
DDS, the shipped model): each kind is dropped and counted, or with the shared key refused, and the
episode finishes. Also: an agent whose network cannot talk to the others is refused at the join."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from dhc_msgs_py import codecs, qos, topics, values
from dhc_msgs_py.auth import Authenticator
from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime.centralized import run_episode
from dhc_ros.tools.launch import Launch
from sim_world.node.results import read_results
from sim_world.node.world_core import WorldConfig, load_instances

pytestmark = pytest.mark.timeout(300)
WORLD = WorldConfig(random_seed=5, agents=4, size=12, max_steps=24, tick_rate=4.0, progress=False)


@pytest.fixture(scope="module")
def reference():
    """The shipped model's own run of the instance, and the preconditions that make the checks mean something."""
    policy = load_policy()
    ref = run_episode(policy, load_instances(WORLD)[0], WORLD.max_steps)
    moves = (ref.actions != 0).sum(axis=0)
    assert (moves > 0).all(), "every agent must act, or spoofed and dropped actions would change nothing"
    # A huge but finite message, had it been used, poisons the receiver's state for the rest of the episode.
    with np.errstate(over="ignore", invalid="ignore"):
        own, huge = np.zeros(policy.config.hidden_dim, np.float32), np.full((1, 256), 3e38, np.float32)
        assert not np.isfinite(policy.q_values(policy.comm_round(own, huge))).all()
    return ref


class Attacker:
    """An rclpy node in this test's process that sees the episode and publishes onto the stack's topics."""

    def __init__(self, context):
        import rclpy
        from nav_msgs.msg import OccupancyGrid
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import Float32MultiArray, Int32MultiArray

        self.types = {"map": OccupancyGrid, "float": Float32MultiArray, "int": Int32MultiArray}
        self.node = rclpy.create_node("attacker", context=context)
        self.status: values.Status | None = None
        self.announcement: values.EpisodeInfo | None = None
        self.captured: list[bytes] = []  # what goes on agent 3's action topic (also this node's own), for replays
        self.node.create_subscription(Int32MultiArray, topics.STATUS, self._on_status, qos.STATUS)
        self.node.create_subscription(Int32MultiArray, topics.EPISODE, self._on_episode, qos.LATCHED)
        self.node.create_subscription(Int32MultiArray, topics.action(3), self.captured.append, qos.TICK, raw=True)
        self._pubs: dict[str, object] = {}
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.stop = threading.Event()
        self._spinner = threading.Thread(target=self._spin, daemon=True)
        self._spinner.start()

    def _spin(self) -> None:
        while not self.stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def _on_status(self, msg) -> None:
        self.status = codecs.decode_status(msg)

    def _on_episode(self, msg) -> None:
        if msg.layout.dim and msg.layout.dim[-1].label.startswith("hmac:"):
            msg, _tag = Authenticator.split("episode", msg)  # reading needs no key
        self.announcement = codecs.decode_episode(msg)

    def publish(self, kind: str, topic: str, msg, profile=qos.TICK) -> None:
        if topic not in self._pubs:
            self._pubs[topic] = self.node.create_publisher(self.types[kind], topic, profile)
        self._pubs[topic].publish(msg)

    def running_tick(self, at_least: int = 0) -> int | None:
        s = self.status
        return s.tick if s is not None and s.state == values.STATE_RUNNING and s.tick >= at_least else None

    def close(self) -> None:
        self.stop.set()
        self._spinner.join(timeout=5)
        self.node.destroy_node()


def _run_under_attack(tmp_path, context, attack, key_file: str = "") -> dict:
    """One episode of WORLD with `attack(attacker)` called every 50 ms until it ends; its result."""
    launch = Launch(WORLD, "", single_process=True, log_dir=str(tmp_path), echo=False, key_file=key_file)
    launch.world_config.result_path = str(tmp_path / "result.jsonl")
    attacker = Attacker(context)
    done = threading.Event()

    def loop():
        while not done.is_set():
            attack(attacker)
            time.sleep(0.05)

    spammer = threading.Thread(target=loop, daemon=True)
    try:
        launch.start()
        spammer.start()
        assert launch.wait(timeout=240) == 0, (tmp_path / "world.log").read_text()[-3000:]
    finally:
        done.set()
        spammer.join(timeout=5)
        attacker.close()
        launch.stop()
    (episode,) = read_results(launch.world_config.result_path)["episodes"]
    return episode


def _bad_map(shape: tuple[int, int], cells: int):
    from nav_msgs.msg import OccupancyGrid

    msg = OccupancyGrid()
    msg.header.frame_id = "map"
    msg.info.height, msg.info.width = shape
    msg.data = [-1] * cells
    return msg


def test_garbage_of_every_kind_is_dropped_counted_and_changes_nothing(tmp_path, ros_context, reference):
    from std_msgs.msg import Float32MultiArray

    shape = load_instances(WORLD)[0].shape
    state = {"maps": 0}

    def attack(a: Attacker) -> None:
        if state["maps"] < 2:  # latched, one each: a map of the wrong size, and a standard one of unknown cells
            a.publish("map", topics.MAP, _bad_map(shape, 7 if state["maps"] == 0 else shape[0] * shape[1]), qos.LATCHED)
            state["maps"] += 1
        tick = a.running_tick()
        if tick is None:
            return
        short = values.CommMessage(0, tick, 1, 1, np.zeros(128, np.float32))  # another hidden size's message
        a.publish("float", topics.comm(1), codecs.encode_comm(short))
        huge = values.InboxBundle(0, tick, 1, [3], np.full((1, 256), 3e38, np.float32))  # finite, but no GRU state
        a.publish("float", topics.inbox(2), codecs.encode_inbox(huge))
        nan = Float32MultiArray(data=[float("nan")] * 3)
        a.publish("float", topics.inbox(1), nan)

    ep = _run_under_attack(tmp_path, ros_context, attack)
    np.testing.assert_array_equal(np.array(ep["actions"]), reference.actions)
    np.testing.assert_array_equal(np.array(ep["positions"]), reference.positions)
    assert ep["malformed"][topics.comm(1)] > 0
    assert set(ep["malformed_senders"][topics.comm(1)]) == {"1"}  # counted per topic and (claimed) sender
    assert ep["agent_malformed"][2] > ep["agent_malformed"][3] and ep["agent_malformed"][1] > ep["agent_malformed"][3]
    assert all(c >= 1 for c in ep["agent_malformed"]), ep["agent_malformed"]  # the latched bad maps, everyone
    assert sum(ep["action_timeouts"]) == 0 and ep["refused"] == []


def test_without_a_key_spoofs_are_believed_but_counted(tmp_path, ros_context, reference):
    """The threat model's first half: without the key mode a well-formed spoof is taken for real.
    The world notices and counts: duplicate (or late) actions, readiness for an announcement it never made."""
    state = {"episode_sent": False}

    def attack(a: Attacker) -> None:
        tick = a.running_tick()
        if tick is None:
            return
        a.publish("int", topics.action(3), codecs.encode_action(values.ActionMessage(0, tick, 3, 0)))
        if tick >= 6 and not state["episode_sent"] and a.announcement is not None:
            fake = a.announcement
            rotated = values.EpisodeInfo(fake.episode, fake.max_steps, fake.map_crc32, fake.map_shape,
                                         np.roll(fake.goals, 1, axis=0), fake.seed)  # fmt: skip
            a.publish("int", topics.EPISODE, codecs.encode_episode(rotated), qos.LATCHED)
            state["episode_sent"] = True

    ep = _run_under_attack(tmp_path, ros_context, attack)
    assert state["episode_sent"]
    assert ep["steps"] >= 1 and ep["refused"] == []
    assert ep["duplicate_actions"][3] + ep["late_actions"][3] > 0
    # The world hears the spoof itself and announces its own episode again at once, so the agents'
    # readiness for the spoof may or may not reach it before they are back.
    assert ep["foreign_announcements"] >= 1, ep
    assert not np.array_equal(np.array(ep["actions"]), reference.actions)


def test_with_the_key_spoofs_and_replays_are_refused_and_counted(tmp_path, ros_context, reference):
    key = tmp_path / "dhc.key"
    key.write_text("0123456789abcdef" * 4)
    wrong = Authenticator(b"not the key, but long enough")
    state = {"episodes": 0, "replays": 0}

    def attack(a: Attacker) -> None:
        tick = a.running_tick()
        if tick is None or not a.captured:  # the first captured action is agent 3's own: the attacker's come after
            return
        spoof = values.ActionMessage(0, tick, 3, 0)
        a.publish("int", topics.action(3), codecs.encode_action(spoof))  # unsigned
        a.publish("int", topics.action(3), codecs.encode_action(spoof, sign=wrong.signer("/" + topics.action(3))))
        a.publish("int", topics.action(3), a.captured[0])  # a real signed action of an earlier tick, again
        state["replays"] += 1
        if tick >= 4 and state["episodes"] < 2 and a.announcement is not None:
            real = a.announcement
            rotated = values.EpisodeInfo(real.episode, real.max_steps, real.map_crc32, real.map_shape,
                                         np.roll(real.goals, 1, axis=0), real.seed)  # fmt: skip
            sign = wrong.signer("/" + topics.EPISODE) if state["episodes"] else None
            a.publish("int", topics.EPISODE, codecs.encode_episode(rotated, sign=sign), qos.LATCHED)
            state["episodes"] += 1

    ep = _run_under_attack(tmp_path, ros_context, attack, key_file=str(key))
    assert state["episodes"] == 2
    np.testing.assert_array_equal(np.array(ep["actions"]), reference.actions)  # nothing forged was used
    assert ep["auth_rejected"][topics.action(3)] > 0
    assert state["replays"] > 0
    assert ep["late_actions"][3] + ep["duplicate_actions"][3] > 0
    # Every agent dropped the fake announcements: both, unless a busy agent's depth-1 latched queue held
    # only the later one when its callback ran (KEEP_LAST overwrites are not counted, see the README).
    assert all(c >= 1 for c in ep["agent_malformed"]) and sum(ep["agent_malformed"]) > 4, ep["agent_malformed"]
    assert sum(ep["foreign_ready"]) == 0 and sum(ep["action_timeouts"]) == 0


def test_an_agent_whose_network_cannot_talk_to_the_others_is_refused_at_the_join(tmp_path):
    """One agent started with a hidden-128 model among default ones: refused loudly, the episode runs
    (it used to crash the world's relay at the first exchange)."""
    from dhc_ros.policy.checkpoint import save_checkpoint
    from dhc_ros.policy.contract import NetConfig
    from dhc_ros.policy.network import DHCNet

    small = tmp_path / "hidden128.pt"
    save_checkpoint(small, DHCNet(NetConfig(hidden_dim=128, cnn_channels=16, latent_channels=4)))

    class OneOdd(Launch):
        def _spawn(self, cmd, log_name, stdout=None):
            if log_name == "agent_2":
                cmd = [f"checkpoint:={small}" if arg.startswith("checkpoint:=") else arg for arg in cmd]
            return super()._spawn(cmd, log_name, stdout)

    world = WorldConfig(random_seed=5, agents=3, size=12, max_steps=8, progress=False)
    world.result_path = str(tmp_path / "result.jsonl")
    launch = OneOdd(world, "", single_process=False, log_dir=str(tmp_path), echo=False)
    assert launch.run(timeout=240) == 0
    (ep,) = launch.results
    assert ep["refused"] == [2] and ep["steps"] == 8
    assert ep["missing_actions"][2] == 8 and ep["action_timeouts"] == [0, 0, 0]
    log = (tmp_path / "world.log").read_text()
    assert "REFUSED agent 2: its network (" in log and "128-value messages" in log and "256-value messages" in log
