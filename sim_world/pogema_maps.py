"""POGEMA's text maps (`maps.yaml`: map name -> rows) and POGEMA 1.4's seeded placement of agents.

So that a run here stands beside the POGEMA benchmark's published figures, an instance is built
from a map and a seed exactly as POGEMA builds it (`benchmarks/pogema_replay.py` checks that
against `pogema` itself):

- rows of `.` (free) and `#` (obstacle); `a`..`z` an agent's start and `A`..`Z` its goal (then
  those agents, in letter order); `@` a cell where agents may start, `$` one where goals may be,
  `!` free for neither. Coordinates are `(row, col)`, the same in POGEMA.
- A map with `@`/`$` cells: the seed shuffles the start cells, then the goal cells, and agent i
  takes the i-th of each; lifelong goals are then drawn from the goal cells in that shuffled
  order (`Instance.goal_cells`). `.` and letter cells count as both kinds.
- A plain map: the seed shuffles every free cell; walking that order, a cell in a component with
  two cells still unclaimed becomes the next agent's start (reserving two), and a later cell of the
  same component becomes the goal of that component's most recent start still waiting for one.
"""

from __future__ import annotations

import os

import numpy as np

from sim_world.instances import Instance, InstanceError, _read_text, free_components, make_instance

_SPECIAL = set("@$!")


class PogemaMap:
    """One text map: its grid and what its characters say about starts and goals."""

    def __init__(self, name: str, rows: list[str], source: str = ""):
        label = f"{source}: map '{name}'" if source else f"map '{name}'"
        rows = [r for r in (line.strip() for line in rows) if r]
        if not rows:
            raise InstanceError(f"{label}: no rows")
        self.name = name
        self.grid = np.zeros((len(rows), len(rows[0])), dtype=np.uint8)
        starts: dict[str, tuple[int, int]] = {}
        goals: dict[str, tuple[int, int]] = {}
        self.start_cells: list[tuple[int, int]] = []
        self.goal_cells: list[tuple[int, int]] = []
        for r, row in enumerate(rows):
            if len(row) != len(rows[0]):
                raise InstanceError(f"{label}: row {r} has {len(row)} cells, row 0 has {len(rows[0])}")
            for c, ch in enumerate(row):
                if ch == "#":
                    self.grid[r, c] = 1
                elif ch in ".@$" or ch.isalpha():
                    if ch != "$":
                        self.start_cells.append((r, c))
                    if ch != "@":
                        self.goal_cells.append((r, c))
                    if ch.isalpha() and ch.isascii():
                        (goals if ch.isupper() else starts)[ch.lower()] = (r, c)
                elif ch != "!":
                    raise InstanceError(f"{label}: unsupported character {ch!r} at row {r}, col {c}")
        self.pools = any(ch in _SPECIAL for row in rows for ch in row)
        if starts and self.pools:
            raise InstanceError(f"{label}: give agents as letters or start/goal cells as @ and $, not both")
        if sorted(starts) != sorted(goals):
            raise InstanceError(f"{label}: agents {sorted(starts)} and goals {sorted(goals)} do not pair up")
        self.fixed = ([starts[k] for k in sorted(starts)], [goals[k] for k in sorted(goals)]) if starts else None
        self.label = label

    def instance(self, num_agents: int, seed: int) -> Instance:
        """The instance POGEMA 1.4 makes of this map for `num_agents` agents and `seed`."""
        if num_agents < 1:
            raise InstanceError(f"{self.label}: num_agents must be >= 1, got {num_agents}")
        goal_cells = None
        if self.fixed is not None:
            starts, goals = self.fixed
            if num_agents > len(starts):
                raise InstanceError(f"{self.label}: names {len(starts)} agents, asked for {num_agents}")
            starts, goals = starts[:num_agents], goals[:num_agents]
        elif self.pools:
            rng = np.random.default_rng(seed)
            start_cells, goal_cells_list = list(self.start_cells), list(self.goal_cells)
            rng.shuffle(start_cells)
            rng.shuffle(goal_cells_list)
            if num_agents > min(len(start_cells), len(goal_cells_list)):
                raise InstanceError(
                    f"{self.label}: {len(start_cells)} start and {len(goal_cells_list)} goal cells, "
                    f"too few for {num_agents} agents"
                )
            starts, goals = start_cells[:num_agents], goal_cells_list[:num_agents]
            goal_cells = np.array(goal_cells_list, dtype=np.int64)
        else:
            starts, goals = self._placed(num_agents, seed)
        inst = make_instance(self.grid, np.array(starts), np.array(goals), f"{self.name}@seed{seed}")
        inst.goal_cells = goal_cells
        return inst

    def _placed(self, num_agents: int, seed: int) -> tuple[list, list]:
        labels = free_components(self.grid == 0)
        unclaimed = np.bincount(labels[labels >= 0]).tolist()
        order = [tuple(cell) for cell in np.argwhere(labels >= 0).tolist()]
        np.random.default_rng(seed).shuffle(order)
        waiting: dict[int, list[int]] = {}  # component -> agents still without a goal, oldest first
        starts: list[tuple[int, int]] = []
        goals: list[tuple[int, int] | None] = [None] * num_agents
        placed_goals = 0
        for cell in order:
            comp = int(labels[cell])
            if waiting.get(comp):
                goals[waiting[comp].pop()] = cell
                placed_goals += 1
                continue
            if len(starts) >= num_agents:
                if placed_goals >= num_agents:
                    break
                continue
            if unclaimed[comp] >= 2:
                unclaimed[comp] -= 2
                waiting.setdefault(comp, []).append(len(starts))
                starts.append(cell)
        if len(starts) < num_agents:
            raise InstanceError(f"{self.label}: room for {len(starts)} agents, asked for {num_agents}")
        return starts, goals


def load_pogema_maps(path: str | os.PathLike) -> dict[str, PogemaMap]:
    """Every map of a POGEMA `maps.yaml` (a mapping of map name to its rows as one string)."""
    import yaml

    path = os.fspath(path)
    try:
        data = yaml.safe_load(_read_text(path))
    except yaml.YAMLError as exc:
        raise InstanceError(f"{path}: not readable YAML ({exc})") from None
    if not isinstance(data, dict) or not data:
        raise InstanceError(f"{path}: expected a mapping of map name to map rows")
    maps = {}
    for name, text in data.items():
        if not isinstance(text, str):
            raise InstanceError(f"{path}: map '{name}' must be a string of rows, got {type(text).__name__}")
        maps[str(name)] = PogemaMap(str(name), text.split(), path)
    return maps
