"""Decentralised equals batched: the per-agent API, run for every agent with only its own
sensing and its neighbours' messages, reproduces `DHCPolicy.step`."""

from __future__ import annotations

import numpy as np
import pytest
from core_helpers import SMALL_CONFIG

from dhc_ros.policy.inference import DHCPolicy, greedy
from sim_world.instances import random_instance
from sim_world.sensing import select_neighbours, sensed_agents
from sim_world.world import World

ATOL = 1e-5


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def paper_policy():
    return DHCPolicy.untrained(seed=3)


def per_agent_tick(policy: DHCPolicy, world: World, hidden: list[np.ndarray]):
    """One tick the way agent nodes run it: each agent knows its observation, the ids and
    offsets of the agents it senses, and the messages its neighbours send it each round."""
    obs = world.observe()
    neighbours = [select_neighbours(sensed_agents(world.positions, i)) for i in range(world.num_agents)]
    messages = [policy.encode(obs[i], hidden[i]) for i in range(world.num_agents)]
    empty = np.zeros((0, policy.config.hidden_dim), dtype=np.float32)
    for _ in range(policy.config.comm_rounds):
        # Each agent combines what its neighbours sent this round; all update together.
        sent = messages
        messages = [
            policy.comm_round(sent[i], np.stack([sent[j] for j in nbrs]) if nbrs else empty)
            for i, nbrs in enumerate(neighbours)
        ]
    q = np.stack([policy.q_values(m) for m in messages])
    return q, messages, neighbours


def check_actions_agree(actions, q_batched, q_agent):
    """Same argmax; where two actions are within float noise of each other either may win."""
    agent_actions = greedy(q_agent)
    for i in np.flatnonzero(agent_actions != actions):
        top = q_batched[i].max()
        assert top - q_batched[i, agent_actions[i]] < 2 * ATOL, f"agent {i}: actions differ without a near tie"


@pytest.mark.parametrize(
    ("agents", "size", "seed"),
    [(1, 10, 0), (2, 6, 1), (3, 8, 2), (8, 10, 3), (16, 12, 4), (33, 14, 5), (64, 16, 6), (64, 40, 7)],
)
def test_per_agent_api_equals_batched_step(paper_policy, agents, size, seed):
    policy = paper_policy
    inst = random_instance(seed, size, agents, 0.2)
    world = World(inst)
    hidden_b = policy.initial_hidden(agents)
    hidden_a = list(policy.initial_hidden(agents))
    counts = np.zeros(3, dtype=int)
    for _tick in range(3):
        out = policy.step(world.observe(), world.positions, hidden_b)
        q_a, messages, neighbours = per_agent_tick(policy, world, hidden_a)
        for i, nbrs in enumerate(neighbours):
            assert sorted(nbrs) == np.flatnonzero(out.neighbours[i]).tolist()
            counts[len(nbrs)] += 1
        np.testing.assert_allclose(q_a, out.q_values, atol=ATOL, rtol=0)
        np.testing.assert_allclose(np.stack(messages), out.hidden, atol=ATOL, rtol=0)
        check_actions_agree(out.actions, out.q_values, q_a)
        assert out.actions.dtype == np.int64 and out.q_values.shape == (agents, 5)
        hidden_b, hidden_a = out.hidden, messages
        world.step(out.actions)
    if (agents, size) == (64, 40):
        assert counts.all(), f"agents with 0, 1 and 2 neighbours all occur: {counts}"


def test_no_neighbour_keeps_its_message(paper_policy):
    rng = np.random.default_rng(0)
    own = rng.standard_normal(256).astype(np.float32)
    np.testing.assert_array_equal(paper_policy.comm_round(own, np.zeros((0, 256))), own)
    # One neighbour changes it, and the order of neighbours does not matter.
    a, b = rng.standard_normal((2, 256)).astype(np.float32)
    one = paper_policy.comm_round(own, a[None])
    assert not np.allclose(one, own)
    np.testing.assert_allclose(
        paper_policy.comm_round(own, np.stack([a, b])), paper_policy.comm_round(own, np.stack([b, a])), atol=1e-6
    )


def test_attention_masks_out_non_neighbours():
    # Batched over a group, an agent's result depends only on itself and its neighbours.
    policy = DHCPolicy.untrained(seed=1, config=SMALL_CONFIG)
    rng = np.random.default_rng(1)
    obs = (rng.random((3, 6, 9, 9)) < 0.3).astype(np.float32)
    hidden = rng.standard_normal((3, 16)).astype(np.float32)
    positions = np.array([[0, 0], [0, 1], [20, 20]])
    out = policy.step(obs, positions, hidden)
    obs2 = obs.copy()
    obs2[2] = 1 - obs2[2]
    out2 = policy.step(obs2, positions, hidden)
    np.testing.assert_array_equal(out.q_values[:2], out2.q_values[:2])
    assert not np.allclose(out.q_values[2], out2.q_values[2])
    # Agent 2 has no neighbour: its message is the GRU output, unchanged by communication.
    e = policy.encode(obs[2], hidden[2])
    np.testing.assert_allclose(out.hidden[2], e, atol=1e-6)


def test_greedy_breaks_ties_to_the_lowest_action():
    assert greedy(np.array([[0.5, 1.0, 1.0, 0.2, 1.0]])).tolist() == [1]
    assert greedy(np.zeros((2, 5))).tolist() == [0, 0]


def test_float64_and_list_inputs_are_accepted(paper_policy):
    # Messages decoded from ROS or read from traces may arrive as float64 or lists.
    rng = np.random.default_rng(2)
    obs = (rng.random((2, 6, 9, 9)) < 0.3).astype(np.float32)
    hidden = rng.standard_normal((2, 256)).astype(np.float32)
    positions = np.array([[3, 3], [3, 4]])
    ref = paper_policy.step(obs, positions, hidden)
    out = paper_policy.step(obs.astype(np.float64), positions, hidden.astype(np.float64))
    np.testing.assert_array_equal(out.q_values, ref.q_values)
    e = paper_policy.encode(obs[0], hidden[0])
    np.testing.assert_array_equal(paper_policy.encode(obs[0].astype(np.float64), hidden[0].tolist()), e)
    nbr = hidden[1:]
    np.testing.assert_array_equal(
        paper_policy.comm_round(e.astype(np.float64), nbr.astype(np.float64)), paper_policy.comm_round(e, nbr)
    )
    np.testing.assert_array_equal(paper_policy.q_values(e.tolist()), paper_policy.q_values(e))
