"""DHC observations: `(6, 9, 9)` float per agent, centred on the agent.

Channels: 0 other agents, 1 obstacles, 2-5 heuristic up/down/left/right. Cells
off the map are 0 in every channel: the reference pads with zeros, so off-map
looks free to the network, and checkpoints trained that way depend on it.
"""

import numpy as np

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
