"""A fast centralized MAPF planner for demonstrations: prioritized planning with space-time A*.

Each agent in priority order plans a shortest path in (cell, time) that avoids the cells
and moves of the agents planned before it: vertex conflicts (two agents in one cell) and
swaps (two agents trading cells). Agents stay on their goals after arriving, as in the
world, so a planned agent's goal is blocked for everyone after its arrival, and an agent
may only finish at a time after which nobody planned earlier passes through its goal.
When an agent finds no path, the order is changed (the failed agent first, the rest
shuffled) and planning restarts.

Plans are standard MAPF solutions (no vertex or swap conflict), which the world's
collision rules accept unchanged: it also allows following and rotations, so a plan
executed through `sim_world.collisions.tick` moves every agent exactly as planned.
"""

from __future__ import annotations

import dataclasses
import functools
import heapq

import numpy as np

from sim_world.grid import ACTION_DELTAS
from sim_world.sensing import UNREACHABLE, bfs_distances
from sim_world.world import STEP_LIMIT

NEVER = 1 << 30


@dataclasses.dataclass
class Plan:
    """A solution: `positions (T+1, n, 2)` from the starts, `actions (T, n)`, T = makespan."""

    positions: np.ndarray
    actions: np.ndarray
    restarts: int

    @property
    def makespan(self) -> int:
        return int(self.actions.shape[0])

    @property
    def sum_of_costs(self) -> int:
        """Sum over agents of the time of their last arrival at the goal."""
        return int(self.arrivals().sum())

    def arrivals(self, offset: int = 0) -> np.ndarray:
        """`(n,)` ticks from tick `offset` of the plan until each agent is parked for good."""
        positions = self.positions[offset:]
        on_goal = (positions == positions[-1][None]).all(-1)  # (T+1, n)
        # last time step at which the agent is still not parked for good
        moving = ~np.flip(np.logical_and.accumulate(np.flip(on_goal, 0), 0), 0)
        return moving.sum(0)


@dataclasses.dataclass
class PlannerConfig:
    """Settings of prioritized planning."""

    max_steps: int = dataclasses.field(default=STEP_LIMIT, metadata={"help": "horizon: plans must finish by this tick"})
    restarts: int = dataclasses.field(default=20, metadata={"help": "priority orders tried before giving up"})
    max_expansions: int = dataclasses.field(
        default=20000, metadata={"help": "A* expansions per agent before it counts as failed"}
    )


class _Grid:
    """Flat-cell adjacency of a map: `moves[c]` = [(action, cell), ...], stay first."""

    def __init__(self, grid: np.ndarray):
        grid = np.asarray(grid)
        self.h, self.w = grid.shape
        self.size = self.h * self.w
        free = (grid == 0).ravel().tolist()
        self.moves: list[list[tuple[int, int]]] = []
        for c in range(self.size):
            r, col = divmod(c, self.w)
            out = [(0, c)]
            for a in (1, 2, 3, 4):
                dr, dc = ACTION_DELTAS[a]
                nr, nc = r + int(dr), col + int(dc)
                if 0 <= nr < self.h and 0 <= nc < self.w and free[nr * self.w + nc]:
                    out.append((a, nr * self.w + nc))
            self.moves.append(out)


@functools.lru_cache(maxsize=8)
def _grid_of(shape: tuple[int, int], cells: bytes) -> _Grid:
    # A DAgger rollout replans on the same map many times; the adjacency is built once per map.
    # Read-only once built.
    return _Grid(np.frombuffer(cells, dtype=np.uint8).reshape(shape))


class _Reservations:
    """Cells and moves taken by the agents planned so far."""

    def __init__(self, size: int):
        self.size = size
        self.vertex: set[int] = set()  # t * size + cell
        self.edge: set[int] = set()  # (t * size + from) * size + to, a move from t to t+1
        self.parked: dict[int, int] = {}  # cell -> time from which an agent stays there forever
        self.last_visit: dict[int, int] = {}  # cell -> last time anyone stands there before parking

    def blocked(self, t: int, c: int) -> bool:
        return t * self.size + c in self.vertex or t >= self.parked.get(c, NEVER)

    def swap(self, t: int, u: int, v: int) -> bool:
        """Would moving u -> v between t and t+1 swap with a planned agent moving v -> u?"""
        return (t * self.size + v) * self.size + u in self.edge

    def add(self, path: list[int]) -> None:
        s = self.size
        for t, c in enumerate(path):
            self.vertex.add(t * s + c)
            if self.last_visit.get(c, -1) < t:
                self.last_visit[c] = t
            if t + 1 < len(path):
                self.edge.add((t * s + c) * s + path[t + 1])
        self.parked[path[-1]] = len(path) - 1


