"""Benchmark of the core library against straightforward Python-loop baselines.

Measures, on random maps of density 0.3 with 4, 16 and 64 agents:
- heuristic channels (`bfs_distances` + `heuristic_channels`) on 40x40 and 80x80 maps, against a
  per-agent BFS with a deque and a per-cell loop for the four channels;
- one world tick (`sim_world.collisions.tick`), against a sequential collision loop;
- one policy step of the paper-size network with one torch thread: batched `DHCPolicy.step`
  against the per-agent API (encode, 2 communication rounds, Q) run for every agent.
Every pair is checked to agree before it is timed. Prints markdown tables.

    .venv/bin/python benchmarks/bench_core.py [--repeats 5] [--quick] [--clock cpu|wall]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from collections import deque

import numpy as np
import torch

from dhc_ros.policy.inference import DHCPolicy
from sim_world.collisions import COLLISION_REWARD, FINISH_REWARD, MOVE_REWARD, STAY_OFF_GOAL_REWARD, tick
from sim_world.instances import random_instance
from sim_world.sensing import UNREACHABLE, bfs_distances, heuristic_channels, select_neighbours, sensed_agents
from sim_world.world import World

DELTAS = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))

# --------------------------------------------------------------------------- baselines


def baseline_heuristic(grid: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Per agent: BFS from its goal with a deque, then each cell's four channels in a loop."""
    h, w = grid.shape
    free = (grid == 0).tolist()
    out = np.zeros((len(goals), 4, h, w), dtype=bool)
    for i, (gr, gc) in enumerate(goals.tolist()):
        dist = [[UNREACHABLE] * w for _ in range(h)]
        if free[gr][gc]:
            dist[gr][gc] = 0
            queue = deque([(gr, gc)])
            while queue:
                r, c = queue.popleft()
                for dr, dc in DELTAS[1:]:
                    nr, nc = r + dr, c + dc
                    if 0 <= nr < h and 0 <= nc < w and free[nr][nc] and dist[nr][nc] == UNREACHABLE:
                        dist[nr][nc] = dist[r][c] + 1
                        queue.append((nr, nc))
        for r in range(h):
            for c in range(w):
                d = dist[r][c]
                if d == UNREACHABLE:
                    continue
                for k, (dr, dc) in enumerate(DELTAS[1:]):
                    nr, nc = r + dr, c + dc
                    if 0 <= nr < h and 0 <= nc < w and dist[nr][nc] == d - 1:
                        out[i, k, r, c] = True
    return out


def baseline_tick(grid, positions, actions, goals):
    """The spec's resolution as a sequential loop over agents and conflicts, then rewards."""
    h, w = grid.shape
    n = len(positions)
    cur = [tuple(p) for p in positions.tolist()]
    prop = list(cur)
    moving = [False] * n
    collided = [False] * n
    for i, a in enumerate(actions.tolist()):
        if a == 0:
            continue
        r, c = cur[i][0] + DELTAS[a][0], cur[i][1] + DELTAS[a][1]
        if 0 <= r < h and 0 <= c < w and not grid[r, c]:
            prop[i] = (r, c)
            moving[i] = True
        else:
            collided[i] = True
    occupant = {cell: i for i, cell in enumerate(cur)}
    for i in range(n):
        j = occupant.get(prop[i])
        if moving[i] and j is not None and j != i and moving[j] and prop[j] == cur[i]:
            for a in (i, j):
                prop[a], moving[a], collided[a] = cur[a], False, True
    changed = True
    while changed:
        changed = False
        claims: dict[tuple[int, int], list[int]] = {}
        for i in range(n):
            claims.setdefault(prop[i], []).append(i)
        for agents in claims.values():
            if len(agents) < 2:
                continue
            keep = min(agents) if all(moving[i] for i in agents) else None
            for i in agents:
                if moving[i] and i != keep:
                    prop[i], moving[i], collided[i] = cur[i], False, True
                    changed = True
    on_goal = [prop[i] == tuple(goals[i]) for i in range(n)]
    if all(on_goal):
        rewards = [FINISH_REWARD] * n
    else:
        rewards = [
            COLLISION_REWARD
            if collided[i]
            else MOVE_REWARD
            if actions[i]
            else (0.0 if on_goal[i] else STAY_OFF_GOAL_REWARD)
            for i in range(n)
        ]
    return np.array(prop), np.array(collided), np.array(rewards, dtype=np.float32), all(on_goal)


def per_agent_step(policy: DHCPolicy, obs, positions, hidden):
    """What the agent nodes compute together: each agent alone, with its neighbours' messages."""
    n = len(positions)
    neighbours = [select_neighbours(sensed_agents(positions, i)) for i in range(n)]
    messages = [policy.encode(obs[i], hidden[i]) for i in range(n)]
    empty = np.zeros((0, policy.config.hidden_dim), dtype=np.float32)
    for _ in range(policy.config.comm_rounds):
        sent = messages
        messages = [
            policy.comm_round(sent[i], np.stack([sent[j] for j in nb]) if nb else empty)
            for i, nb in enumerate(neighbours)
        ]
    return np.stack([policy.q_values(m) for m in messages]), np.stack(messages)


# --------------------------------------------------------------------------- timing


# CPU time of this process by default: on a shared machine other processes' load would
# otherwise inflate both columns by different amounts. Everything timed runs on one thread.
CLOCKS = {"cpu": time.process_time, "wall": time.perf_counter}
clock = CLOCKS["cpu"]


