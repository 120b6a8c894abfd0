"""Shortest-path distances to each agent's goal and DHC's four heuristic channels.

BFS runs for all goals at once as a wavefront of boolean arrays, one numpy
operation per distance level instead of a Python loop per cell.
"""

import numpy as np

# Distance of obstacles and of cells that cannot reach the goal.
UNREACHABLE = np.iinfo(np.int32).max


def bfs_distances(grid: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """`(n, H, W)` int32: 4-connected distance of every cell to each goal, obstacles block.

    Obstacles and cells cut off from a goal hold `UNREACHABLE`.
    """
    free = np.asarray(grid) == 0
    goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
    n = goals.shape[0]
    h, w = free.shape
    dist = np.full((n, h, w), UNREACHABLE, dtype=np.int32)
    frontier = np.zeros((n, h, w), dtype=bool)
    frontier[np.arange(n), goals[:, 0], goals[:, 1]] = True
    frontier &= free[None]
    visited = frontier.copy()
    dist[frontier] = 0
    level = 0
    grown = np.empty_like(frontier)
    while True:
        level += 1
        grown[:] = False
        grown[:, 1:, :] |= frontier[:, :-1, :]
        grown[:, :-1, :] |= frontier[:, 1:, :]
        grown[:, :, 1:] |= frontier[:, :, :-1]
        grown[:, :, :-1] |= frontier[:, :, 1:]
        grown &= free[None]
        grown &= ~visited
        if not grown.any():
            return dist
        visited |= grown
        dist[grown] = level
        frontier, grown = grown, frontier


def heuristic_channels(dist: np.ndarray) -> np.ndarray:
    """`(n, 4, H, W)` bool from `bfs_distances`: channel k (up, down, left, right) is 1 at a
    cell iff its neighbour in direction k is exactly one step closer to the goal.

    Obstacles, unreachable cells and (through zero padding later) off-map cells are 0.
    """
    dist = np.asarray(dist)
    if dist.ndim == 2:
        return heuristic_channels(dist[None])[0]
    n, h, w = dist.shape
    target = dist.astype(np.int64) - 1  # an unreachable cell's target never matches a distance
    out = np.zeros((n, 4, h, w), dtype=bool)
    out[:, 0, 1:, :] = dist[:, :-1, :] == target[:, 1:, :]
    out[:, 1, :-1, :] = dist[:, 1:, :] == target[:, :-1, :]
    out[:, 2, :, 1:] = dist[:, :, :-1] == target[:, :, 1:]
    out[:, 3, :, :-1] = dist[:, :, 1:] == target[:, :, :-1]
    out &= (dist < UNREACHABLE)[:, None]
    return out


def heuristic_maps(grid: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Heuristic channels `(n, 4, H, W)` bool for every agent's goal on a static map."""
    return heuristic_channels(bfs_distances(grid, goals))
