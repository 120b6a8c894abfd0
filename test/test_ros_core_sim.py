"""The world and agent cores wired in memory (no ROS): the decentralised loop equals the batched runner.

This is the ROS stack's logic with the transport replaced by a queue, so it runs in
seconds; the same cores run inside the real nodes (test_ros_*.py).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from core_helpers import exercised, lossy_reference

from dhc_msgs_py import values
from dhc_ros.agent.core import AgentConfig, AgentCore
from dhc_ros.policy.action_selection import SelectionConfig
from dhc_ros.policy.inference import DHCPolicy
from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime.centralized import run_episode
from sim_world.instances import random_instance
from sim_world.node.world_core import WorldConfig, WorldCore
from sim_world.world import World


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
            if isinstance(m, values.CommMessage):
                if not self.drop("comm", m):
                    self.emit_world(self.world.on_comm(m, self.now))
            else:
                self.queue.append(("world_action", m))

    def run(self, max_events=10**7, join_delay=0.0, event_cost=0.0):
        """`join_delay`: seconds between the announcement and the agents' start; `event_cost`: time each event takes."""
        self.emit_world(self.world.start(self.now))
        self.now += join_delay
        for a in self.agents:
            self.world.on_ready(ready_of(a, episode=-1), self.now)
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
            self.now += event_cost
            if ev[0] == "agent_episode":
                a = ev[1]
                self.emit_agent(a.set_episode(ev[2], ev[3], self.now))
                self.emit_world(self.world.on_ready(ready_of(a), self.now))
            elif ev[0] == "agent_sensing":
                self.emit_agent(ev[1].on_sensing(ev[2], self.now))
            elif ev[0] == "agent_comm":
                self.emit_agent(ev[1].on_comms(ev[2], self.now))
            elif ev[0] == "world_action":
                self.emit_world(self.world.on_action(ev[1], self.now))
        raise AssertionError("simulation did not finish")


@pytest.fixture(scope="module")
def policy():
    # The shipped model: a network that acts (turns, meets, collides, solves), so an agent that
    # kept its memory across episodes or listened to every message in range would act otherwise.
    # Greedy, as in the paper, unless a test asks for the escape rule.
    return _with_selection(load_policy(backend="torch"), SelectionConfig())


def _instances(n_agents, count=2, size=12, seed=3, density=0.2):
    rng = np.random.default_rng(seed)
    return [random_instance(rng, size, n_agents, density, f"t{i}") for i in range(count)]


def _with_selection(policy, selection):
    p = DHCPolicy(policy.net, policy.metadata)
    p.selection = selection
    return p


@pytest.mark.parametrize("mode", ["greedy", "escape"])
def test_memory_loop_equals_centralized(policy, mode):
    # Crowded (10 agents on 9x9): the 2-nearest cap drops agents in radio range, agents collide, and
    # greedy leaves the second instance stuck at the step limit (escape frees it).
    instances = _instances(10, count=2, size=9, seed=5, density=0.2)
    team = _with_selection(policy, SelectionConfig(mode=mode, probability=0.5))
    world = WorldCore(instances, WorldConfig(random_seed=0, max_steps=40, seed=11))
    MemoryBus(world, [AgentCore(i, team) for i in range(10)]).run()
    assert len(world.results) == 2
    for k, (inst, res) in enumerate(zip(instances, world.results, strict=True)):
        ref = run_episode(team, inst, 40, seed=11, episode=k)
        np.testing.assert_array_equal(np.array(res["actions"]), ref.actions)
        np.testing.assert_array_equal(np.array(res["positions"]), ref.positions)
        assert res["success"] == ref.success and res["steps"] == ref.steps
        assert res["escapes"] == ref.escapes
        assert sum(res["msg_timeouts"]) == 0 and sum(res["action_timeouts"]) == 0
        assert res["messages_received_per_agent_tick"] >= 1
    seen = exercised(world.results, instances)
    assert seen["actions"] >= 4 and seen["collisions"] > 0 and seen["capped"] > 0, seen
    assert (seen["escapes"] > 0) == (mode == "escape"), seen


class OneTimeoutFromRoundStart(AgentCore):
    """The agent core's earlier patience: one timeout from each round's start (a suspect: its grace)."""

    def _deadline(self, j: int) -> float:
        grace = self.config.suspect_grace if j in self.suspects else self.config.msg_timeout
        return self._round_start + grace


