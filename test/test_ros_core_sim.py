"""The world and agent cores wired in memory (no ROS): the decentralised loop equals the batched runner.

This is the ROS stack's logic with the transport replaced by a queue, so it runs in
seconds; the same cores run inside the real nodes (test_ros_*.py).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from core_helpers import SMALL_CONFIG

from dhc_msgs_py import codecs
from dhc_ros.agent_core import AgentConfig, AgentCore
from dhc_ros.policy import DHCPolicy
from dhc_ros.runner import run_episode
from sim_world.instances import random_instance
from sim_world.world_core import WorldConfig, WorldCore


class MemoryBus:
    """Delivers core outputs to cores in FIFO order; `drop` decides which agent deliveries vanish."""

    def __init__(self, world: WorldCore, agents: list[AgentCore], drop=None):
        self.world, self.agents, self.drop = world, agents, drop or (lambda kind, m: False)
        self.queue: deque = deque()
        self.now = 0.0
        self.grids: dict[int, np.ndarray] = {}

    def emit_world(self, outputs):
        for out in outputs:
            kind = out[0]
            if kind == "map":
                self.current_grid = out[1]
            elif kind == "episode":
                for a in self.agents:
                    self.queue.append(("agent_episode", a, out[1], self.current_grid))
            elif kind == "sensing":
                self.queue.append(("agent_sensing", self.agents[out[1]], out[2]))
            elif kind == "inbox":
                self.queue.append(("agent_comm", self.agents[out[1]], out[2].messages()))

    def emit_agent(self, outputs):
        for m in outputs:
            if isinstance(m, codecs.CommMessage):
                if not self.drop("comm", m):
                    self.emit_world(self.world.on_comm(m, self.now))
            else:
                self.queue.append(("world_action", m))

    def run(self, max_events=10**7):
        self.emit_world(self.world.start(self.now))
        for a in self.agents:
            self.world.on_ready(codecs.Ready(a.agent_id, -1, True), self.now)
        for _ in range(max_events):
            if self.world.done:
                return
            if not self.queue:
                self.now += 0.5  # time passes only when nothing is in flight: timeouts fire
                for a in self.agents:
                    self.emit_agent(a.on_timer(self.now))
                self.emit_world(self.world.poll(self.now))
                continue
            ev = self.queue.popleft()
            if ev[0] == "agent_episode":
                a = ev[1]
                self.emit_agent(a.set_episode(ev[2], ev[3], self.now))
                self.emit_world(self.world.on_ready(codecs.Ready(a.agent_id, a.ready_episode, True), self.now))
            elif ev[0] == "agent_sensing":
                self.emit_agent(ev[1].on_sensing(ev[2], self.now))
            elif ev[0] == "agent_comm":
                self.emit_agent(ev[1].on_comms(ev[2], self.now))
            elif ev[0] == "world_action":
                self.emit_world(self.world.on_action(ev[1], self.now))
        raise AssertionError("simulation did not finish")


@pytest.fixture(scope="module")
def policy():
    return DHCPolicy.untrained(0, SMALL_CONFIG)  # the logic under test does not depend on the size


def _instances(n_agents, count=2, size=12, seed=3):
    rng = np.random.default_rng(seed)
    return [random_instance(rng, size, n_agents, 0.2, f"t{i}") for i in range(count)]


def test_memory_loop_equals_centralized(policy):
    instances = _instances(5)
    config = WorldConfig(random_seed=0, max_steps=24)
    world = WorldCore(instances, config)
    agents = [AgentCore(i, policy) for i in range(5)]
    MemoryBus(world, agents).run()
    assert len(world.results) == 2
    for inst, res in zip(instances, world.results, strict=True):
        ref = run_episode(policy, inst, 24)
        np.testing.assert_array_equal(np.array(res["actions"]), ref.actions)
        np.testing.assert_array_equal(np.array(res["positions"]), ref.positions)
        assert res["success"] == ref.success and res["steps"] == ref.steps
        assert sum(res["msg_timeouts"]) == 0 and sum(res["action_timeouts"]) == 0
        assert res["messages_received_per_agent_tick"] >= 1


def test_dropped_messages_are_skipped_and_counted(policy):
    instances = _instances(6, count=1, size=8)
    world = WorldCore(instances, WorldConfig(random_seed=0, max_steps=10, drop_probability=0.3, drop_seed=1))
    agents = [AgentCore(i, policy, AgentConfig(msg_timeout=1.0)) for i in range(6)]
    MemoryBus(world, agents).run()
    res = world.results[0]
    assert res["steps"] == 10 or res["success"]
    assert res["relay"]["dropped"] > 0
    assert sum(res["msg_timeouts"]) > 0
    assert sum(res["action_timeouts"]) == 0  # agents still answer every tick


def test_dead_agent_stays_and_is_waited_for_once(policy):
    instances = _instances(4, count=1, size=8)
    world = WorldCore(instances, WorldConfig(random_seed=0, max_steps=8, action_timeout=2.0))
    agents = [AgentCore(i, policy) for i in range(4)]
    dead = agents[2]
    dead.on_sensing = lambda s, now: []  # never answers
    MemoryBus(world, agents).run()
    res = world.results[0]
    assert res["action_timeouts"] == [0, 0, 1, 0]  # lost after one timeout, not waited for again
    assert res["missing_actions"] == [0, 0, 8, 0]
    assert all(a[2] == 0 for a in res["actions"])
    assert all(p[2] == res["positions"][0][2] for p in res["positions"])