def timed(fn, repeats: int, inner: int = 1) -> float:
    """Median seconds of one call over `repeats` rounds of `inner` calls."""
    samples = []
    for _ in range(repeats):
        start = clock()
        for _ in range(inner):
            fn()
        samples.append((clock() - start) / inner)
    return statistics.median(samples)


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:.3f}" if seconds < 0.01 else f"{seconds * 1e3:.1f}"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def bench_heuristic(sizes, agent_counts, repeats):
    rows = []
    for size in sizes:
        for n in agent_counts:
            inst = random_instance(1000 * size + n, size, n, 0.3)
            fast = heuristic_channels(bfs_distances(inst.grid, inst.goals))
            if not np.array_equal(fast, baseline_heuristic(inst.grid, inst.goals)):
                raise SystemExit(f"heuristic mismatch on {size}x{size}, {n} agents")
            t_fast = timed(lambda i=inst: heuristic_channels(bfs_distances(i.grid, i.goals)), repeats, 5)
            t_base = timed(lambda i=inst: baseline_heuristic(i.grid, i.goals), max(1, repeats // 2))
            rows.append([f"{size}x{size}", str(n), ms(t_base), ms(t_fast), f"{t_base / t_fast:.1f}x"])
    return table(["map", "agents", "Python BFS loop (ms)", "bfs_distances + heuristic_channels (ms)", "speed-up"], rows)


def bench_tick(sizes, agent_counts, repeats, ticks=200):
    rows = []
    rng = np.random.default_rng(0)
    for size in sizes:
        for n in agent_counts:
            inst = random_instance(2000 * size + n, size, n, 0.3)
            actions = rng.integers(0, 5, size=(ticks, n))
            for act in actions:
                ref = baseline_tick(inst.grid, inst.starts, act, inst.goals)
                out = tick(inst.grid, inst.starts, act, inst.goals)
                same = np.array_equal(out.positions, ref[0]) and np.array_equal(out.collided, ref[1])
                if not (same and np.allclose(out.rewards, ref[2]) and out.done == ref[3]):
                    raise SystemExit(f"tick mismatch on {size}x{size}, {n} agents, actions {act.tolist()}")

            def run_fast(inst=inst, actions=actions):
                for act in actions:
                    tick(inst.grid, inst.starts, act, inst.goals)

            def run_base(inst=inst, actions=actions):
                for act in actions:
                    baseline_tick(inst.grid, inst.starts, act, inst.goals)

            t_fast = timed(run_fast, repeats) / ticks
            t_base = timed(run_base, repeats) / ticks
            rows.append([f"{size}x{size}", str(n), ms(t_base), ms(t_fast), f"{t_base / t_fast:.1f}x"])
    return table(["map", "agents", "sequential loop (ms/tick)", "collisions.tick (ms/tick)", "speed-up"], rows)


def bench_policy(agent_counts, repeats):
    torch.set_num_threads(1)
    policy = DHCPolicy.untrained(seed=0)
    rows = []
    for n in agent_counts:
        # A 40x40 map as in the paper's test sets; a few greedy ticks spread the hidden state.
        world = World(random_instance(3000 + n, 40, n, 0.3))
        hidden = policy.initial_hidden(n)
        for _ in range(3):
            out = policy.step(world.observe(), world.positions, hidden)
            hidden = out.hidden
            world.step(out.actions)
        obs, pos = world.observe(), world.positions
        out = policy.step(obs, pos, hidden)
        q, e = per_agent_step(policy, obs, pos, hidden)
        if not (np.allclose(q, out.q_values, atol=1e-5, rtol=0) and np.allclose(e, out.hidden, atol=1e-5, rtol=0)):
            raise SystemExit(f"per-agent and batched steps differ for {n} agents")
        t_batch = timed(lambda o=obs, p=pos, h=hidden: policy.step(o, p, h), repeats, 3)
        t_agent = timed(lambda o=obs, p=pos, h=hidden: per_agent_step(policy, o, p, h), repeats)
        degree = out.neighbours.sum(1).mean()
        rows.append(
            [
                str(n),
                f"{degree:.2f}",
                ms(t_agent),
                ms(t_agent / n),
                ms(t_batch),
                ms(t_batch / n),
                f"{t_agent / t_batch:.1f}x",
            ]
        )
    return table(
        [
            "agents",
            "mean neighbours",
            "per-agent API, all agents (ms)",
            "per agent (ms)",
            "batched DHCPolicy.step (ms)",
            "per agent (ms)",
            "batched speed-up",
        ],
        rows,
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timing rounds per measurement (median reported)")
    parser.add_argument("--quick", action="store_true", help="40x40 only, 2 repeats: a smoke run")
    parser.add_argument(
        "--clock", choices=sorted(CLOCKS), default="cpu", help="cpu: this process's CPU time; wall: elapsed time"
    )
    args = parser.parse_args(argv)
    global clock
    clock = CLOCKS[args.clock]
    sizes = (40,) if args.quick else (40, 80)
    repeats = 2 if args.quick else args.repeats
    counts = (4, 16, 64)
    print(
        f"Python {platform.python_version()}, numpy {np.__version__}, torch {torch.__version__}, "
        f"{cpu_name()}; {args.clock} time, medians of {repeats} rounds; "
        "every fast/baseline pair checked equal before timing.\n"
    )
    print("### Heuristic channels (density 0.3)\n")
    print(bench_heuristic(sizes, counts, repeats) + "\n")
    print("### One world tick: collision resolution + rewards (density 0.3, random actions)\n")
    print(bench_tick(sizes, counts, repeats) + "\n")
    print("### One policy step, paper-size network, torch.set_num_threads(1), 40x40 map\n")
    print(bench_policy(counts, repeats))


if __name__ == "__main__":
    main()
