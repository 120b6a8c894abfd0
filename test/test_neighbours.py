"""The spec's neighbour rule: k nearest over all agents first, then the field-of-view test."""

from __future__ import annotations

import math

import numpy as np
from core_helpers import worlds
from hypothesis import given, settings

from sim_world.sensing import SENSING_RADIUS, neighbour_mask, select_neighbours, sensed_agents


def plain_neighbours(positions, i, k=2, radius=4):
    """Straight from the spec: rank every other agent by (Euclidean distance, id), keep k, then
    drop those outside the window."""
    x, y = positions[i]
    ranked = sorted((math.dist((x, y), positions[j]), j) for j in range(len(positions)) if j != i)
    return [j for _, j in ranked[:k] if max(abs(positions[j][0] - x), abs(positions[j][1] - y)) <= radius]


def neighbours_of(positions, i):
    return select_neighbours(sensed_agents(np.array(positions), i))


def test_spec_example_agent_outside_window_takes_a_place():
    # 1 is adjacent; 2 is 5 rows away in a straight line (distance 5, outside the window);
    # 3 sits in the window's corner (distance 5.66). 2 outranks 3, then the window drops it.
    positions = [(10, 10), (10, 11), (15, 10), (14, 14)]
    assert neighbours_of(positions, 0) == [1]
    assert np.flatnonzero(neighbour_mask(np.array(positions))[0]).tolist() == [1]
    assert [a for a, _, _ in sensed_agents(np.array(positions), 0)] == [1, 2, 3]
    # Without agent 2 nearby, the corner agent is a neighbour.
    positions[2] = (30, 30)
    assert neighbours_of(positions, 0) == [1, 3]
    assert np.flatnonzero(neighbour_mask(np.array(positions))[0]).tolist() == [1, 3]


def test_sensing_reaches_chebyshev_five_only():
    positions = np.array([[10, 10], [15, 15], [16, 10], [10, 4], [5, 6]])
    assert sensed_agents(positions, 0) == [(1, 5, 5), (4, -5, -4)]
    assert SENSING_RADIUS == 5


def test_ties_go_to_the_lower_id():
    # Four agents all at distance 1; only two places.
    positions = np.array([[5, 5], [5, 6], [4, 5], [5, 4], [6, 5]])
    assert neighbours_of(positions, 0) == [1, 2]
    mask = neighbour_mask(positions)
    assert np.flatnonzero(mask[0]).tolist() == [1, 2]
    # Renumbered so that the lower ids sit on the other side.
    positions = np.array([[5, 5], [6, 5], [5, 4], [4, 5], [5, 6]])
    assert neighbours_of(positions, 0) == [1, 2]
    # A tie at the boundary between a diagonal pair: distance sqrt(2) each.
    positions = np.array([[5, 5], [6, 6], [4, 4], [6, 4]])
    assert neighbours_of(positions, 0) == [1, 2]
    assert select_neighbours([(9, 1, 1), (3, -1, -1), (4, 1, -1)]) == [3, 4]


def test_relation_is_not_symmetric():
    # 0 has 1 and 2 at distance 1; 3 is 3 columns away and counts 0 among its two nearest.
    positions = np.array([[0, 0], [0, 1], [1, 0], [0, 3]])
    mask = neighbour_mask(positions)
    assert np.flatnonzero(mask[0]).tolist() == [1, 2]
    assert np.flatnonzero(mask[3]).tolist() == [0, 1]
    assert neighbours_of(positions, 3) == [1, 0]  # by rank: 1 at distance 2, then 0 at 3
    assert mask[3, 0] and not mask[0, 3]


def test_lone_agent_and_pair():
    assert neighbour_mask(np.array([[3, 3]])).tolist() == [[False]]
    assert neighbours_of([(3, 3)], 0) == []
    mask = neighbour_mask(np.array([[3, 3], [3, 7]]))
    assert mask.tolist() == [[False, True], [True, False]]
    assert not neighbour_mask(np.array([[3, 3], [3, 8]])).any()


@settings(max_examples=150, deadline=None)
@given(worlds(max_side=16, max_agents=40, obstacle_weight=0))
def test_batched_rule_equals_per_agent_rule(world):
    _, positions = world
    mask = neighbour_mask(positions)
    assert not mask.diagonal().any()
    assert (mask.sum(1) <= 2).all()
    pos = [tuple(p) for p in positions.tolist()]
    for i in range(len(pos)):
        chosen = neighbours_of(positions, i)
        assert chosen == plain_neighbours(pos, i)
        assert sorted(chosen) == np.flatnonzero(mask[i]).tolist()
        # Knowing agents up to Chebyshev 5 decides it exactly: knowing everyone changes nothing.
        everyone = sensed_agents(positions, i, radius=10**6)
        assert select_neighbours(everyone) == chosen
