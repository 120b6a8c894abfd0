"""Tests that kill mutants of `dhc_ros.agent.core` the rest of the suite let survive (found by
`benchmarks/mutation_score.py`): the counters, the patience boundary and which buffered messages
a tick keeps. Two cores with an untrained network, wired by hand."""

from __future__ import annotations

import numpy as np
import pytest

from dhc_msgs_py.values import ActionMessage, CommMessage, EpisodeInfo, Sensing, map_crc32
from dhc_ros.agent.core import AgentConfig, AgentCore
from dhc_ros.policy.inference import DHCPolicy
from sim_world.sensing import heuristic_maps, local_sensing, observe

GRID = np.zeros((8, 8), dtype=np.uint8)
POS = np.array([[2, 2], [2, 3]])  # side by side: each is the other's neighbour
GOALS = np.array([[6, 6], [6, 1]])
INFO = EpisodeInfo(0, 20, map_crc32(GRID), GRID.shape, GOALS, seed=0)
TIMEOUT = 1.0


@pytest.fixture(scope="module")
def policy():
    return DHCPolicy.untrained(0)


def sensing(agent: int, tick: int, alone: bool = False) -> Sensing:
    window = local_sensing(GRID, POS)[agent]
    other = 1 - agent
    rel = POS[other] - POS[agent]
    others = [] if alone else [(other, int(rel[0]), int(rel[1]))]
    return Sensing(INFO.episode, tick, agent, POS[agent].copy(), window, others)


def core(policy, agent: int, timeout: float = TIMEOUT) -> AgentCore:
    c = AgentCore(agent, policy, AgentConfig(msg_timeout=timeout, suspect_grace=timeout))
    assert c.set_episode(INFO, GRID, 0.0) == []
    return c


def comms(out) -> list[CommMessage]:
    return [m for m in out if isinstance(m, CommMessage)]


def actions(out) -> list[ActionMessage]:
    return [m for m in out if isinstance(m, ActionMessage)]


def test_counters_start_at_zero_and_count_each_event_once(policy):
    """Every counter starts at 0 and each tick, abandoned tick and restart adds exactly 1."""
    a = core(policy, 0)
    assert a.counters == {
        "ticks": 0,
        "skipped": 0,
        "abandoned": 0,
        "stale": 0,
        "episodes": 1,
        "restarts": 0,
        "malformed": 0,
    }
    for t in range(3):
        assert len(actions(a.on_sensing(sensing(0, t, alone=True), 0.0))) == 1
    assert a.counters["ticks"] == 3
    a.on_sensing(sensing(0, 3), 0.0)  # waits for agent 1, which never speaks
    a.on_sensing(sensing(0, 4), 0.0)  # abandons tick 3
    a.on_sensing(sensing(0, 5), 0.0)  # abandons tick 4
    assert a.counters["abandoned"] == 2
    a.on_sensing(sensing(0, 0, alone=True), 0.0)  # an earlier tick: the world started over
    a.on_sensing(sensing(0, 1, alone=True), 0.0)
    a.on_sensing(sensing(0, 0, alone=True), 0.0)  # and again
    assert a.counters["restarts"] == 2
    assert a.counters["abandoned"] == 2  # a restart while idle abandons nothing
    assert a.counters["ticks"] == 6
    assert a.counters["malformed"] == 0


def test_a_neighbour_is_given_up_exactly_at_the_timeout(policy):
    """The wait ends at `round start + msg_timeout`, not one event later."""
    a = core(policy, 0)
    out = a.on_sensing(sensing(0, 0), 10.0)
    assert [m.round for m in comms(out)] == [1] and a.waiting
    assert a.next_deadline() == 10.0 + TIMEOUT
    assert a.on_timer(10.0 + TIMEOUT / 2) == []
    out = a.on_timer(10.0 + TIMEOUT)  # round 1 given up, round 2 opened at that time
    assert [m.round for m in comms(out)] == [2]
    out = a.on_timer(10.0 + 2 * TIMEOUT)  # now a suspect: at most suspect_grace, here == TIMEOUT
    assert len(actions(out)) == 1 and actions(out)[0].skipped == 2