def test_dropped_messages_equal_the_reference_fed_the_same_losses(policy):
    """The relay's seeded drops are skipped, each lost message once and nothing else: the trace equals
    the centralized network fed the same losses. The timeout (0.7 s) is no multiple of the bus's 0.5 s
    steps, so an agent that waits out a lost round-1 message sends round 2 (at 1.0 s) after its
    neighbours' round 2 began (at 0 s): the case where giving up one timeout after the round's start
    skipped that neighbour too."""
    (inst,) = _instances(8, count=1, size=8, seed=4, density=0.1)
    config = AgentConfig(msg_timeout=0.7, suspect_grace=0.7)  # a suspect waited for as long: no shorter grace

    def run(core):
        world = WorldCore([inst], WorldConfig(random_seed=0, max_steps=10, drop_probability=0.3, drop_seed=2))
        MemoryBus(world, [core(i, policy, config) for i in range(8)]).run()
        return world.results[0]

    res = run(AgentCore)
    ref, lost = lossy_reference(policy, inst, 10, 0.3, 2)
    np.testing.assert_array_equal(np.array(res["actions"]), ref)
    assert res["msg_timeouts"] == lost.tolist()
    assert sum(res["action_timeouts"]) == 0  # agents still answer every tick
    # Preconditions: losses happen and change the actions, and the earlier patience skips more here.
    assert lost.sum() > 0 and not np.array_equal(run_episode(policy, inst, 10).actions, ref)
    before = run(OneTimeoutFromRoundStart)
    assert sum(before["msg_timeouts"]) > lost.sum(), (before["msg_timeouts"], lost.tolist())


def test_dead_agent_stays_and_is_waited_for_once(policy):
    instances = _instances(4, count=1, size=8)
    world = WorldCore(instances, WorldConfig(random_seed=0, max_steps=8, action_timeout=2.0))
    # Its neighbours give up on its messages well before the world gives up on their actions.
    agents = [AgentCore(i, policy, AgentConfig(msg_timeout=0.5)) for i in range(4)]
    dead = agents[2]
    dead.on_sensing = lambda s, now: []  # never answers
    MemoryBus(world, agents).run()
    res = world.results[0]
    assert res["action_timeouts"] == [0, 0, 1, 0]  # lost after one timeout, not waited for again
    assert res["missing_actions"] == [0, 0, 8, 0]
    assert all(a[2] == 0 for a in res["actions"])
    assert all(p[2] == res["positions"][0][2] for p in res["positions"])


# ------------------------------------------------------------------ the relay's bundles


def _msg(sender, rnd=1, tick=0, episode=0, dim=4):
    return values.CommMessage(episode, tick, rnd, sender, np.full(dim, sender, dtype=np.float32))


# Agents 0, 1, 2 within range of each other, agent 3 far away.
POSITIONS = np.array([[0, 0], [0, 2], [3, 3], [20, 20]])


def test_relay_sends_one_bundle_per_receiver_and_round_when_complete():
    from sim_world.node.comm_relay import CommRelay

    relay = CommRelay(comm_range=4, bundle_wait=1.0)
    relay.set_tick(0, 0, POSITIONS)
    assert relay.route(_msg(0), 0.0) == []  # 1 and 2 still wait for the others in their range
    out = dict(relay.route(_msg(1), 0.1))
    assert list(out) == [2] and out[2].senders == [0, 1]  # 2 has all in its range; 0 and 1 wait for 2
    out = dict(relay.route(_msg(2), 0.2))
    assert sorted(out) == [0, 1]
    assert out[0].senders == [1, 2] and out[1].senders == [0, 2]
    np.testing.assert_array_equal(out[0].vectors[:, 0], [1, 2])
    assert relay.route(_msg(3), 0.3) == []  # nobody in range
    assert relay.counters.bundles == 3 and relay.counters.forwarded == 6 and relay.counters.partial == 0
    # Round 2 is a bundle of its own.
    assert dict(relay.route(_msg(0, rnd=2), 0.4)) == {}
    assert relay.flush(0.5) == []


def test_relay_waits_no_longer_than_bundle_wait_and_not_at_all_for_lost_senders():
    from sim_world.node.comm_relay import CommRelay

    relay = CommRelay(comm_range=4, bundle_wait=0.5)
    relay.set_tick(0, 0, POSITIONS)
    relay.route(_msg(0), 1.0)
    assert relay.next_deadline() == 1.5
    assert relay.flush(1.4) == []
    flushed = dict(relay.flush(1.5))  # agent 2 stayed silent: 1 gets what came
    assert flushed[1].senders == [0] and relay.counters.partial >= 1
    late = dict(relay.route(_msg(2), 2.0))  # ...and 2's message after it, alone
    assert late[1].senders == [2] and relay.counters.stragglers == 1
    # Next tick agent 2 is lost: nobody's bundle waits for it.
    relay.close_tick()
    relay.set_tick(0, 1, POSITIONS, expected=np.array([True, True, False, True]))
    assert dict(relay.route(_msg(0, tick=1), 3.0))[1].senders == [0]
    assert relay.next_deadline() is not None  # 2's bundle (from 0) still waits for 1


