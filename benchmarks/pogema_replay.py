"""POGEMA 1.4 beside this world in lifelong mode: the same instances, goal sequences and arrivals.

    python benchmarks/pogema_replay.py --maps MAPS.yaml [--names A B ...] [--agents 8 16] [--seed 0]

Installs `pogema==1.4.0` into a throwaway virtualenv (`--venv`, made on first use; never a project
dependency) and talks to it as a subprocess, one JSON request per map, agent count and seed:

1. collision rules: `--fuzz N` random single ticks (small crowded maps, mostly moving agents)
   through POGEMA's `collision_system='soft'` and this world's rules (`sim_world/collisions.py`),
   outcome against outcome;
2. placement: POGEMA's starts and first goals equal `sim_world.pogema_maps` for that map and seed;
3. resolved moves: the shipped model runs here (lifelong, goal seed = the POGEMA seed); what each
   agent actually did (a conflict-free set of moves) replays through POGEMA (`on_target='restart'`):
   positions and goals at every tick, arrivals per agent and the throughput must be equal;
4. raw actions: the policy's own actions replay through POGEMA; per tick, this world's rules
   applied to POGEMA's state must give POGEMA's outcome, and the goal sequences (which depend on
   the seed alone in both worlds) must agree on their common prefix. "contest ticks" counts the
   ticks where several movers proposed one free cell, the lowest index took it and the rest
   stayed (DHC's rule 4; POGEMA's soft rule reverts the higher indices first, to the same end).

On a map with goal cells (`$`) POGEMA 1.4 may give an agent its own cell as its next goal (its
draw compares padded and unpadded coordinates, so the exclusion never matches); the check names
the tick where that parts the two goal traces.

Prints the fuzz count and one table row per case; exit 1 when a check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np

from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime.centralized import run_episode
from sim_world.collisions import resolve
from sim_world.grid import ACTION_DELTAS
from sim_world.pogema_maps import load_pogema_maps

POGEMA = "pogema==1.4.0"

# Runs inside the throwaway venv: one request on stdin, the trajectory on stdout.
POGEMA_SIDE = r"""
import json, sys
import numpy as np
from pogema import GridConfig, pogema_v0

req = json.load(sys.stdin)
if req.get("ticks"):  # single ticks from given states: the collision rule alone
    after = []
    for case in req["ticks"]:
        gc = GridConfig(map=case["map"], agents_xy=case["positions"], targets_xy=case["positions"],
                        on_target="nothing", collision_system="soft", max_episode_steps=4)
        env = pogema_v0(grid_config=gc)
        env.reset()
        env.step([int(a) for a in case["actions"]])
        after.append([list(map(int, p)) for p in env.unwrapped.get_agents_xy(ignore_borders=True)])
    json.dump(after, sys.stdout)
    sys.exit(0)
gc = GridConfig(map=req["map"], num_agents=req["agents"], seed=req["seed"], on_target="restart",
                collision_system="soft", max_episode_steps=req["steps"], observation_type="MAPF")
env = pogema_v0(grid_config=gc)
env.reset()
base = env.unwrapped
pos = lambda: [list(map(int, p)) for p in base.get_agents_xy(ignore_borders=True)]
tgt = lambda: [list(map(int, p)) for p in base.get_targets_xy(ignore_borders=True)]
out = {"starts": pos(), "goals0": tgt(), "positions": [pos()], "goals": [tgt()],
       "arrivals": [0] * req["agents"], "throughput": None}
for acts in req["actions"]:
    _, rewards, _, truncated, infos = env.step([int(a) for a in acts])
    out["positions"].append(pos())
    out["goals"].append(tgt())
    for i, r in enumerate(rewards):
        out["arrivals"][i] += int(r > 0)
    if all(truncated):
        out["throughput"] = infos[0]["metrics"]["avg_throughput"]
