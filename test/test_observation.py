"""Observation windows `(n, 6, 9, 9)` against a cell-by-cell reading of the spec."""

from __future__ import annotations

import numpy as np
from core_helpers import plain_heuristic, worlds
from hypothesis import given, settings

from sim_world.instances import make_instance
from sim_world.sensing import FOV_RADIUS, heuristic_maps, local_sensing, observe, windows
from sim_world.world import World


def plain_observation(grid, positions, goals, radius=FOV_RADIUS):
    """The spec, one cell at a time: off-map cells are 0 in every channel."""
    h, w = grid.shape
    k = 2 * radius + 1
    occupied = {tuple(p) for p in positions.tolist()}
    out = np.zeros((len(positions), 6, k, k), dtype=np.float32)
    for i, (x, y) in enumerate(positions.tolist()):
        heur = plain_heuristic(grid, tuple(goals[i]))
        for a in range(k):
            for b in range(k):
                r, c = x - radius + a, y - radius + b
                if not (0 <= r < h and 0 <= c < w):
                    continue
                out[i, 0, a, b] = (r, c) in occupied and (r, c) != (x, y)
                out[i, 1, a, b] = grid[r, c]
                out[i, 2:, a, b] = heur[:, r, c]
    return out


@settings(max_examples=60, deadline=None)
@given(worlds(max_side=12, max_agents=10))
def test_matches_plain_observation(world):
    grid, positions = world
    goals = positions[::-1].copy()  # any free cells will do as goals
    obs = observe(grid, positions, heuristic_maps(grid, goals))
    assert obs.shape == (len(positions), 6, 9, 9)
    assert obs.dtype == np.float32
    np.testing.assert_array_equal(obs, plain_observation(grid, positions, goals))
    # The agent is at the centre: its own cell is 0 in channel 0, free in channel 1.
    assert (obs[:, 0, 4, 4] == 0).all()
    assert (obs[:, 1, 4, 4] == 0).all()


def test_off_map_is_zero_in_every_channel_near_a_corner():
    grid = np.ones((6, 7), dtype=np.uint8)  # all obstacles but a corridor, so 0 off the map stands out
    grid[0, :] = 0
    grid[:, 0] = 0
    starts = np.array([[0, 0], [0, 2], [3, 0]])
    goals = np.array([[0, 6], [5, 0], [0, 1]])
    inst = make_instance(grid, starts, goals, "corner")
    world = World(inst)
    obs = world.observe()
    o = obs[0]  # agent 0 stands in the top-left corner
    assert not o[:, :4, :].any(), "rows above the map must be 0 in all channels"
    assert not o[:, :, :4].any(), "columns left of the map must be 0 in all channels"
    # Inside the map the window is the map itself, shifted by the radius.
    np.testing.assert_array_equal(o[1, 4:, 4:], grid[:5, :5])
    assert o[0, 4, 6] == 1 and o[0, 7, 4] == 1 and o[0].sum() == 2
    # Heuristic towards (0, 6): right along the top row, up the left column, never down or left.
    assert o[5, 4, 4:].tolist() == [1, 1, 1, 1, 1]
    assert o[2, 5:, 4].tolist() == [1, 1, 1, 1]
    assert o[2].sum() == 4 and o[5].sum() == 5
    assert not o[3].any() and not o[4].any()
    # Off-map is 0 also far from a corner: agent 2 at (3, 0) sees nothing left of column 0.
    assert not obs[2, :, :, :4].any()
    np.testing.assert_array_equal(world.sensing(), obs[:, :2])
    np.testing.assert_array_equal(local_sensing(grid, starts), obs[:, :2])


def test_windows_per_agent_and_shared_planes():
    rng = np.random.default_rng(3)
    planes = rng.integers(1, 9, size=(2, 5, 6))
    positions = np.array([[0, 0], [4, 5], [2, 3]])
    shared = windows(planes, positions, radius=2)
    assert shared.shape == (3, 2, 5, 5)
    np.testing.assert_array_equal(shared[2], planes[:, 0:5, 1:6])
    assert (shared[0, :, :2] == 0).all() and (shared[0, :, 2:, 2:] == planes[:, :3, :3]).all()
    per_agent = windows(np.stack([planes, planes + 10, planes + 20]), positions, radius=2)
    np.testing.assert_array_equal(per_agent[1][shared[1] > 0], shared[1][shared[1] > 0] + 10)
    np.testing.assert_array_equal(per_agent[1][shared[1] == 0], 0)
