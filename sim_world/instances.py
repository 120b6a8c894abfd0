"""MAPF instances: a static map, each agent's start and goal.

Sources: seeded random generation by the DHC recipe, the `.npz` layout of the
authors' test sets (`maps`, `starts`, `goals`), and MovingAI `.map` + `.scen`
benchmark files. Every loader validates, and errors name the instance and agent.
Coordinates are `(row, col)`; a map cell is 1 for an obstacle.
"""

from __future__ import annotations

import dataclasses
import os
import zipfile
import zlib
from collections.abc import Sequence

import numpy as np

from sim_world.sensing import UNREACHABLE, bfs_distances


class InstanceError(ValueError):
    """An instance that cannot be run: the message names the instance and the agent."""


@dataclasses.dataclass
class Instance:
    """One MAPF problem. `grid` is `(H, W)` uint8 (1 = obstacle), `starts`/`goals` `(n, 2)` int64.

    `goal_cells` `(m, 2)`: where a map names them (POGEMA's `$` cells), the cells lifelong goals
    are drawn from; None: from each agent's free component."""

    grid: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    name: str = "instance"
    goal_cells: np.ndarray | None = None

    @property
    def num_agents(self) -> int:
        return int(self.starts.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.grid.shape)  # type: ignore[return-value]

    def validate(self) -> Instance:
        """Check shapes, bounds, obstacles, duplicates and reachability; return self."""
        self.__dict__["_distances"] = validate_instance(self.grid, self.starts, self.goals, self.name)
        return self

    def distances(self) -> np.ndarray:
        """`(n, H, W)` BFS distances to each goal (`bfs_distances`), computed once.

        Validation, the lower bound and the world's heuristic channels all need them, and
        the BFS is the costliest part of loading a test set. Treat the arrays as read-only."""
        if "_distances" not in self.__dict__:
            self.__dict__["_distances"] = bfs_distances(self.grid, self.goals)
        return self.__dict__["_distances"]

    def __getstate__(self) -> dict:
        # Instances travel to worker processes: send the problem, not the (large) cache.
        return {k: v for k, v in self.__dict__.items() if k != "_distances"}

    def lower_bound(self) -> int:
        """Longest single-agent shortest path: no solution can finish sooner."""
        dist = self.distances()
        return int(dist[np.arange(self.num_agents), self.starts[:, 0], self.starts[:, 1]].max())


def validate_instance(grid, starts, goals, name: str = "instance") -> np.ndarray:
    """Raise `InstanceError` naming `name` and the agent for the first problem found.

    Returns the BFS distances to every goal that the reachability check computed."""
    grid = np.asarray(grid)
    starts = np.asarray(starts)
    goals = np.asarray(goals)
    if grid.ndim != 2 or grid.shape[0] < 1 or grid.shape[1] < 1:
        raise InstanceError(f"{name}: map must be a 2-D (H, W) array, got shape {grid.shape}")
    if not np.isin(grid, (0, 1)).all():
        raise InstanceError(f"{name}: map values must be 0 (free) or 1 (obstacle)")
    for label, arr in (("starts", starts), ("goals", goals)):
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise InstanceError(f"{name}: {label} must have shape (n, 2) as (row, col), got {arr.shape}")
        if not np.issubdtype(arr.dtype, np.integer):
            raise InstanceError(f"{name}: {label} must be integers, got {arr.dtype}")
    if starts.shape != goals.shape:
        raise InstanceError(f"{name}: starts {starts.shape} and goals {goals.shape} differ in shape")
    if starts.shape[0] == 0:
        raise InstanceError(f"{name}: no agents")
    h, w = grid.shape
    for label, arr in (("start", starts), ("goal", goals)):
        for i, (r, c) in enumerate(arr.tolist()):
            if not (0 <= r < h and 0 <= c < w):
                raise InstanceError(f"{name}: agent {i} {label} (row {r}, col {c}) is off the {h}x{w} map")
            if grid[r, c]:
                raise InstanceError(f"{name}: agent {i} {label} (row {r}, col {c}) is on an obstacle")
        seen: dict[tuple[int, int], int] = {}
        for i, cell in enumerate(map(tuple, arr.tolist())):
            if cell in seen:
                raise InstanceError(f"{name}: agents {seen[cell]} and {i} share {label} (row {cell[0]}, col {cell[1]})")
            seen[cell] = i
    dist = bfs_distances(grid, goals)
    d_start = dist[np.arange(len(starts)), starts[:, 0], starts[:, 1]]
    for i in np.flatnonzero(d_start >= UNREACHABLE):
        raise InstanceError(
            f"{name}: agent {i} goal (row {goals[i, 0]}, col {goals[i, 1]}) is unreachable "
            f"from its start (row {starts[i, 0]}, col {starts[i, 1]})"
        )
    return dist