def test_round_two_waits_until_two_timeouts_after_the_tick_began(policy):
    """A neighbour may itself wait out round 1 before it sends round 2: a round 2 that opened at once
    waits until two timeouts after the tick began; one that opened late, a full timeout after that."""
    t = 0.5  # not 1: a timeout multiplied and one divided would give the same deadlines
    for heard_at, deadline in ((10.0, 10.0 + 2 * t), (10.0 + 1.5 * t, 10.0 + 2.5 * t)):
        a, b = core(policy, 0, t), core(policy, 1, t)
        b_round1 = comms(b.on_sensing(sensing(1, 0), 10.0))[:1]
        a.on_sensing(sensing(0, 0), 10.0)
        assert [m.round for m in comms(a.on_comms(b_round1, heard_at))] == [2]
        assert a.next_deadline() == deadline
        assert a.on_timer(deadline - 0.01) == []
        (act,) = actions(a.on_timer(deadline))
        assert act.skipped == 1


def test_a_tick_without_messages_equals_a_lone_agent(policy):
    """An agent whose only neighbour never spoke updates its message as if it had no neighbour."""
    a, lone = core(policy, 0), core(policy, 0)
    a.on_sensing(sensing(0, 0), 0.0)
    a.on_timer(TIMEOUT)
    out = a.on_timer(2 * TIMEOUT)
    ref = lone.on_sensing(sensing(0, 0, alone=True), 0.0)
    assert actions(out)[0].action == actions(ref)[0].action
    np.testing.assert_array_equal(a.hidden, lone.hidden)
    # and that is the spec's rule: without neighbours the encoded message is kept through every round
    obs = observe(GRID, POS, heuristic_maps(GRID, GOALS))[0]
    np.testing.assert_array_equal(lone.hidden, policy.encode(obs, policy.initial_hidden(1)[0]))


def test_a_message_for_a_finished_tick_is_counted_stale_and_ignored(policy):
    """A late copy of a message for the tick the agent already acted on changes nothing."""
    a = core(policy, 0)
    a.on_sensing(sensing(0, 0, alone=True), 0.0)
    hidden = a.hidden.copy()
    late = CommMessage(INFO.episode, 0, 1, 1, np.ones_like(hidden))
    assert a.on_comm(late, 1.0) == []
    assert a.counters["stale"] == 1
    np.testing.assert_array_equal(a.hidden, hidden)


def _two_ticks(a: AgentCore, b: AgentCore, first_tick: int):
    """Tick `first_tick` of two neighbours where b's round-1 message reaches a before a's sensing."""
    b_out = b.on_sensing(sensing(1, first_tick), 0.0)
    for m in comms(b_out):
        assert a.on_comm(m, 0.0) == []  # early: kept for the tick to come
    a_out = a.on_sensing(sensing(0, first_tick), 0.0)
    # a had b's round-1 message already: round 1 is done at once, round 2 opens.
    assert [m.round for m in comms(a_out)] == [1, 2]
    b_out = b.on_comms(comms(a_out)[:1], 0.0)
    assert [m.round for m in comms(b_out)] == [2]
    out = a.on_comms(comms(b_out), 0.0)
    b.on_comms(comms(a_out)[1:], 0.0)
    (act,) = actions(out)
    assert act.skipped == 0 and act.received == 3  # its sensing and two messages
    return act


def test_messages_that_come_before_their_sensing_are_used(policy):
    """A neighbour's message for a tick not yet sensed is kept: at tick 0, and after a finished tick."""
    a, b = core(policy, 0), core(policy, 1)
    _two_ticks(a, b, 0)
    assert not a.waiting
    _two_ticks(a, b, 1)  # a is idle after tick 0 when b's tick-1 message comes
    assert a.counters["skipped"] == 0


def test_a_restarted_world_keeps_the_messages_of_the_tick_it_restarts_at(policy):
    """After the world starts the episode over, messages already received for that tick still count."""
    a, b = core(policy, 0), core(policy, 1)
    for t in range(4):
        a.on_sensing(sensing(0, t, alone=True), 0.0)
        b.on_sensing(sensing(1, t, alone=True), 0.0)
    b.on_sensing(sensing(1, 0), 0.0)  # b restarts first
    b_round1 = CommMessage(INFO.episode, 0, 1, 1, b.message)
    a.on_comm(b_round1, 0.0)  # for a, tick 0 is in the past (stale but kept)
    out = a.on_sensing(sensing(0, 0), 0.0)  # a restarts at tick 0
    assert a.counters["restarts"] == 1
    assert [m.round for m in comms(out)] == [1, 2]  # b's round-1 message was kept