def test_relay_counts_late_apart_from_stale_and_drops_by_delivery():
    from sim_world.node.comm_relay import CommRelay

    relay = CommRelay(comm_range=4, bundle_wait=0.0)
    relay.set_tick(0, 5, POSITIONS)
    assert sorted(j for j, _ in relay.route(_msg(0, tick=5), 0.0)) == [1, 2]  # no bundling: alone, at once
    relay.close_tick()
    relay.route(_msg(1, tick=5), 0.1)  # its tick was resolved: late, harmless
    relay.route(_msg(1, tick=4), 0.1)
    relay.route(_msg(1, tick=9), 0.1)  # a tick not begun: stale
    relay.route(_msg(1, episode=3), 0.1)  # another episode: stale
    relay.route(_msg(7, tick=5), 0.1)  # no such agent: stale
    assert (relay.counters.late, relay.counters.stale) == (2, 3)

    def deliveries(order):
        r = CommRelay(comm_range=40, drop_probability=0.5, seed=3, bundle_wait=0.0)
        r.set_tick(0, 0, POSITIONS)
        got = set()
        for s in order:
            got |= {(s, j) for j, _ in r.route(_msg(s), 0.0)}
        return got, r.counters.dropped

    first, dropped = deliveries([0, 1, 2, 3])
    assert 0 < dropped < 12 and len(first) == 12 - dropped
    assert deliveries([3, 1, 0, 2])[0] == first  # the same deliveries whatever the arrival order


def test_world_reports_tick_rate_from_tick_zero_and_join_time_apart(policy):
    instances = _instances(3, count=1, size=8)
    world = WorldCore(instances, WorldConfig(random_seed=0, max_steps=6))
    MemoryBus(world, [AgentCore(i, policy) for i in range(3)]).run(join_delay=10.0, event_cost=0.01)
    (res,) = world.results
    assert res["join_s"] == pytest.approx(10.0, abs=0.05)  # start-up is not tick time...
    assert res["ticks_per_s"] == pytest.approx(res["steps"] / (res["wall_s"] - res["join_s"]), rel=1e-3)
    assert res["ticks_per_s"] > 1.0  # ...which, here, is 0.01 s per event


def test_a_gone_world_ends_the_episode_and_a_new_announcement_wins(policy):
    inst = _instances(2, count=1, size=8)[0]
    info = values.EpisodeInfo(0, 8, values.map_crc32(inst.grid), inst.grid.shape, inst.goals)
    agent = AgentCore(0, policy)
    agent.set_episode(info, inst.grid, 0.0)
    agent.tick = 6  # as if it had run ticks of this world
    assert agent.set_episode(info, inst.grid, 1.0) == [] and agent.tick == 6  # the same announcement again
    agent.forget_episode()  # the world went away
    assert agent.ready_episode == -1 and agent.tick is None
    agent.set_episode(info, inst.grid, 1.0)  # a restarted world announced episode 0 anew
    assert agent.ready_episode == 0 and agent.tick is None and agent.counters["episodes"] == 2
    agent.tick = 6
    moved = values.EpisodeInfo(0, 8, info.map_crc32, info.map_shape, inst.goals[::-1].copy())
    agent.set_episode(moved, inst.grid, 2.0)  # same id, other goals: a new episode
    assert agent.tick is None and agent.counters["episodes"] == 3


def ready_of(agent: AgentCore, episode: int | None = None) -> values.Ready:
    """What the agent node publishes for this core (`episode` -1: ready for none yet)."""
    net = agent.policy.config
    if episode == -1:
        ready = values.Ready(agent.agent_id, -1, True)
    else:
        ready = values.Ready(agent.agent_id, agent.ready_episode, True, key=agent.ready_key)
    ready.fingerprint, ready.message_dim, ready.rounds = net.fingerprint(), net.hidden_dim, net.comm_rounds
    return ready


def test_readiness_for_another_announcement_under_the_same_id_does_not_start_it(policy):
    """A restarted world numbers from 0 again: the agents' latched readiness for the old episode 0
    (another instance) must not start the new one before they have its map and goals."""
    new, old = _instances(3, count=2, size=8, seed=4)
    world = WorldCore([new], WorldConfig(random_seed=0, max_steps=5))
    (announced,) = [o[1] for o in world.start(0.0) if o[0] == "episode"]
    stale = values.EpisodeInfo(0, 5, values.map_crc32(old.grid), old.shape, old.goals)
    assert values.episode_key(stale) != values.episode_key(announced)
    agents = [AgentCore(i, policy) for i in range(3)]
    for a in agents:
        a.set_episode(stale, old.grid, 0.0)
        assert not any(o[0] == "sensing" for o in world.on_ready(ready_of(a), 0.1))
    out = []
    for a in agents:
        a.set_episode(announced, new.grid, 0.2)
        out = world.on_ready(ready_of(a), 0.3)
    assert sorted(o[1] for o in out if o[0] == "sensing") == [0, 1, 2]


