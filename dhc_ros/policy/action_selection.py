"""How an agent turns its Q-values into an action: the paper's argmax, or argmax with an escape.

Why an escape: with the greedy argmax every failure of the shipped model ends in an exact cycle of
the joint positions, entered early, and a longer step limit solves nothing more; a deterministic
policy turns each such trap into a permanent one. The escape uses only what the agent itself knows
(its own recent cells, whether it stands on its goal, and its 9x9 sensing), so it runs unchanged in
every runtime, decentralised.

The rule: an agent off its goal whose last `window` cells (this tick's included) cover at most
`max_cells` cells fires with `probability`; it then steps into one of the neighbouring cells that
are on the map and free of obstacles and agents in its window, drawn uniformly, and repeats that
move for `hold` more ticks (dropped once it stands on its goal). Chosen on generated selection sets
against sampling from softmax(Q) (fewer fires, more solved in crowds: models/dhc_default.md).

Why counter-based draws: each random number is a hash of (run seed, episode, agent, tick, stream),
never the state of a generator, so the centralized runner, one process per agent and one-process
hosting draw the same numbers whatever order they run in, and stay equal tick for tick.
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Any

import numpy as np

from dhc_ros.policy.contract import check_fields
from sim_world.grid import ACTION_DELTAS

GREEDY = "greedy"
ESCAPE = "escape"
MODES = (GREEDY, ESCAPE)
MOVES = (1, 2, 3, 4)  # up, down, left, right


@dataclasses.dataclass(frozen=True)
class SelectionConfig:
    """The action selection a checkpoint is measured with (its metadata's `action_selection`)."""

    mode: str = dataclasses.field(
        default=GREEDY, metadata={"help": "greedy: argmax Q as in the paper; escape: argmax unless stuck"}
    )
    window: int = dataclasses.field(default=8, metadata={"help": "escape: ticks of the agent's own cells looked at"})
    max_cells: int = dataclasses.field(
        default=2, metadata={"help": "escape: stuck when those ticks cover at most this many cells"}
    )
    probability: float = dataclasses.field(default=0.3, metadata={"help": "escape: chance per stuck tick of firing"})
    hold: int = dataclasses.field(
        default=2, metadata={"help": "escape: ticks the escape move is repeated after the first"}
    )

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"action selection mode must be one of {MODES}, got {self.mode!r}")
        if self.window < 2 or not 1 <= self.max_cells < self.window:
            raise ValueError(
                f"escape needs window >= 2 and 1 <= max_cells < window, got {self.window}, {self.max_cells}"
            )
        if not 0.0 <= self.probability <= 1.0 or self.hold < 0:
            raise ValueError(f"escape needs 0 <= probability <= 1 and hold >= 0, got {self.probability}, {self.hold}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Any) -> SelectionConfig:
        """From checkpoint metadata; refuses unknown fields by name."""
        check_fields(cls, data, "action_selection")
        return cls(**data)

    @classmethod
    def from_metadata(cls, metadata: dict[str, Any]) -> SelectionConfig:
        """A checkpoint's own selection; one without it (an authors' `state_dict`) means greedy, as in the paper."""
        data = metadata.get("action_selection")
        return cls() if data is None else cls.from_dict(data)

    def with_mode(self, mode: str | None) -> SelectionConfig:
        """This selection with its mode overridden (`--action-selection`); None or '' keeps it."""
        return self if not mode else dataclasses.replace(self, mode=mode)


_MASK = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


def uniform(seed: int, episode: int, agent: int, tick: int, stream: int = 0) -> float:
    """A number in [0, 1) that depends only on its key: the same in every process and runtime."""
    h = 0
    for v in (seed, episode, agent, tick, stream):
        h = _splitmix64(h ^ (int(v) & _MASK))
    return (h >> 11) / float(1 << 53)


def greedy(q: np.ndarray) -> np.ndarray:
    """argmax over the last axis; numpy returns the lowest index on ties, as the spec asks."""
    return np.argmax(q, axis=-1)


def free_moves(window: np.ndarray, position, map_shape: tuple[int, int]) -> list[int]:
    """The moves into neighbouring cells that are on the map and hold neither an obstacle nor an
    agent in the agent's own `(2, k, k)` sensing (channel 0 agents, 1 obstacles). Off-map cells read
    0 in the window (the reference's zero padding), so the map's shape decides those."""
    r = window.shape[-1] // 2
    out = []
    for a in MOVES:
        dr, dc = (int(v) for v in ACTION_DELTAS[a])
        row, col = int(position[0]) + dr, int(position[1]) + dc
        if 0 <= row < map_shape[0] and 0 <= col < map_shape[1] and not window[:, r + dr, r + dc].any():
            out.append(a)
    return out


class AgentSelector:
    """One agent's action selection over an episode: its own cells so far, a held escape, its draws."""

    def __init__(self, config: SelectionConfig, agent: int):
        self.config = config
        self.agent = agent
        self.seed = 0
        self.episode = 0
        self.escapes = 0  # escape moves taken this episode (the first of each and its repeats)
        self._cells: collections.deque[tuple[int, int]] = collections.deque(maxlen=config.window)
        self._held: tuple[int, int] = (0, 0)  # (move, ticks it is still repeated)

    def start_episode(self, seed: int, episode: int) -> None:
        self.seed, self.episode, self.escapes = int(seed), int(episode), 0
        self._cells.clear()
        self._held = (0, 0)

    # Many parameters on purpose: each is one thing the agent knows this tick, from its own sensing.
    def choose(self, q: np.ndarray, position, on_goal: bool, tick: int, window: np.ndarray, map_shape) -> int:  # noqa: PLR0913, PLR0917
        """The action for tick `tick`, at `position` (where the agent stands as the tick begins),
        with its `(2, k, k)` sensing of that tick and the map's shape."""
        self._cells.append((int(position[0]), int(position[1])))
        c = self.config
        if c.mode != ESCAPE or on_goal:
            self._held = (0, 0)
            return int(greedy(q))
        move, left = self._held
        if left > 0:
            self._held = (move, left - 1)
            self.escapes += 1
            return move
        if len(self._cells) < c.window or len(set(self._cells)) > c.max_cells:
            return int(greedy(q))
        if uniform(self.seed, self.episode, self.agent, tick, 0) >= c.probability:
            return int(greedy(q))
        moves = free_moves(window, position, map_shape)
        if not moves:
            return int(greedy(q))
        move = moves[int(uniform(self.seed, self.episode, self.agent, tick, 1) * len(moves))]
        self._held = (move, c.hold)
        self.escapes += 1
        return move


class TeamSelector:
    """Every agent's selector, for runtimes that step all agents at once (the centralized runner)."""

    def __init__(self, config: SelectionConfig, num_agents: int, seed: int = 0, episode: int = 0):
        self.agents = [AgentSelector(config, i) for i in range(num_agents)]
        for s in self.agents:
            s.start_episode(seed, episode)

    def choose(self, q: np.ndarray, world) -> np.ndarray:
        """Actions of every agent of `world` (a `sim_world.world.World` at the tick being chosen)."""
        if self.agents and self.agents[0].config.mode == GREEDY:
            return greedy(q).astype(np.int64)  # the paper's policy: nothing to sense
        windows, on_goal = world.sensing(), world.on_goal()
        return np.array(
            [
                s.choose(q[i], world.positions[i], bool(on_goal[i]), world.tick, windows[i], world.grid.shape)
                for i, s in enumerate(self.agents)
            ],
            dtype=np.int64,
        )

    @property
    def escapes(self) -> list[int]:
        return [s.escapes for s in self.agents]
