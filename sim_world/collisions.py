"""One tick of DHC's collision resolution and the training rewards.

Vectorised over agents: each phase of the spec is a few numpy operations on cell
indices, repeated only while reverts cascade. The result does not depend on the
order in which conflicts are visited (a revert only ever adds a fixed agent at
its own cell), so resolving every conflicted cell at once matches the spec's
one-conflict-at-a-time loop; `test_collisions.py` checks that against a literal
sequential version.
"""

import dataclasses

import numpy as np

from sim_world.grid import ACTION_DELTAS, NUM_ACTIONS

MOVE_REWARD = -0.075
STAY_ON_GOAL_REWARD = 0.0
STAY_OFF_GOAL_REWARD = -0.075
COLLISION_REWARD = -0.5
FINISH_REWARD = 3.0


@dataclasses.dataclass
class TickResult:
    """Outcome of one tick: new positions `(n, 2)`, per-agent collision flags, rewards, done."""

    positions: np.ndarray
    collided: np.ndarray
    rewards: np.ndarray
    done: bool


def check_actions(actions: np.ndarray, num_agents: int) -> np.ndarray:
    actions = np.asarray(actions)
    if actions.shape != (num_agents,):
        raise ValueError(f"actions must have shape ({num_agents},), got {actions.shape}")
    if not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(f"actions must be integers, got {actions.dtype}")
    if actions.size and (actions.min() < 0 or actions.max() >= NUM_ACTIONS):
        raise ValueError(f"actions must be in 0..{NUM_ACTIONS - 1}, got {actions.tolist()}")
    return actions.astype(np.int64)


def resolve(grid: np.ndarray, positions: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """New positions `(n, 2)` and collision flags `(n,)` for one tick of simultaneous moves."""
    grid = np.asarray(grid)
    pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    n = pos.shape[0]
    actions = check_actions(actions, n)
    h, w = grid.shape
    idx = np.arange(n)

    # 1-2: proposed cells; movers into walls or obstacles revert.
    prop = pos + ACTION_DELTAS[actions]
    mover = actions != 0
    off_map = ((prop < 0) | (prop >= (h, w))).any(axis=1)
    inside = np.where(off_map[:, None], pos, prop)
    blocked = mover & (off_map | (grid[inside[:, 0], inside[:, 1]] != 0))
    collided = blocked.copy()
    mover &= ~blocked
    prop[blocked] = pos[blocked]

    cell = pos[:, 0] * w + pos[:, 1]
    pcell = prop[:, 0] * w + prop[:, 1]

    # 3: swaps. A revert never makes a new swap (both sides must still move), so one pass does.
    occupant = np.full(h * w, -1, dtype=np.int64)
    occupant[cell] = idx
    other = occupant[pcell]
    swap = mover & (other >= 0) & (other != idx)
    swap[swap] = pcell[other[swap]] == cell[swap]
    collided |= swap
    mover &= ~swap
    pcell[swap] = cell[swap]

    # 4: vertex conflicts until no two agents propose one cell.
    while True:
        counts = np.bincount(pcell, minlength=h * w)
        shared = counts[pcell] > 1
        if not shared.any():
            break
        fixed_here = np.bincount(pcell[~mover], minlength=h * w) > 0
        first_mover = np.full(h * w, n, dtype=np.int64)
        np.minimum.at(first_mover, pcell[mover], idx[mover])
        revert = mover & shared & (fixed_here[pcell] | (first_mover[pcell] != idx))
        collided |= revert
        mover &= ~revert
        pcell[revert] = cell[revert]

    new_pos = np.stack([pcell // w, pcell % w], axis=1)
    return new_pos, collided


def rewards(
    actions: np.ndarray, collided: np.ndarray, new_positions: np.ndarray, goals: np.ndarray
) -> tuple[np.ndarray, bool]:
    """Per-agent rewards of a resolved tick and whether every agent now stands on its goal.

    On the finishing tick every agent gets the finish reward instead, as the reference does.
    """
    on_goal = (np.asarray(new_positions) == np.asarray(goals)).all(axis=1)
    done = bool(on_goal.all())
    if done:
        return np.full(len(actions), FINISH_REWARD, dtype=np.float32), True
    stay = np.asarray(actions) == 0
    r = np.where(stay, np.where(on_goal, STAY_ON_GOAL_REWARD, STAY_OFF_GOAL_REWARD), MOVE_REWARD)
    r = np.where(collided, COLLISION_REWARD, r)
    return r.astype(np.float32), False


def tick(grid: np.ndarray, positions: np.ndarray, actions: np.ndarray, goals: np.ndarray) -> TickResult:
    """Resolve one tick and score it."""
    new_pos, collided = resolve(grid, positions, actions)
    r, done = rewards(actions, collided, new_pos, goals)
    return TickResult(new_pos, collided, r, done)
