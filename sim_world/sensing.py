"""What an agent perceives: its field-of-view window, its heuristic channels, its neighbours.

One module for the three, because the world (which sends each agent its sensing), the agent
(which assembles its observation and picks whom to listen to) and the trainers must agree on
them exactly; each half importing its own copy is how they drift apart.

Observation of agent i: `(6, 9, 9)` float, centred on the agent. Channels: 0 other agents,
1 obstacles, 2-5 heuristic up/down/left/right. Cells off the map are 0 in every channel: the
reference pads with zeros, so off-map looks free to the network, and checkpoints trained that
way depend on it.

Heuristic: BFS runs for all goals at once as a wavefront of boolean arrays, one numpy operation
per distance level instead of a Python loop per cell.

Neighbours: j is a neighbour of i when j is among the `k` agents nearest to i (Euclidean, over
all agents, ties to the lower id) and inside i's field of view (Chebyshev <= radius). The
ranking runs before the window test, so an agent just outside the window can take a place and
lower the count; agents up to Chebyshev radius + 1 decide it exactly. Squared distances are
integers, so ranking by `(d^2, id)` is exact.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

# --------------------------------------------------------------------------- window

FOV_RADIUS = 4
OBS_CHANNELS = 6


def windows(planes: np.ndarray, positions: np.ndarray, radius: int = FOV_RADIUS) -> np.ndarray:
    """Zero-padded `(2r+1, 2r+1)` windows of `planes` centred on each position.

    `planes` is `(C, H, W)` shared by all agents (returns `(n, C, k, k)`) or `(n, C, H, W)`
    one stack per agent (agent i reads its own stack).
    """
    positions = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    n = positions.shape[0]
    k = 2 * radius + 1
    per_agent = planes.ndim == 4
    pad = [(0, 0)] * (planes.ndim - 2) + [(radius, radius), (radius, radius)]
    padded = np.pad(planes, pad)
    offs = np.arange(k)
    rows = (positions[:, 0, None] + offs)[:, None, :, None]  # padded coordinates: +r -r cancel
    cols = (positions[:, 1, None] + offs)[:, None, None, :]
    chans = np.arange(planes.shape[-3])[None, :, None, None]
    if per_agent:
        return padded[np.arange(n)[:, None, None, None], chans, rows, cols]
    return padded[chans, rows, cols]


def agent_plane(shape: tuple[int, int], positions: np.ndarray) -> np.ndarray:
    """`(H, W)` uint8 with 1 where an agent stands."""
    plane = np.zeros(shape, dtype=np.uint8)
    positions = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    plane[positions[:, 0], positions[:, 1]] = 1
    return plane


def local_sensing(grid: np.ndarray, positions: np.ndarray, radius: int = FOV_RADIUS) -> np.ndarray:
    """`(n, 2, k, k)`: what each agent senses itself, channel 0 other agents, 1 obstacles."""
    planes = np.stack([agent_plane(grid.shape, positions), np.asarray(grid, dtype=np.uint8)])
    sensed = windows(planes, positions, radius)
    sensed[:, 0, radius, radius] = 0
    return sensed


def observe(grid: np.ndarray, positions: np.ndarray, heuristic: np.ndarray, radius: int = FOV_RADIUS) -> np.ndarray:
    """`(n, 6, k, k)` float32 observations of all agents (`heuristic` is `(n, 4, H, W)`)."""
    return assemble(local_sensing(grid, positions, radius), windows(heuristic, positions, radius))


def assemble(sensing: np.ndarray, heuristic_windows: np.ndarray) -> np.ndarray:
    """Stack sensing `(..., 2, k, k)` and heuristic windows `(..., 4, k, k)` into float32."""
    return np.concatenate([sensing, heuristic_windows], axis=-3).astype(np.float32)


# --------------------------------------------------------------------------- heuristic channels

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


# --------------------------------------------------------------------------- neighbour rule

SENSING_RADIUS = 5  # Chebyshev range an agent must know of others to apply the rule exactly


def neighbour_mask(positions: np.ndarray, k: int = 2, radius: int = 4) -> np.ndarray:
    """`(n, n)` bool, `[i, j]` True when j is a neighbour of i (diagonal False)."""
    pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    n = pos.shape[0]
    diff = pos[None, :, :] - pos[:, None, :]
    d2 = (diff**2).sum(-1)
    key = d2 * n + np.arange(n)[None, :]  # exact lexicographic (d^2, id)
    np.fill_diagonal(key, -1)  # self first, then the k nearest others
    order = np.argsort(key, axis=1, kind="stable")[:, 1 : k + 1]
    mask = np.zeros((n, n), dtype=bool)
    mask[np.arange(n)[:, None], order] = True
    mask &= np.abs(diff).max(-1) <= radius
    np.fill_diagonal(mask, False)
    return mask


def select_neighbours(others: Iterable[tuple[int, int, int]], k: int = 2, radius: int = 4) -> list[int]:
    """Neighbour ids of one agent from what it senses: `(id, d_row, d_col)` of other agents
    within Chebyshev `radius + 1`, positions relative to the agent. Sorted by rank."""
    ranked = sorted((dr * dr + dc * dc, aid, dr, dc) for aid, dr, dc in others)
    return [aid for _, aid, dr, dc in ranked[:k] if max(abs(dr), abs(dc)) <= radius]


def sensed_agents(positions: np.ndarray, i: int, radius: int = SENSING_RADIUS) -> list[tuple[int, int, int]]:
    """`(id, d_row, d_col)` of every other agent within Chebyshev `radius` of agent i."""
    pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    rel = pos - pos[i]
    near = np.flatnonzero(np.abs(rel).max(-1) <= radius)
    return [(int(j), int(rel[j, 0]), int(rel[j, 1])) for j in near if j != i]
