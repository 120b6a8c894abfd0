"""How an agent turns its Q-values into an action: the paper's argmax, or argmax with an escape.

Why an escape: with the greedy argmax every failure of the shipped model ends in an exact cycle of
the joint positions, entered early, and a longer step limit solves nothing more; a deterministic
policy turns each such trap into a permanent one. The escape rule uses only what the agent itself
knows (its own recent cells, whether it stands on its goal, its Q-values), so it runs unchanged in
every runtime, decentralised.

Why counter-based draws: each random number is a hash of (run seed, episode, agent, tick, stream),
never the state of a generator, so the centralized runner, one process per agent and one-process
hosting draw the same numbers, whatever order they run in, and stay equal tick for tick. The
sample is taken from softmax(Q) in float64: the per-agent and batched network paths agree on Q to
float32 rounding, so a draw flips only if it lands within that rounding of a boundary.
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Any

import numpy as np

GREEDY = "greedy"
ESCAPE = "escape"
MODES = (GREEDY, ESCAPE)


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
    probability: float = dataclasses.field(
        default=0.3, metadata={"help": "escape: chance per stuck tick of sampling from softmax(Q / temperature)"}
    )
    temperature: float = dataclasses.field(default=1.0, metadata={"help": "escape: softmax temperature"})

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"action selection mode must be one of {MODES}, got {self.mode!r}")
        if self.window < 2 or not 1 <= self.max_cells < self.window:
            raise ValueError(
                f"escape needs window >= 2 and 1 <= max_cells < window, got {self.window}, {self.max_cells}"
            )
        if not 0.0 <= self.probability <= 1.0 or not self.temperature > 0:
            raise ValueError(
                f"escape needs 0 <= probability <= 1 and temperature > 0, got {self.probability}, {self.temperature}"
            )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Any) -> SelectionConfig:
        """From checkpoint metadata; refuses unknown fields by name."""
        if not isinstance(data, dict):
            raise ValueError(f"action_selection must be a dict, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"action_selection: unknown field(s) {unknown}, known {sorted(known)}")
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


def sample_softmax(q: np.ndarray, temperature: float, u: float) -> int:
    """The action at `u` of the cumulative softmax(q / temperature), in float64."""
    z = (np.asarray(q, dtype=np.float64) - float(np.max(q))) / temperature
    cdf = np.cumsum(np.exp(z))
    return int(min(np.searchsorted(cdf, u * cdf[-1], side="right"), len(cdf) - 1))


class AgentSelector:
    """One agent's action selection over an episode: its own cells so far and its draws."""

    def __init__(self, config: SelectionConfig, agent: int):
        self.config = config
        self.agent = agent
        self.seed = 0
        self.episode = 0
        self.escapes = 0  # escape draws taken this episode
        self._cells: collections.deque[tuple[int, int]] = collections.deque(maxlen=config.window)

    def start_episode(self, seed: int, episode: int) -> None:
        self.seed, self.episode, self.escapes = int(seed), int(episode), 0
        self._cells.clear()

    def choose(self, q: np.ndarray, position, on_goal: bool, tick: int) -> int:
        """The action for tick `tick`, at `position` (where the agent stands as the tick begins)."""
        self._cells.append((int(position[0]), int(position[1])))
        action = int(greedy(q))
        c = self.config
        if c.mode != ESCAPE or on_goal or len(self._cells) < c.window or len(set(self._cells)) > c.max_cells:
            return action
        if uniform(self.seed, self.episode, self.agent, tick, 0) >= c.probability:
            return action
        self.escapes += 1
        return sample_softmax(q, c.temperature, uniform(self.seed, self.episode, self.agent, tick, 1))


class TeamSelector:
    """Every agent's selector, for runtimes that step all agents at once (centralized runner, training)."""

    def __init__(self, config: SelectionConfig, num_agents: int, seed: int = 0, episode: int = 0):
        self.agents = [AgentSelector(config, i) for i in range(num_agents)]
        for s in self.agents:
            s.start_episode(seed, episode)

    def choose(self, q: np.ndarray, positions: np.ndarray, on_goal: np.ndarray, tick: int) -> np.ndarray:
        return np.array(
            [s.choose(q[i], positions[i], bool(on_goal[i]), tick) for i, s in enumerate(self.agents)], dtype=np.int64
        )

    @property
    def escapes(self) -> list[int]:
        return [s.escapes for s in self.agents]
