"""How close the numpy and torch backends come to choosing differently, on whole test sets.

Both backends compute every tick of every episode on the same inputs (the numpy one drives); per
set it prints how many greedy actions differ, the largest |Q difference| and the smallest gap
between an agent's best and second-best Q seen anywhere (an argmax can flip only where that gap is
below the Q difference), and success / average step of the run. Greedy, as the paper's policy:
the escape rule's choice is a function of the argmax and the draws, so it inherits the same margin.

    .venv/bin/python benchmarks/backend_agreement.py \
        --instances ../shared/data/dhc_testsets/40x40_*agents_0.3density.npz
    .venv/bin/python benchmarks/backend_agreement.py --instances SET.npz --limit 20 --workers 1
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import os
import sys
import time

import numpy as np

from sim_world.instances import load_npz
from sim_world.world import STEP_LIMIT, World


def _init() -> None:
    global _pair
    import torch

    torch.set_num_threads(1)
    from dhc_ros.policy.loader import load_policy

    _pair = (load_policy("", backend="numpy"), load_policy("", backend="torch"))


def run_one(instance) -> dict:
    """One greedy episode driven by the numpy backend, with torch computing the same ticks beside it."""
    fast, ref = _pair
    world = World(instance, STEP_LIMIT)
    h_fast = fast.initial_hidden(world.num_agents)
    h_ref = ref.initial_hidden(world.num_agents)
    differ, max_dq, min_gap = 0, 0.0, np.inf
    while not world.finished:
        obs = world.observe(fast.config.fov_radius)
        a, b = fast.step(obs, world.positions, h_fast), ref.step(obs, world.positions, h_ref)
        h_fast, h_ref = a.hidden, b.hidden
        differ += int((a.actions != b.actions).sum())
        max_dq = max(max_dq, float(np.abs(a.q_values - b.q_values).max()))
        top2 = np.sort(b.q_values, axis=-1)[:, -2:]
        min_gap = min(min_gap, float((top2[:, 1] - top2[:, 0]).min()))
        world.step(a.actions)
    return {"success": world.solved, "steps": world.tick, "differ": differ, "max_dq": max_dq, "min_gap": min_gap}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--instances", nargs="+", required=True, metavar="SET.npz")
    p.add_argument("--limit", type=int, default=None, help="first K instances of each set")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = p.parse_args(argv)
    print("| set | instances | success (numpy drives) | avg step | actions differing | max abs dQ | min top-2 gap |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    ctx = multiprocessing.get_context("spawn")
    start = time.perf_counter()
    with concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=ctx, initializer=_init) as pool:
        for path in args.instances:
            insts = load_npz(path, args.limit)
            rows = list(pool.map(run_one, insts, chunksize=max(1, len(insts) // (8 * args.workers))))
            steps = [r["steps"] if r["success"] else STEP_LIMIT for r in rows]
            print(
                f"| {os.path.basename(path)} | {len(rows)} | {np.mean([r['success'] for r in rows]):.3f} | "
                f"{np.mean(steps):.2f} | {sum(r['differ'] for r in rows)} | {max(r['max_dq'] for r in rows):.2e} | "
                f"{min(r['min_gap'] for r in rows):.2e} |",
                flush=True,
            )
    print(f"\n{time.perf_counter() - start:.0f} s, {args.workers} worker(s); command: {' '.join(sys.argv)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
