"""`dhc-failures`: why the agents of the failed instances did not reach their goals.

    dhc-eval --checkpoint CK.pt --instances SET.npz --trace trace.npz
    dhc-failures --instances SET.npz --trace trace.npz [--window 10] [--json OUT]

For every instance of a `dhc-eval --trace` file where some agent is off its goal at the end,
each such agent gets one class, read from the last ticks of the trace:

- `swinging`: it moved in the last `window` ticks, over at most 3 cells, and came back to a cell
  it had left (an oscillation);
- `wandering`: it moved in the last `window` ticks otherwise;
- standing still for the whole window, by what its last action did:
  - `stays`: it chose to stay;
  - `obstacle`: it pushes into an obstacle or the map's edge;
  - `head-on`: it pushes into an agent that pushes back into it; each record says how many free
    cells are beside it (`free_beside`), and the totals count those with at most one
    (`head_on_corridor`), where giving way means backing up;
  - `queue`: it pushes into an agent off its goal that does not push back;
  - `parked`: it pushes into an agent parked on its goal;
  - `contested`: it pushes into a free cell and loses it to another agent each tick.

These are the classes the model card's failure counts use. A failure is judged on the state
at the step limit only, so an instance that ran out of time while still making progress shows
up as `wandering`.

Each failed instance also gets `cycle`: the period `p` with which the joint positions of all
agents repeat at the end of the trace (over at least `window` ticks and two periods; of several,
the one repeating since the earliest tick), and `since`, that tick; `None` when they do not
repeat. Period 1 means no agent moves.
The positions say nothing of the recurrent state, so a cycle is how the trace ends, not a proof
that the run would never leave it.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys

import numpy as np

from sim_world.grid import ACTION_DELTAS, STAY
from sim_world.instances import load_npz, open_npz

MOVING = ("swinging", "wandering")
STILL = ("stays", "obstacle", "head-on", "queue", "parked", "contested")
CLASSES = MOVING + STILL
SWING_CELLS = 3  # a period-2 or period-3 swing visits at most 3 cells


def classify_agents(
    grid: np.ndarray, goals: np.ndarray, positions: np.ndarray, actions: np.ndarray, window: int = 10
) -> list[dict]:
    """One record per agent off its goal at the end of a run: its class and where it stands.

    `positions` (T+1, n, 2) and `actions` (T, n) as `dhc-eval --trace` writes them; `actions[t]`
    took `positions[t]` to `positions[t + 1]`."""
    grid = np.asarray(grid)
    goals = np.asarray(goals, dtype=np.int64)
    positions = np.asarray(positions, dtype=np.int64)
    actions = np.asarray(actions, dtype=np.int64)
    if positions.ndim != 3 or positions.shape[1:] != (len(goals), 2):
        raise ValueError(f"positions must have shape (T+1, {len(goals)}, 2), got {positions.shape}")
    if actions.shape != (positions.shape[0] - 1, len(goals)):
        raise ValueError(f"actions must have shape ({positions.shape[0] - 1}, {len(goals)}), got {actions.shape}")
    final = positions[-1]
    off = np.flatnonzero((final != goals).any(axis=1))
    if len(off) == 0 or len(actions) == 0:
        return []
    h, w = grid.shape
    before, last = positions[-2], actions[-1]
    target = before + ACTION_DELTAS[last]
    occupant = {tuple(p): j for j, p in enumerate(before.tolist())}
    recent = positions[-(window + 1) :]
    records = []
    for i in off.tolist():
        path = [tuple(p) for p in recent[:, i].tolist()]
        visits = [p for k, p in enumerate(path) if k == 0 or p != path[k - 1]]  # one entry per arrival
        record = {"agent": i, "cell": final[i].tolist()}
        if len(visits) > 1:
            came_back = len(visits) > len(set(visits))
            record["class"] = "swinging" if came_back and len(set(visits)) <= SWING_CELLS else "wandering"
        elif last[i] == STAY:
            record["class"] = "stays"
        else:
            r, c = target[i].tolist()
            j = occupant.get((r, c))
            if not (0 <= r < h and 0 <= c < w) or grid[r, c]:
                record["class"] = "obstacle"
            elif j is None:
                record["class"] = "contested"
            elif (target[j] == before[i]).all():
                record["class"] = "head-on"
                record["other"] = j
                record["free_beside"] = _free_beside(grid, occupant, before[i])
            elif (before[j] == goals[j]).all():
                record["class"], record["other"] = "parked", j
            else:
                record["class"], record["other"] = "queue", j
        records.append(record)
    return records


def joint_cycle(positions: np.ndarray, window: int = 10) -> dict | None:
    """`{"period": p, "since": t}` when `positions[t + p] == positions[t]` for every agent from
    tick `t` to the end, over at least max(`window`, 2p) ticks. Of all such p, the one that has
    held the longest (then the shortest): a cycle that pauses for a while also repeats with
    period 1 over the pause, and that is not its period."""
    flat = np.asarray(positions).reshape(len(positions), -1)
    best = None
    for p in range(1, (len(flat) - 1) // 2 + 1):
        same = (flat[p:] == flat[:-p]).all(axis=1)
        need = max(window, 2 * p)
        if len(same) < need or not same[-need:].all():
            continue
        broken = np.flatnonzero(~same)
        since = int(broken[-1]) + 1 if len(broken) else 0
        if best is None or since < best["since"]:
            best = {"period": p, "since": since}
    return best


def _free_beside(grid: np.ndarray, taken: dict, cell: np.ndarray) -> int:
    h, w = grid.shape
    free = 0
    for dr, dc in ACTION_DELTAS[1:].tolist():
        r, c = int(cell[0]) + dr, int(cell[1]) + dc
        free += 0 <= r < h and 0 <= c < w and not grid[r, c] and (r, c) not in taken
    return free


def report(instances_path: str, trace_path: str, window: int = 10) -> dict:
    """The classes of every failed instance of a trace, and their totals."""
    instances = load_npz(instances_path)
    with open_npz(trace_path) as trace:
        keys = sorted(int(k.split("_")[1]) for k in trace.files if k.startswith("positions_"))
        if not keys:
            raise ValueError(f"{trace_path}: no positions_<i> arrays (write it with dhc-eval --trace)")
        if keys[-1] >= len(instances):
            raise ValueError(f"{trace_path}: has instance {keys[-1]}, but {instances_path} holds {len(instances)}")
        failed, escape_totals = [], []
        for i in keys:
            inst = instances[i]
            records = classify_agents(inst.grid, inst.goals, trace[f"positions_{i}"], trace[f"actions_{i}"], window)
            # Escape moves per agent, where the trace has them (dhc-eval writes escapes_<i>).
            escapes = trace[f"escapes_{i}"].tolist() if f"escapes_{i}" in trace.files else None
            if records:
                cycle = joint_cycle(trace[f"positions_{i}"], window)
                failed.append({"index": i, "agents": records, "cycle": cycle, "escapes": escapes})
            if escapes is not None:
                escape_totals.append(sum(escapes))
    counts = collections.Counter(r["class"] for f in failed for r in f["agents"])
    corridor = sum(r.get("free_beside", 2) <= 1 for f in failed for r in f["agents"] if r["class"] == "head-on")
    return {
        "instances": instances_path,
        "trace": trace_path,
        "window": window,
        "runs": len(keys),
        "failed": len(failed),
        "off_goal": int(sum(counts.values())),
        "classes": {k: int(counts[k]) for k in CLASSES},
        "head_on_corridor": int(corridor),
        "in_cycle": sum(f["cycle"] is not None for f in failed),
        "frozen": sum(f["cycle"] is not None and f["cycle"]["period"] == 1 for f in failed),
        # Escape moves over all runs and over the failed ones (None: a trace without them).
        "escapes": int(sum(escape_totals)) if escape_totals else None,
        "escapes_failed": int(sum(sum(f["escapes"]) for f in failed)) if escape_totals else None,
        "failures": failed,
    }


def format_report(rep: dict) -> str:
    classes = rep["classes"]
    lines = [
        f"{rep['instances']}: {rep['failed']} of {rep['runs']} runs failed, {rep['off_goal']} agents off their goals",
        "| " + " | ".join(CLASSES) + " |",
        "|" + "---:|" * len(CLASSES),
        "| " + " | ".join(str(classes[k]) for k in CLASSES) + " |",
        f"head-on with at most one free cell beside: {rep['head_on_corridor']}",
        f"failed runs ending in a cycle of the joint positions: {rep['in_cycle']} of {rep['failed']}"
        f" ({rep['frozen']} frozen, period 1)",
    ]
    if rep["escapes"] is not None:
        lines.append(f"escape moves: {rep['escapes']} in all runs, {rep['escapes_failed']} in the failed ones")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dhc-failures", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--instances", required=True, metavar="SET.npz", help="the set the trace was run on")
    p.add_argument("--trace", required=True, metavar="TRACE.npz", help="a dhc-eval --trace file of that set")
    p.add_argument("--window", type=int, default=10, help="ticks an agent must stand still to count as stuck")
    p.add_argument("--json", metavar="OUT", help="write the totals and every failed agent as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.window < 1:
        print("dhc-failures: --window must be at least 1", file=sys.stderr)
        return 2
    try:
        rep = report(args.instances, args.trace, args.window)
    except (OSError, ValueError, KeyError) as exc:
        print(f"dhc-failures: {exc}", file=sys.stderr)
        return 2
    print(format_report(rep))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rep, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