json.dump(out, sys.stdout)
"""


def pogema_python(venv: str) -> str:
    python = os.path.join(venv, "bin", "python")
    if not os.path.exists(python):
        subprocess.run([sys.executable, "-m", "venv", venv], check=True)
    probe = subprocess.run(
        [python, "-c", "import pogema; print(pogema.__version__)"], capture_output=True, text=True, check=False
    )
    if probe.stdout.strip() != POGEMA.split("==")[1]:
        subprocess.run([python, "-m", "pip", "install", "-q", POGEMA], check=True)
    return python


def pogema_run(python: str, rows: str, agents: int, seed: int, actions: np.ndarray) -> dict:
    req = {"map": rows, "agents": agents, "seed": seed, "steps": len(actions), "actions": actions.tolist()}
    proc = subprocess.run(
        [python, "-c", POGEMA_SIDE], input=json.dumps(req), capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"pogema failed:\n{proc.stderr}")
    return {k: np.asarray(v) if isinstance(v, list) else v for k, v in json.loads(proc.stdout).items()}


def pogema_ticks(python: str, cases: list[dict]) -> list:
    proc = subprocess.run(
        [python, "-c", POGEMA_SIDE], input=json.dumps({"ticks": cases}), capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"pogema failed:\n{proc.stderr}")
    return json.loads(proc.stdout)


def rules_fuzz(python: str, count: int, seed: int) -> tuple[int, int, int]:
    """Random single ticks (small crowded maps, mostly moving agents) through both collision rules:
    (ticks, ticks where the outcomes differ, of those, ticks with a contest)."""
    rng = np.random.default_rng(seed)
    cases, ours = [], []
    for _ in range(count):
        side = int(rng.integers(3, 9))
        grid = (rng.random((side, side)) < rng.uniform(0, 0.3)).astype(np.uint8)
        free = np.argwhere(grid == 0)
        if len(free) < 3:
            continue
        n = int(rng.integers(2, len(free)))
        pos = free[rng.choice(len(free), n, replace=False)]
        acts = np.where(rng.random(n) < rng.uniform(0, 0.3), 0, rng.integers(1, 5, n))
        rows = "\n".join("".join("#" if v else "." for v in r) for r in grid)
        cases.append({"map": rows, "positions": pos.tolist(), "actions": acts.tolist()})
        ours.append((pos, acts, resolve(grid, pos, acts)[0]))
    theirs = pogema_ticks(python, cases)
    differ = [k for k, (o, t) in enumerate(zip(ours, theirs, strict=True)) if not np.array_equal(o[2], t)]
    return len(cases), len(differ), sum(contest(*ours[k]) for k in differ)


def resolved_moves(positions: np.ndarray) -> np.ndarray:
    """`(T, n)` the action each agent carried out: its displacement between ticks (stay if none)."""
    delta = positions[1:] - positions[:-1]
    out = np.zeros(delta.shape[:2], dtype=np.int64)
    for a in range(1, 5):
        out[(delta == ACTION_DELTAS[a]).all(axis=-1)] = a
    return out


def contest(pos: np.ndarray, acts: np.ndarray, ours: np.ndarray) -> bool:
    """This world's rule let a mover into a cell another mover also proposed (the lowest index
    wins): the one case POGEMA's soft rule decides apart, reverting every one of them."""
    prop = pos + ACTION_DELTAS[acts]
    moved = np.flatnonzero((ours != pos).any(axis=1))
    return any(((prop == ours[i]).all(axis=1) & (acts != 0) & (np.arange(len(acts)) != i)).any() for i in moved)


def goal_sequences(goals: np.ndarray) -> list[list[tuple[int, int]]]:
    """Per agent, its goals in the order it got them, from a `(T+1, n, 2)` goal trace."""
    seqs = []
    for i in range(goals.shape[1]):
        seq = [tuple(goals[0, i])]
        for g in goals[1:, i]:
            if tuple(g) != seq[-1]:
                seq.append(tuple(g))
        seqs.append(seq)
    return seqs


def prefixes_agree(a, b) -> bool:
    return all(x[: min(len(x), len(y))] == y[: min(len(x), len(y))] for x, y in zip(a, b, strict=True))