def space_time_astar(  # noqa: PLR0913, PLR0917 - the planner's inner loop: plain arguments, no lookups
    g: _Grid,
    dist: list[int],
    start: int,
    goal: int,
    res: _Reservations,
    max_steps: int,
    max_expansions: int,
) -> list[int] | None:
    """Cells of a shortest conflict-free path from t = 0 until parking on `goal`, or None.

    The first path to reach a (cell, time) node keeps it: plain A* on arrival time."""
    # The agent may only park once nobody planned before it passes its goal any more.
    earliest = res.last_visit.get(goal, -1) + 1
    if dist[start] >= UNREACHABLE:
        return None
    size = g.size
    moves = g.moves
    # Ties on the arrival bound go to the deeper node (lower -t), which reaches the goal with
    # fewer expansions.
    open_heap = [(dist[start], 0, start)]
    parent: dict[int, int] = {start: -1}  # key t * size + cell
    expansions = 0
    while open_heap:
        _f, neg_t, c = heapq.heappop(open_heap)
        t = -neg_t
        here = t * size + c
        if c == goal and t >= earliest:
            path = []
            key = here
            while key >= 0:
                path.append(key % size)
                key = parent[key]
            return path[::-1]
        expansions += 1
        if expansions > max_expansions:
            return None
        nt = t + 1
        if nt > max_steps:
            continue
        base = nt * size
        for _a, v in moves[c]:
            key = base + v
            if key in parent or res.blocked(nt, v) or (v != c and res.swap(t, c, v)):
                continue
            d = dist[v]
            if d >= UNREACHABLE or nt + d > max_steps:
                continue
            parent[key] = here
            heapq.heappush(open_heap, (nt + d, -nt, v))
    return None


def plan(  # noqa: PLR0913, PLR0917 - an instance (grid, starts, goals), its settings and rng, two optional precomputations
    grid: np.ndarray,
    starts: np.ndarray,
    goals: np.ndarray,
    config: PlannerConfig | None = None,
    rng: np.random.Generator | int | None = 0,
    dist: np.ndarray | None = None,
    order: list[int] | None = None,
) -> Plan | None:
    """Prioritized plan for all agents from `starts`, or None when every order tried failed.

    `dist` may pass precomputed `bfs_distances(grid, goals)`; `order` the first priority order
    (default: longest distance first).
    """
    config = config or PlannerConfig()
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(rng)
    grid = np.asarray(grid)
    starts = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
    goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
    n = len(starts)
    g = _grid_of(grid.shape, (grid != 0).astype(np.uint8).tobytes())
    if dist is None:
        dist = bfs_distances(grid, goals)
    flat = [d.ravel().tolist() for d in np.asarray(dist)]
    s_cells = (starts[:, 0] * g.w + starts[:, 1]).tolist()
    g_cells = (goals[:, 0] * g.w + goals[:, 1]).tolist()
    if order is None:
        order = priority_order(np.asarray(dist), starts)
    for attempt in range(config.restarts):
        res = _Reservations(g.size)
        paths: list[list[int] | None] = [None] * n
        failed = None
        for i in order:
            path = space_time_astar(g, flat[i], s_cells[i], g_cells[i], res, config.max_steps, config.max_expansions)
            if path is None:
                failed = i
                break
            paths[i] = path
            res.add(path)
        if failed is None and _parked_ok(paths, g_cells):
            return _to_plan(paths, g.w, attempt)
        rest = [j for j in order if j != failed]
        rng.shuffle(rest)
        order = ([failed] if failed is not None else []) + rest
    return None


def blocked_pairs(positions: np.ndarray, actions: np.ndarray, new_positions: np.ndarray) -> list[tuple[int, int]]:
    """(i, j) for each agent i that stayed although it tried to move into agent j's cell."""
    positions = np.asarray(positions)
    target = positions + ACTION_DELTAS[np.asarray(actions)]
    stayed = (np.asarray(new_positions) == positions).all(-1) & (np.asarray(actions) != 0)
    at = {tuple(c): j for j, c in enumerate(positions.tolist())}
    return [(i, at[tuple(target[i])]) for i in np.flatnonzero(stayed).tolist() if tuple(target[i]) in at]


def plan_resolving(  # noqa: PLR0913, PLR0917 - plan()'s arguments plus the blocked pairs
    grid: np.ndarray,
    starts: np.ndarray,
    goals: np.ndarray,
    pairs: list[tuple[int, int]],
    config: PlannerConfig | None = None,
    rng: np.random.Generator | int | None = 0,
    dist: np.ndarray | None = None,
) -> Plan | None:
    """The cheapest (sum of costs, then makespan) of the plans from the default priority order and
    from that order with each blocked pair's two agents swapped.

    Why: with the longest-distance-first order the agent that gives way in a head-on block is the
    one nearer its goal, which no agent can see (observations hold directions, not distances), so
    such labels look like coin flips to the policy. The cheaper way out often depends on the
    cells around the pair (who has a side cell or a short way back), which the agents partly see.
    """
    if dist is None:
        dist = bfs_distances(grid, goals)
    starts = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
    base = priority_order(dist, starts)
    orders = [base]
    for i, j in dict.fromkeys(tuple(sorted(p)) for p in pairs):
        order = list(base)
        a, b = order.index(i), order.index(j)
        order[a], order[b] = order[b], order[a]
        orders.append(order)
    best = None
    for order in orders:
        sol = plan(grid, starts, goals, config, rng, dist=dist, order=order)
        if sol is not None and (best is None or (sol.sum_of_costs, sol.makespan) < (best.sum_of_costs, best.makespan)):
            best = sol
    return best


