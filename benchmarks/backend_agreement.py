"""How close the torch-free backends (onnx, numpy) and torch come to choosing differently, on whole test sets.

Every backend computes every tick of every episode on the same inputs (the first of `--backends`
drives, each keeps its own hidden state); per set and torch-free backend it prints how many greedy
actions differ from torch's, the largest |Q difference| and the smallest gap between an agent's best
and second-best torch Q seen anywhere (an argmax can flip only where that gap is below the Q
difference), and success / average step of the run. Greedy, as the paper's policy: the escape
rule's choice is a function of the argmax and the draws, so it inherits the same margin.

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


def _init(backends: list[str]) -> None:
    global _policies
    import torch

    torch.set_num_threads(1)
    from dhc_ros.policy.loader import load_policy

    _policies = [load_policy("", backend=b) for b in backends] + [load_policy("", backend="torch")]


def run_one(instance) -> dict:
    """One greedy episode driven by the first torch-free backend, the others and torch computing the same ticks."""
    *fast, ref = _policies
    world = World(instance, STEP_LIMIT)
    hidden = [p.initial_hidden(world.num_agents) for p in _policies]
    differ, max_dq, min_gap = [0] * len(fast), [0.0] * len(fast), np.inf
    where: list[list[tuple]] = [[] for _ in fast]  # (tick, agent, torch's top-2 gap there) of each difference
    while not world.finished:
        obs = world.observe(ref.config.fov_radius)
        out = [p.step(obs, world.positions, h) for p, h in zip(_policies, hidden, strict=True)]
        hidden = [o.hidden for o in out]
        top2 = np.sort(out[-1].q_values, axis=-1)[:, -2:]
        for i, o in enumerate(out[:-1]):
            differ[i] += int((o.actions != out[-1].actions).sum())
            for agent in np.flatnonzero(o.actions != out[-1].actions):
                where[i].append((world.tick, int(agent), float(top2[agent, 1] - top2[agent, 0])))
            max_dq[i] = max(max_dq[i], float(np.abs(o.q_values - out[-1].q_values).max()))
        min_gap = min(min_gap, float((top2[:, 1] - top2[:, 0]).min()))
        world.step(out[0].actions)
    return {
        "success": world.solved,
        "steps": world.tick,
        "differ": differ,
        "where": where,
        "max_dq": max_dq,
        "min_gap": min_gap,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--instances", nargs="+", required=True, metavar="SET.npz")
    p.add_argument("--limit", type=int, default=None, help="first K instances of each set")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument(
        "--backends",
        nargs="+",
        choices=["onnx", "numpy"],
        default=["onnx", "numpy"],
        help="torch-free backends to compare with torch; the first drives the episodes (default: onnx numpy)",
    )
    args = p.parse_args(argv)
    print(
        f"| set | instances | success ({args.backends[0]} drives) | avg step | backend | actions differing "
        "from torch | max abs dQ | min top-2 gap |"
    )
    print("|---|---:|---:|---:|---|---:|---:|---:|")
    ctx = multiprocessing.get_context("spawn")
    start = time.perf_counter()
    with concurrent.futures.ProcessPoolExecutor(
        args.workers, mp_context=ctx, initializer=_init, initargs=(args.backends,)
    ) as pool:
        for path in args.instances:
            insts = load_npz(path, args.limit)
            rows = list(pool.map(run_one, insts, chunksize=max(1, len(insts) // (8 * args.workers))))
            steps = [r["steps"] if r["success"] else STEP_LIMIT for r in rows]
            gap = min(r["min_gap"] for r in rows)
            for i, backend in enumerate(args.backends):
                print(
                    f"| {os.path.basename(path)} | {len(rows)} | {np.mean([r['success'] for r in rows]):.3f} | "
                    f"{np.mean(steps):.2f} | {backend} | {sum(r['differ'][i] for r in rows)} | "
                    f"{max(r['max_dq'][i] for r in rows):.2e} | {gap:.2e} |",
                    flush=True,
                )
            for i, backend in enumerate(args.backends):  # where an action differs, and torch's margin there
                for k, r in enumerate(rows):
                    for tick, agent, margin in r["where"][i]:
                        print(
                            f"  {os.path.basename(path)}[{k}] {backend}: tick {tick} agent {agent}, "
                            f"torch's top-2 Q gap there {margin:.2e}",
                            flush=True,
                        )
    print(f"\n{time.perf_counter() - start:.0f} s, {args.workers} worker(s); command: {' '.join(sys.argv)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