# Many parameters on purpose: one case is a map, its rows, a count, a seed, a limit and the policy.
def check_case(python, pmap, rows, agents, seed, steps, policy) -> tuple[dict, list[str]]:  # noqa: PLR0913, PLR0917
    inst = pmap.instance(agents, seed)
    run = run_episode(policy, inst, steps, goal_seed=seed)
    moves = resolved_moves(run.positions)
    agreed = pogema_run(python, rows, agents, seed, moves)
    raw = pogema_run(python, rows, agents, seed, run.actions)
    failures = []
    if not (np.array_equal(agreed["starts"], inst.starts) and np.array_equal(agreed["goals0"], inst.goals)):
        failures.append("placement differs")
    if not np.array_equal(agreed["positions"], run.positions):
        failures.append("positions differ on agreeing moves")
    split = np.argwhere((agreed["goals"] != run.goals).any(axis=2))
    if len(split):
        t, i = split[0]
        if inst.goal_cells is not None and (agreed["goals"][t, i] == run.positions[t, i]).all():
            # POGEMA 1.4's draw from a map's goal cells compares the padded position with unpadded
            # cells, so it never excludes the agent's own cell; this world redraws it, as the issue asks.
            failures.append(f"from tick {t} on: POGEMA gave agent {i} its own cell as its next goal")
        else:
            failures.append(f"goal trace differs on agreeing moves from tick {t} (agent {i})")
    elif agreed["arrivals"].tolist() != run.arrivals or not np.isclose(agreed["throughput"], run.throughput):
        failures.append("arrivals or throughput differ")
    differ = contests = unexplained = 0
    for t in range(steps):
        pos, acts = raw["positions"][t], run.actions[t]
        ours, _ = resolve(inst.grid, pos, acts)
        c = contest(pos, acts, ours)
        contests += c
        if not np.array_equal(ours, raw["positions"][t + 1]):
            differ += 1
            unexplained += not c
    if unexplained:
        failures.append(f"{unexplained} ticks differ without a contest")
    if not prefixes_agree(goal_sequences(raw["goals"]), goal_sequences(run.goals)):
        failures.append("goal sequences differ")
    parted = np.flatnonzero((raw["positions"] != run.positions).any(axis=(1, 2)))
    row = {
        "map": pmap.name,
        "agents": agents,
        "seed": seed,
        "arrivals": int(sum(run.arrivals)),
        "throughput": run.throughput,
        "pogema_throughput": agreed["throughput"],
        "raw_pogema_throughput": raw["throughput"],
        "contest_ticks": contests,
        "differing_ticks": differ,
        "parted_at": int(parted[0]) if len(parted) else None,
    }
    return row, failures


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maps", required=True, help="a POGEMA maps.yaml")
    p.add_argument("--names", nargs="+", help="maps of the file to check (default: the first)")
    p.add_argument("--agents", nargs="+", type=int, default=[8, 16])
    p.add_argument("--seed", type=int, default=0, help="POGEMA seed: placement and goal generators")
    p.add_argument("--steps", type=int, default=256)
    p.add_argument("--venv", default="/tmp/pogema-1.4-venv", help="throwaway virtualenv for pogema")
    p.add_argument("--backend", default="numpy")
    p.add_argument("--fuzz", type=int, default=2000, help="random single ticks through both collision rules")
    args = p.parse_args(argv)

    maps = load_pogema_maps(args.maps)
    names = args.names or [next(iter(maps))]
    with open(args.maps) as f:
        import yaml

        texts = yaml.safe_load(f)
    python = pogema_python(args.venv)
    bad = 0
    if args.fuzz:
        ticks, differ, contested = rules_fuzz(python, args.fuzz, args.seed)
        print(f"collision rules on {ticks} random ticks: {differ} outcomes differ ({contested} with a contest)\n")
        bad = int(differ > 0)
    policy = load_policy(backend=args.backend)
    print(
        "| map | agents | seed | arrivals | throughput here | POGEMA, same moves | POGEMA, raw actions "
        "| contest ticks | differing ticks | trajectories part at | checks |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for name in names:
        for n in args.agents:
            row, failures = check_case(python, maps[name], texts[name], n, args.seed, args.steps, policy)
            bad += bool(failures)
            print(
                f"| {row['map']} | {n} | {row['seed']} | {row['arrivals']} | {row['throughput']:.4f} | "
                f"{row['pogema_throughput']:.4f} | {row['raw_pogema_throughput']:.4f} | {row['contest_ticks']} | "
                f"{row['differing_ticks']} | {row['parted_at'] if row['parted_at'] is not None else '-'} | "
                f"{'; '.join(failures) or 'all equal'} |",
                flush=True,
            )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