def make_instance(grid, starts, goals, name: str = "instance") -> Instance:
    """Validated `Instance` with canonical dtypes."""
    inst = Instance(
        np.asarray(grid).astype(np.uint8),
        np.asarray(starts).astype(np.int64),
        np.asarray(goals).astype(np.int64),
        name,
    )
    inst.__dict__["_distances"] = validate_instance(np.asarray(grid), np.asarray(starts), np.asarray(goals), name)
    return inst


# --------------------------------------------------------------------------- random generation


def free_components(free: np.ndarray) -> np.ndarray:
    """Label 4-connected free components (-1 on obstacles), numbered in row-major order of their first cell."""
    h, w = free.shape
    labels = np.full((h, w), -1, dtype=np.int64)
    current = 0
    for r, c in zip(*np.nonzero(free), strict=True):
        if labels[r, c] >= 0:
            continue
        stack = [(r, c)]
        labels[r, c] = current
        while stack:
            y, x = stack.pop()
            for ny, nx in ((y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)):
                if 0 <= ny < h and 0 <= nx < w and free[ny, nx] and labels[ny, nx] < 0:
                    labels[ny, nx] = current
                    stack.append((ny, nx))
        current += 1
    return labels


# Many parameters on purpose: the test sets' recipe: map size, agents, density, seed, retries.
def random_instance(  # noqa: PLR0913, PLR0917
    rng: np.random.Generator | int,
    size: int | tuple[int, int],
    num_agents: int,
    density: float,
    name: str | None = None,
    max_tries: int = 100,
) -> Instance:
    """Random map (each cell an obstacle with probability `density`) with `num_agents` agents.

    Starts and goals are drawn without overlap among all 2n cells, each agent's start and
    goal from the same 4-connected free component, so every goal is reachable. A map with
    too little room is redrawn (up to `max_tries` times).
    """
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(rng)
    h, w = (size, size) if isinstance(size, int) else size
    if not 0.0 <= density < 1.0:
        raise InstanceError(f"density must be in [0, 1), got {density}")
    if num_agents < 1:
        raise InstanceError(f"num_agents must be >= 1, got {num_agents}")
    for _ in range(max_tries):
        grid = (rng.random((h, w)) < density).astype(np.uint8)
        labels = free_components(grid == 0)
        used = np.zeros((h, w), dtype=bool)
        starts, goals = [], []
        for _agent in range(num_agents):
            # A start is only useful in a component with another unused free cell for its goal.
            room = np.bincount(labels[(labels >= 0) & ~used], minlength=labels.max() + 1)
            candidates = np.argwhere((labels >= 0) & ~used & (room[labels.clip(0)] >= 2))
            if len(candidates) == 0:
                break
            s = candidates[rng.integers(len(candidates))]
            used[s[0], s[1]] = True
            same = np.argwhere((labels == labels[s[0], s[1]]) & ~used)
            g = same[rng.integers(len(same))]
            used[g[0], g[1]] = True
            starts.append(s)
            goals.append(g)
        if len(starts) == num_agents:
            label = name or f"random_{h}x{w}_{num_agents}a_d{density:.2f}"
            return make_instance(grid, np.array(starts), np.array(goals), label)
    raise InstanceError(f"could not place {num_agents} agents on a {h}x{w} map at density {density}")


# --------------------------------------------------------------------------- .npz test sets

NPZ_KEYS = ("maps", "starts", "goals")


def load_npz(path: str | os.PathLike, limit: int | None = None, start: int = 0) -> list[Instance]:
    """Instances of a test-set `.npz` (`maps (N,H,W)`, `starts (N,n,2)`, `goals (N,n,2)`).

    `start`, `limit`: only instances start .. start+limit-1 (all from `start` with limit None)
    are built and validated; names keep their index in the file."""
    path = os.fspath(path)
    data = open_npz(path)
    with data:
        missing = [k for k in NPZ_KEYS if k not in data.files]
        if missing:
            raise InstanceError(f"{path}: missing key(s) {missing}; found {sorted(data.files)}")
        arrays = []
        for key in NPZ_KEYS:
            try:
                arrays.append(data[key])
            except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
                # object arrays (pickles) are refused; damaged members fail in zlib/zipfile
                raise InstanceError(f"{path}: key '{key}' cannot be read ({exc})") from None
        maps, starts, goals = arrays
    if maps.ndim != 3:
        raise InstanceError(f"{path}: 'maps' must be (N, H, W), got {maps.shape}")
    for key, arr in (("starts", starts), ("goals", goals)):
        if arr.ndim != 3 or arr.shape[0] != maps.shape[0] or arr.shape[2] != 2:
            raise InstanceError(f"{path}: '{key}' must be (N={maps.shape[0]}, n, 2), got {arr.shape}")
    if not 0 <= start < max(maps.shape[0], 1):
        raise InstanceError(f"{path}: index {start} outside 0..{maps.shape[0] - 1}")
    end = maps.shape[0] if limit is None else min(start + limit, maps.shape[0])
    stem = os.path.splitext(os.path.basename(path))[0]
    return [make_instance(maps[i], starts[i], goals[i], f"{stem}[{i}]") for i in range(start, end)]


