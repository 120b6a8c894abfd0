"""BFS distances and heuristic channels against a plain per-cell BFS."""

from __future__ import annotations

import numpy as np
from core_helpers import parse_world, plain_bfs, plain_heuristic, worlds
from hypothesis import given, settings

from sim_world.sensing import UNREACHABLE, bfs_distances, heuristic_channels, heuristic_maps


def expected_distances(grid, goal):
    dist = np.full(grid.shape, UNREACHABLE, dtype=np.int64)
    for cell, d in plain_bfs(grid, goal).items():
        dist[cell] = d
    return dist


@settings(max_examples=150, deadline=None)
@given(worlds(max_side=9, max_agents=5, obstacle_weight=2))
def test_matches_plain_bfs(world):
    grid, goals = world
    dist = bfs_distances(grid, goals)
    channels = heuristic_channels(dist)
    assert dist.shape == (len(goals), *grid.shape)
    assert dist.dtype == np.int32
    assert channels.shape == (len(goals), 4, *grid.shape)
    for i, goal in enumerate(map(tuple, goals.tolist())):
        np.testing.assert_array_equal(dist[i], expected_distances(grid, goal))
        np.testing.assert_array_equal(channels[i], plain_heuristic(grid, goal))
    np.testing.assert_array_equal(heuristic_maps(grid, goals), channels)


def test_random_40x40_maps():
    rng = np.random.default_rng(7)
    for _ in range(3):
        grid = (rng.random((40, 40)) < 0.3).astype(np.uint8)
        free = np.argwhere(grid == 0)
        goals = free[rng.choice(len(free), 6, replace=False)]
        channels = heuristic_maps(grid, goals)
        for i, goal in enumerate(map(tuple, goals.tolist())):
            np.testing.assert_array_equal(channels[i], plain_heuristic(grid, goal))


def test_unreachable_pocket_and_goal_cell():
    grid, goals = parse_world(
        [
            "..#..",
            ".0#..",
            "###..",
            ".....",
            ".....",
        ]
    )
    dist = bfs_distances(grid, goals)[0]
    channels = heuristic_channels(dist)  # a single (H, W) map gives (4, H, W)
    assert channels.shape == (4, 5, 5)
    # The pocket round the goal is reachable; everything behind the wall is not.
    np.testing.assert_array_equal(dist[:2, :2], [[2, 1], [1, 0]])
    assert (dist[:, 3:] == UNREACHABLE).all()
    assert (dist[3:] == UNREACHABLE).all()
    assert (dist[grid == 1] == UNREACHABLE).all()
    # Unreachable and obstacle cells have no direction; the goal cell has none either.
    assert not channels[:, :, 3:].any()
    assert not channels[:, 3:].any()
    assert not channels[:, grid == 1].any()
    assert not channels[:, 1, 1].any()
    # (0, 0) is two steps away, and both down and right lead one step closer.
    np.testing.assert_array_equal(channels[:, 0, 0], [0, 1, 0, 1])
    np.testing.assert_array_equal(channels[:, 0, 1], [0, 1, 0, 0])
    np.testing.assert_array_equal(channels[:, 1, 0], [0, 0, 0, 1])


def test_goal_on_obstacle_reaches_nothing():
    grid = np.array([[0, 1], [0, 0]], dtype=np.uint8)
    dist = bfs_distances(grid, np.array([[0, 1]]))
    assert (dist == UNREACHABLE).all()
    assert not heuristic_channels(dist).any()
