"""Quality and speed of the demonstration planner on the authors' 40x40 test sets.

    .venv/bin/python benchmarks/planner_quality.py [--limit 200] [--testsets ../shared/data/dhc_testsets]

Each plan is executed through the world's collision rules and must reach every goal without a
collision; the table puts its makespan beside the lower bound (longest single-agent path).
"""

import argparse
import time

import numpy as np

from dhc_ros.training.imitation.planner import plan
from sim_world.collisions import tick
from sim_world.instances import load_npz


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--limit", type=int, default=200, help="instances per set (default 200)")
    parser.add_argument("--testsets", default="../shared/data/dhc_testsets", help="folder of the .npz sets")
    args = parser.parse_args()
    print("| agents | solved | makespan (solved) | lower bound (solved) | sum of costs | ms / instance |")
    print("|---:|---:|---:|---:|---:|---:|")
    for n in (4, 8, 16, 32, 64):
        insts = load_npz(f"{args.testsets}/40x40_{n}agents_0.3density.npz", limit=args.limit)
        makespans, bounds, costs = [], [], []
        t0 = time.perf_counter()
        for inst in insts:
            p = plan(inst.grid, inst.starts, inst.goals)
            if p is None:
                continue
            pos = inst.starts.copy()
            for actions in p.actions:
                result = tick(inst.grid, pos, actions, inst.goals)
                if result.collided.any():
                    raise SystemExit(f"{inst.name}: the plan collides under the world's rules")
                pos = result.positions
            if not (pos == inst.goals).all():
                raise SystemExit(f"{inst.name}: the plan does not reach every goal")
            makespans.append(p.makespan)
            bounds.append(inst.lower_bound())
            costs.append(p.sum_of_costs)
        ms = (time.perf_counter() - t0) / len(insts) * 1000
        print(
            f"| {n} | {len(makespans)}/{len(insts)} | {np.mean(makespans):.2f} | {np.mean(bounds):.2f} | "
            f"{np.mean(costs):.1f} | {ms:.0f} |"
        )


if __name__ == "__main__":
    main()