def test_world_loads_only_the_instances_it_runs(saved_instances):
    from sim_world.instances import InstanceError
    from sim_world.node.world_core import load_instances

    path, every = saved_instances(3, count=5, size=10)
    chosen = load_instances(WorldConfig(instances=path, index=2, count=2))
    assert [i.name for i in chosen] == [every[2].name, every[3].name]
    assert len(load_instances(WorldConfig(instances=path, index=1, count=-1))) == 4
    with pytest.raises(InstanceError, match=r"index 5 outside 0\.\.4"):
        load_instances(WorldConfig(instances=path, index=5))


def test_agent_heuristic_window_equals_the_cores_windows(policy):
    from sim_world.sensing import windows

    inst = _instances(2, count=1, size=9)[0]
    agent = AgentCore(1, policy)
    agent.set_episode(values.EpisodeInfo(0, 5, values.map_crc32(inst.grid), inst.shape, inst.goals), inst.grid, 0.0)
    r = policy.config.fov_radius
    for row in range(9):
        for col in range(9):
            expected = windows(agent._heuristic, np.array([[row, col]]), r)[0]
            got = agent._heuristic_window(np.array([row, col]))
            assert got.dtype == expected.dtype and np.array_equal(got, expected), (row, col)


@pytest.mark.parametrize("same_run", [False, True])
def test_agents_start_over_with_a_world_that_restarted_the_same_episode(policy, same_run):
    """A restarted world is another run: its announcement of the same instance under the same episode
    number has another run id and key, so the agents begin a new episode. Should one announcement
    come again from tick 0 (same run id), the tick going back starts it over just as fresh."""
    instances = _instances(10, count=1, size=9, seed=5, density=0.2)
    agents = [AgentCore(i, policy) for i in range(10)]
    first = WorldCore(instances, WorldConfig(random_seed=0, max_steps=12))
    MemoryBus(first, agents).run()  # the agents end at tick 11, hidden state warm
    warm = np.stack([a.hidden for a in agents])
    again = WorldCore(instances, WorldConfig(random_seed=0, max_steps=12), run_id=first.run_id if same_run else None)
    assert (again.run_id == first.run_id) == same_run
    MemoryBus(again, agents).run()
    ref = run_episode(policy, instances[0], 12)
    np.testing.assert_array_equal(np.array(again.results[0]["actions"]), ref.actions)
    counts = (1, 1) if same_run else (0, 2)  # (restarts, episodes)
    assert all((a.counters["restarts"], a.counters["episodes"]) == counts for a in agents)
    # Precondition: had they kept their warm memory, they would have acted otherwise.
    world, hidden, kept = World(instances[0], 12), warm, []
    while not world.finished:
        out = policy.step(world.observe(), world.positions, hidden)
        hidden = out.hidden
        kept.append(out.actions)
        world.step(out.actions)
    assert not np.array_equal(np.array(kept), ref.actions), "the hidden state does not matter here: test nothing"


def test_the_world_takes_the_most_common_network_and_refuses_another_until_it_matches():
    """The join's fingerprint check in the core alone: agents 0 and 1 run one network, agent 2 another."""
    world = WorldCore(_instances(3, count=1), WorldConfig(random_seed=0, max_steps=5))
    world.start(0.0)

    def ready(agent: int, dim: int) -> values.Ready:
        return values.Ready(agent, 0, True, key=world.key, fingerprint=dim, message_dim=dim, rounds=2)

    for i in (2, 0):  # the odd one first: the majority still decides
        world.on_ready(ready(i, 128 if i == 2 else 256), 0.1)
    out = world.on_ready(ready(1, 256), 0.2)
    assert world.refused == {2: (128, 128, 2)} and world.state == values.STATE_RUNNING
    assert any(k == "log" and text.startswith("REFUSED agent 2: its network") for k, text, *_ in out)
    assert sorted(o[1] for o in out if o[0] == "sensing") == [0, 1]  # nothing for the refused agent
    stale = world.relay.counters.stale
    world.on_comm(values.CommMessage(0, 0, 1, 2, np.zeros(256, np.float32)), 0.3)  # a refused sender's
    world.on_comm(values.CommMessage(0, 0, 1, 0, np.zeros(128, np.float32)), 0.3)  # a wrong length
    assert world.relay.counters.stale == stale + 2
    world.on_ready(ready(2, 256), 0.4)  # restarted with the others' network
    assert world.refused == {}