def open_npz(path: str | os.PathLike):
    """`np.load` of a `.npz` (a test set, a trace), every way a file can fail said in one line naming it."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise InstanceError(f"{path}: is a folder, not a .npz file")
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except FileNotFoundError:
        raise InstanceError(f"{path}: no such file") from None
    except OSError as exc:
        raise InstanceError(f"{path}: cannot be read ({exc.strerror})") from None
    if head[:2] != b"PK":  # every .npz is a zip archive; numpy would call anything else pickled data
        raise InstanceError(f"{path}: not a readable .npz file: it is no zip archive, as every .npz is")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise InstanceError(f"{path}: not a readable .npz file: damaged or truncated ({exc})") from None


def save_npz(path: str | os.PathLike, instances: Sequence[Instance]) -> None:
    """Write instances of one map size and agent count in the test-set layout."""
    if not instances:
        raise InstanceError("save_npz: no instances")
    shapes = {(inst.grid.shape, inst.starts.shape) for inst in instances}
    if len(shapes) != 1:
        raise InstanceError(f"save_npz: instances differ in map size or agent count: {sorted(shapes)}")
    np.savez_compressed(
        path,
        maps=np.stack([i.grid for i in instances]).astype(np.uint8),
        starts=np.stack([i.starts for i in instances]).astype(np.int32),
        goals=np.stack([i.goals for i in instances]).astype(np.int32),
    )


# --------------------------------------------------------------------------- MovingAI benchmarks

# MovingAI terrain: '.', 'G' and 'S' are passable; '@', 'O', 'T', 'W' are not.
_PASSABLE = set(".GS")


def _read_text(path: str | os.PathLike) -> str:
    try:
        with open(path, encoding="ascii") as f:
            return f.read()
    except FileNotFoundError:
        raise InstanceError(f"{os.fspath(path)}: no such file") from None
    except IsADirectoryError:
        raise InstanceError(f"{os.fspath(path)}: is a folder, not a MovingAI file") from None
    except OSError as exc:
        raise InstanceError(f"{os.fspath(path)}: cannot be read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise InstanceError(f"{os.fspath(path)}: not an ASCII MovingAI file ({exc})") from None


def load_movingai_map(path: str | os.PathLike) -> np.ndarray:
    """Obstacle grid of a MovingAI `.map` file."""
    path = os.fspath(path)
    lines = _read_text(path).splitlines()
    header: dict[str, str] = {}
    i = 0
    while i < len(lines) and lines[i].strip() != "map":
        parts = lines[i].split()
        if len(parts) == 2:
            header[parts[0]] = parts[1]
        i += 1
    try:
        h, w = int(header["height"]), int(header["width"])
    except (KeyError, ValueError):
        raise InstanceError(f"{path}: header needs 'height H' and 'width W' before 'map'") from None
    rows = lines[i + 1 : i + 1 + h]
    if len(rows) != h or any(len(r) < w for r in rows):
        raise InstanceError(f"{path}: expected {h} map rows of {w} characters")
    return np.array([[0 if ch in _PASSABLE else 1 for ch in r[:w]] for r in rows], dtype=np.uint8)


def count_scenario_agents(scen_path: str | os.PathLike) -> int:
    """How many agents (start-goal lines) a MovingAI `.scen` file holds: the default agent count."""
    lines = [ln.split() for ln in _read_text(scen_path).splitlines()]
    count = sum(1 for parts in lines if parts and parts[0] != "version")
    if count == 0:
        raise InstanceError(f"{os.fspath(scen_path)}: no agents in the scenario")
    return count


def load_movingai(map_path: str | os.PathLike, scen_path: str | os.PathLike, num_agents: int | None = None) -> Instance:
    """Instance from a MovingAI map and the first `num_agents` lines of its `.scen` file.

    Scenario columns: bucket, map, width, height, start x, start y, goal x, goal y, length;
    x is the column and y the row.
    """
    grid = load_movingai_map(map_path)
    starts, goals = [], []
    for lineno, line in enumerate(_read_text(scen_path).splitlines(), 1):
        parts = line.split()
        if not parts or parts[0] == "version":
            continue
        if len(parts) < 9:
            raise InstanceError(f"{scen_path}:{lineno}: expected 9 columns, got {len(parts)}")
        try:
            sx, sy, gx, gy = (int(v) for v in parts[4:8])
        except ValueError:
            raise InstanceError(
                f"{scen_path}:{lineno}: start x, start y, goal x, goal y must be integers, got {parts[4:8]}"
            ) from None
        starts.append((sy, sx))
        goals.append((gy, gx))
        if num_agents is not None and len(starts) == num_agents:
            break
    if num_agents is not None and len(starts) < num_agents:
        raise InstanceError(f"{scen_path}: asked for {num_agents} agents, file has {len(starts)}")
    name = f"{os.path.basename(os.fspath(map_path))}+{os.path.basename(os.fspath(scen_path))}"
    return make_instance(grid, np.array(starts).reshape(-1, 2), np.array(goals).reshape(-1, 2), name)
