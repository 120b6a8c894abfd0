"""Shared helpers for the core tests: ASCII worlds, a plain BFS, hypothesis strategies, what a run
exercised, and the centralized runner fed the relay's losses."""

from __future__ import annotations

from collections import deque

import numpy as np
from hypothesis import strategies as st

from dhc_ros.policy.network import NetConfig
from sim_world.node.comm_relay import delivery_kept
from sim_world.sensing import neighbour_mask
from sim_world.world import World

# A network small enough for fast tests but with every part of the paper's one (2 heads, 2 rounds).
SMALL_CONFIG = NetConfig(cnn_channels=8, res_blocks=1, latent_channels=2, hidden_dim=16, head_dim=8)

ACTION_LETTERS = {"S": 0, "U": 1, "D": 2, "L": 3, "R": 4}


def parse_world(rows: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Grid and positions from ASCII rows: `#` obstacle, `.` free, a digit is agent <digit> on a free cell."""
    grid = np.array([[1 if ch == "#" else 0 for ch in row] for row in rows], dtype=np.uint8)
    found = {int(ch): (r, c) for r, row in enumerate(rows) for c, ch in enumerate(row) if ch.isdigit()}
    assert sorted(found) == list(range(len(found))), "agents must be numbered 0..n-1"
    return grid, np.array([found[i] for i in range(len(found))], dtype=np.int64).reshape(-1, 2)


def parse_actions(letters: str) -> np.ndarray:
    """`"SURL"` -> `[0, 1, 4, 3]` (stay, up, down, left, right)."""
    return np.array([ACTION_LETTERS[ch] for ch in letters], dtype=np.int64)


def plain_bfs(grid: np.ndarray, goal: tuple[int, int]) -> dict[tuple[int, int], int]:
    """Distance of every free cell that can reach `goal` (4-connected), one cell at a time."""
    h, w = grid.shape
    if grid[goal]:
        return {}
    dist = {tuple(goal): 0}
    queue = deque([tuple(goal)])
    while queue:
        r, c = queue.popleft()
        for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if 0 <= nr < h and 0 <= nc < w and not grid[nr, nc] and (nr, nc) not in dist:
                dist[(nr, nc)] = dist[(r, c)] + 1
                queue.append((nr, nc))
    return dist


def plain_heuristic(grid: np.ndarray, goal: tuple[int, int]) -> np.ndarray:
    """`(4, H, W)` uint8 heuristic channels written straight from the spec, cell by cell."""
    h, w = grid.shape
    dist = plain_bfs(grid, goal)
    out = np.zeros((4, h, w), dtype=np.uint8)
    for (r, c), d in dist.items():
        for k, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
            if dist.get((r + dr, c + dc)) == d - 1:
                out[k, r, c] = 1
    return out


@st.composite
def worlds(draw, max_side: int = 7, max_agents: int = 12, obstacle_weight: int = 1):
    """`(grid, positions)`: a small random map with agents on distinct free cells."""
    h = draw(st.integers(1, max_side))
    w = draw(st.integers(1, max_side))
    cells = draw(st.lists(st.sampled_from([0] * 3 + [1] * obstacle_weight), min_size=h * w, max_size=h * w))
    grid = np.array(cells, dtype=np.uint8).reshape(h, w)
    free = [tuple(map(int, rc)) for rc in np.argwhere(grid == 0)]
    if not free:
        grid[0, 0] = 0
        free = [(0, 0)]
    n = draw(st.integers(1, min(max_agents, len(free))))
    chosen = draw(st.permutations(free))[:n]
    return grid, np.array(chosen, dtype=np.int64).reshape(-1, 2)


@st.composite
def worlds_and_actions(draw, **kwargs):
    """`(grid, positions, actions)`; actions lean towards moves so conflicts are frequent."""
    grid, positions = draw(worlds(**kwargs))
    actions = draw(
        st.lists(st.sampled_from([0, 1, 1, 2, 2, 3, 3, 4, 4]), min_size=len(positions), max_size=len(positions))
    )
    return grid, positions, np.array(actions, dtype=np.int64)


def exercised(results, instances, radius: int = 4, k: int = 2) -> dict[str, int]:
    """What a set of episodes actually exercised, for a test to assert as its precondition: distinct
    actions taken, collisions (a move that left its agent in place), agent-ticks where the 2-nearest
    cap dropped an agent in radio range, solved episodes, and escape draws."""
    actions: set[int] = set()
    collisions = capped = solved = escapes = 0
    for res, inst in zip(results, instances, strict=True):
        acts = np.asarray(res["actions"] if isinstance(res, dict) else res.actions).reshape(-1, inst.num_agents)
        pos = np.asarray(res["positions"] if isinstance(res, dict) else res.positions).reshape(-1, inst.num_agents, 2)
        actions |= set(np.unique(acts).tolist())
        collisions += int(((acts != 0) & (pos[1:] == pos[:-1]).all(-1)).sum())
        for p in pos[:-1]:
            in_range = (np.abs(p[None] - p[:, None]).max(-1) <= radius).sum(1) - 1
            capped += int((in_range > neighbour_mask(p, k, radius).sum(1)).sum())
        solved += bool(res["success"] if isinstance(res, dict) else res.success)
        esc = res["escapes"] if isinstance(res, dict) else res.escapes
        escapes += int(sum(esc or []))
    return {"actions": len(actions), "collisions": collisions, "capped": capped, "solved": solved, "escapes": escapes}


def lossy_reference(policy, instance, max_steps: int, p: float, drop_seed: int):
    """The centralized runner fed the relay's own losses: each round leaves out exactly the messages
    the relay drops (`delivery_kept`), as an agent leaves out one that misses its timeout. Returns the
    actions (T, n) and, per agent, how many of its chosen neighbours' messages were lost."""
    import torch

    net, world = policy.net, World(instance, max_steps)
    n, hidden, actions = instance.num_agents, torch.zeros(instance.num_agents, policy.config.hidden_dim), []
    lost = np.zeros(n, dtype=np.int64)
    with torch.inference_mode():
        while not world.finished:
            nbr = neighbour_mask(world.positions, policy.config.max_neighbours, policy.config.fov_radius)
            rounds = iter(range(1, policy.config.comm_rounds + 1))

            def keep(tick=world.tick, nbr=nbr, rounds=rounds):
                r = next(rounds)
                kept = np.stack([delivery_kept(drop_seed, 0, tick, r, s, n, p) for s in range(n)]).T  # [to, from]
                lost[:] += (nbr & ~kept).sum(1)
                return torch.from_numpy(kept)

            obs = torch.from_numpy(world.observe(policy.config.fov_radius))
            comm = torch.from_numpy(nbr | np.eye(n, dtype=bool))
            e = net.communicate(net.encode(obs, hidden), comm, keep)
            hidden = e
            act = net.q_values(e).numpy().argmax(-1)
            world.step(act)
            actions.append(act)
    return np.stack(actions), lost


def perturbed_shipped_checkpoint(path, seed: int = 1, scale: float = 1.0) -> None:
    """Write the shipped model with every weight tensor moved by Gaussian noise of `scale` times its
    own spread: a network of the same architecture and action selection that still acts (moves, meets)
    but differently, for tests that must tell two networks apart by their traces."""
    import torch

    from dhc_ros.policy.checkpoint import load_checkpoint, save_checkpoint
    from dhc_ros.policy.loader import default_checkpoint

    shipped = load_checkpoint(default_checkpoint())
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in shipped.net.parameters():
            spread = p.std() if p.numel() > 1 else p.abs()
            p.add_(torch.randn(p.shape, generator=gen) * spread * scale)
    source = f"the shipped model, noise {scale} (seed {seed})"
    save_checkpoint(path, shipped.net, {**shipped.metadata, "source": source})


def neighbour_arrivals(results, instances, radius: int = 4, k: int = 2) -> dict[str, int]:
    """Agent-ticks (tick > 0) where an agent's neighbour was not its neighbour the tick before
    (`appeared`), and of those, where it was not even sensed the tick before (`unsensed`): a
    direct-mode agent subscribes to that neighbour's comm topic in the very tick it needs it."""
    from sim_world.sensing import SENSING_RADIUS, select_neighbours, sensed_agents

    appeared = unsensed = 0
    for res, inst in zip(results, instances, strict=True):
        n = inst.num_agents
        pos = np.asarray(res["positions"] if isinstance(res, dict) else res.positions).reshape(-1, n, 2)
        before = None
        for p in pos[:-1]:
            sensed = [sensed_agents(p, i, SENSING_RADIUS) for i in range(n)]
            now = [(select_neighbours(sensed[i], k, radius), {o[0] for o in sensed[i]}) for i in range(n)]
            if before is not None:
                for i in range(n):
                    fresh = [j for j in now[i][0] if j not in before[i][0]]
                    appeared += len(fresh)
                    unsensed += sum(j not in before[i][1] for j in fresh)
            before = now
    return {"appeared": appeared, "unsensed": unsensed}
