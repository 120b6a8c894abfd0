"""The DHC curriculum: a growing set of tasks `(agents, map size)`.

Training starts with one task (1 agent on 10x10). When a task's success rate over its
moving window of recent episodes exceeds the threshold, the tasks `(agents + step, size)`
and `(agents, size + step)` open (within the caps). Every open task stays in the set, so
actors keep practising easy tasks while harder ones open. The state is plain data
(`state_dict` / `from_state`) so a resumed run continues with the same histories.
"""

from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np

Task = tuple[int, int]  # (agents, map size)


def task_name(task: Task) -> str:
    """`'4a_20'`: 4 agents on 20x20 (also the column suffix in metrics.csv)."""
    return f"{task[0]}a_{task[1]}"


@dataclasses.dataclass
class CurriculumSettings:
    start: Task = (1, 10)
    agents_step: int = 1
    size_step: int = 5
    max_agents: int = 12
    max_size: int = 40
    threshold: float = 0.9
    window: int = 100

    @classmethod
    def from_config(cls, config) -> CurriculumSettings:
        return cls(
            (config.start_agents, config.start_size),
            config.agents_step,
            config.size_step,
            config.max_agents,
            config.max_size,
            config.success_threshold,
            config.success_window,
        )


class Curriculum:
    """Open tasks, each with its window of recent successes (1/0)."""

    def __init__(self, settings: CurriculumSettings):
        self.settings = settings
        self.history: dict[Task, deque[int]] = {}
        self.episodes: dict[Task, int] = {}
        self.grown: set[Task] = set()
        self._open(tuple(settings.start))

    # ------------------------------------------------------------------ queries

    @property
    def tasks(self) -> list[Task]:
        """Open tasks in the order they opened."""
        return list(self.history)

    @property
    def stage(self) -> int:
        """How many tasks are open."""
        return len(self.history)

    def success_rate(self, task: Task) -> float:
        """Success over the task's window (NaN before its first episode)."""
        h = self.history[task]
        return float(np.mean(h)) if h else float("nan")

    def success_rates(self) -> dict[Task, float]:
        return {t: self.success_rate(t) for t in self.history}

    def hardest(self) -> Task:
        """The open task with the most agents, then the largest map."""
        return max(self.history, key=lambda t: (t[0], t[1]))

    def sample(self, rng: np.random.Generator) -> Task:
        """An open task, uniformly."""
        tasks = self.tasks
        return tasks[int(rng.integers(len(tasks)))]

    # ------------------------------------------------------------------ updates

    def record(self, task: Task, success: bool) -> list[Task]:
        """Count one finished episode; returns the tasks this opened (usually none)."""
        task = (int(task[0]), int(task[1]))
        if task not in self.history:
            return []  # an episode of a task this run no longer tracks (e.g. from before a resume)
        self.history[task].append(1 if success else 0)
        self.episodes[task] += 1
        s = self.settings
        h = self.history[task]
        if task in self.grown or len(h) < s.window or np.mean(h) <= s.threshold:
            return []
        self.grown.add(task)
        opened = []
        agents, size = task
        for nxt in ((agents + s.agents_step, size), (agents, size + s.size_step)):
            if nxt[0] <= s.max_agents and nxt[1] <= s.max_size and nxt not in self.history and fits(nxt):
                self._open(nxt)
                opened.append(nxt)
        return opened

    def _open(self, task: Task) -> None:
        self.history[task] = deque(maxlen=self.settings.window)
        self.episodes[task] = 0

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict:
        """Plain data (lists, ints) that a checkpoint stores and `from_state` restores."""
        return {
            "settings": dataclasses.asdict(self.settings),
            "tasks": [
                {
                    "agents": t[0],
                    "size": t[1],
                    "history": list(h),
                    "episodes": self.episodes[t],
                    "grown": t in self.grown,
                }
                for t, h in self.history.items()
            ],
        }

    @classmethod
    def from_state(cls, state: dict, settings: CurriculumSettings | None = None) -> Curriculum:
        """Restore a curriculum; `settings` (e.g. a changed threshold) override the stored ones."""
        stored = dict(state["settings"])
        stored["start"] = tuple(stored["start"])
        cur = cls.__new__(cls)
        cur.settings = settings or CurriculumSettings(**stored)
        cur.history, cur.episodes, cur.grown = {}, {}, set()
        for item in state["tasks"]:
            t = (int(item["agents"]), int(item["size"]))
            cur.history[t] = deque(item["history"], maxlen=cur.settings.window)
            cur.episodes[t] = int(item["episodes"])
            if item["grown"]:
                cur.grown.add(t)
        return cur


def fits(task: Task) -> bool:
    """Room for every agent's start and goal even on a fairly dense map."""
    agents, size = task
    return 2 * agents <= 0.4 * size * size