def plan_head_on_rule(  # noqa: PLR0913, PLR0917 - plan()'s arguments plus the pairs, their moves and the rule memory
    grid: np.ndarray,
    starts: np.ndarray,
    goals: np.ndarray,
    pairs: list[tuple[int, int]],
    actions: np.ndarray,
    config: PlannerConfig | None = None,
    rng: np.random.Generator | int | None = 0,
    dist: np.ndarray | None = None,
    remembered: tuple[tuple[int, int], ...] = (),
) -> Plan | None:
    """A plan in which, for each head-on pair (two agents pushing into each other), the one that
    pushed down or right goes first and the one that pushed up or left gives way; the other
    agents keep the default order. `remembered` (first, second) pairs of earlier head-on blocks are
    kept too. When no such plan is found, `plan_resolving`'s.

    Why: each agent of the pair sees its own move and the other agent in front of it, so who gives
    way is a function of what it observes, the same every time, and a decentralised policy can
    learn it exactly. Distance is seen by neither, and the cheaper way out only in part.
    """
    if dist is None:
        dist = bfs_distances(grid, goals)
    starts = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
    order = head_on_order(dist, starts, pairs, actions, remembered)
    sol = plan(grid, starts, goals, config, rng, dist=dist, order=order)
    return sol if sol is not None else plan_resolving(grid, starts, goals, pairs, config, rng, dist)


def head_on_precedence(pairs: list[tuple[int, int]], actions: np.ndarray) -> list[tuple[int, int]]:
    """(first, second) for each head-on pair among `pairs`: the agent that pushed down or right first."""
    given = set(pairs)
    out = []
    for i, j in sorted(p for p in given if p[0] < p[1] and (p[1], p[0]) in given):
        out.append((i, j) if int(actions[i]) in (2, 4) else (j, i))
    return out


def head_on_order(
    dist: np.ndarray,
    starts: np.ndarray,
    pairs: list[tuple[int, int]],
    actions: np.ndarray,
    remembered: tuple[tuple[int, int], ...] = (),
) -> list[int]:
    """The priority order of the head-on rule: longest distance first, with the first of each
    head-on pair among `pairs` and of each `remembered` (first, second) pair before the second."""
    return precedence_order(dist, starts, [*head_on_precedence(pairs, actions), *remembered])


def precedence_order(dist: np.ndarray, starts: np.ndarray, precedence: list[tuple[int, int]]) -> list[int]:
    """The longest-distance-first order with `first` moved before `second` for each pair."""
    order = priority_order(dist, starts)
    for first, second in precedence:
        a, b = order.index(first), order.index(second)
        if a > b:
            order[a], order[b] = order[b], order[a]
    return order


def priority_order(dist: np.ndarray, starts: np.ndarray) -> list[int]:
    """The first priority order of the agents at `starts`: longest distance to the goal first."""
    d0 = [int(dist[i][tuple(starts[i])]) for i in range(len(starts))]
    return sorted(range(len(starts)), key=lambda i: -d0[i])


def _parked_ok(paths, g_cells) -> bool:
    """Later agents respect earlier ones; earlier agents never saw later ones' goals, so check
    that no agent walks over the goal of an agent already parked there."""
    parked_at = {p[-1]: len(p) - 1 for p in paths}
    return all(not (c in parked_at and t >= parked_at[c] and c != p[-1]) for p in paths for t, c in enumerate(p))


def _to_plan(paths: list[list[int]], width: int, restarts: int) -> Plan:
    makespan = max(len(p) for p in paths) - 1
    cells = np.array([p + [p[-1]] * (makespan + 1 - len(p)) for p in paths], dtype=np.int64).T  # (T+1, n)
    positions = np.stack([cells // width, cells % width], axis=-1)
    return Plan(positions, moves_between(positions[:-1], positions[1:]), restarts)


def moves_between(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """`(..., n)` the action that takes each agent from `before (..., n, 2)` to `after` (stay where
    it did not move, also when its move was refused)."""
    delta = np.asarray(after) - np.asarray(before)
    actions = np.zeros(delta.shape[:-1], dtype=np.int64)
    for a in range(1, 5):
        actions[(delta == ACTION_DELTAS[a]).all(-1)] = a
    return actions
