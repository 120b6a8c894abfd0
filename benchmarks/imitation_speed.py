"""Speed of dhc-imitate's two hot paths on this machine, each beside its baseline in this process.

    .venv/bin/python benchmarks/imitation_speed.py                 # about 2 minutes on one core
    .venv/bin/python benchmarks/imitation_speed.py --agents 32 --rounds 3

1. The optimizer's update (`train_batch`, one step per batch) on one batch of real demonstrations
   (the local expert's own rollouts on generated 40x40 instances), float32 (the baseline) against
   `bf16_autocast 1`: seconds per update, the batch's cross-entropy under each, and the cosine
   between the two gradients (1 = the same direction).
2. One tick of the local expert (`LocalExpert.actions`) for every agent of a generated instance,
   with each map's adjacency kept (`planner._grid_of`, as shipped) against rebuilt for every plan
   (the baseline, as before it was kept), and whether both give the same actions.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np
import torch

from dhc_ros.policy.network import DHCNet
from dhc_ros.training import planner
from dhc_ros.training.demos import local_expert_demo
from dhc_ros.training.imitation import ImitationConfig, train_batch
from dhc_ros.training.local_expert import LocalExpert
from dhc_ros.training.planner import PlannerConfig
from sim_world.instances import random_instance
from sim_world.sensing import bfs_distances


def median_seconds(fn, rounds: int) -> float:
    fn()  # warm-up: oneDNN picks its kernels on the first call
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_update(args, rng) -> None:
    config = ImitationConfig(
        cnn_channels=args.channels,
        batch_agents=args.batch_agents,
        step_per_batch=1,
        local_radius=4,
        planner_priority="cell",
    )
    demos = []
    while sum(d.num_agents for d in demos) < config.batch_agents:
        inst = random_instance(rng, 40, args.agents, 0.3)
        demo, _ = local_expert_demo(inst, rng, config.planner_config(), config.local_radius)
        if demo is not None:
            demos.append(demo)
    ticks = sum(d.num_agents * d.length for d in demos)
    agents = sum(d.num_agents for d in demos)
    print(f"update: {len(demos)} demonstrations, {agents} agents, {ticks} agent-ticks, {args.channels} conv channels")
    torch.manual_seed(0)
    net = DHCNet(config.net_config())
    opt = torch.optim.SGD(net.parameters(), lr=0.0)  # lr 0: every round sees the same weights
    results = {}
    for mode in (0, 1):
        c = dataclasses.replace(config, bf16_autocast=mode)
        seconds = median_seconds(lambda c=c: train_batch(net, opt, demos, c), args.rounds)
        stats = train_batch(net, opt, demos, c)
        grad = torch.cat([p.grad.flatten() for p in net.parameters()])
        results[mode] = (seconds, stats["ce"], grad)
    base, fast = results[0], results[1]
    cosine = float(base[2] @ fast[2] / base[2].norm() / fast[2].norm())
    print(f"  {'float32 (baseline)':<22} {base[0]:7.2f} s/update   ce {base[1]:.4f}")
    print(f"  {'bf16_autocast 1':<22} {fast[0]:7.2f} s/update   ce {fast[1]:.4f}   x{base[0] / fast[0]:.2f}")
    print(f"  gradient cosine, bf16 vs float32: {cosine:.5f}")


def bench_local_expert(args, rng) -> None:
    inst = random_instance(rng, 40, args.agents, 0.3)
    dist = bfs_distances(inst.grid, inst.goals)
    config = PlannerConfig(priority="cell")

    def tick():
        expert = LocalExpert(inst.grid, inst.goals, dist, np.random.default_rng(0), 4, config)
        return expert.actions(inst.starts)

    kept = planner._grid_of
    rebuilt = lambda shape, cells: planner._Grid(np.frombuffer(cells, dtype=np.uint8).reshape(shape))  # noqa: E731
    out = {}
    for label, grid_of in (("rebuilt (baseline)", rebuilt), ("kept (shipped)", kept)):
        planner._grid_of = grid_of
        try:
            out[label] = (median_seconds(tick, args.rounds), tick())
        finally:
            planner._grid_of = kept
    base = out["rebuilt (baseline)"]
    print(f"local expert: one tick of {args.agents} agents on 40x40")
    for label, (seconds, actions) in out.items():
        same = "same actions" if np.array_equal(actions, base[1]) else "ACTIONS DIFFER"
        print(f"  {label:<22} {seconds * 1000:7.1f} ms/tick   x{base[0] / seconds:.2f}   {same}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, default=16, help="agents per generated instance")
    p.add_argument("--channels", type=int, default=64, help="conv channels of the network (the shipped model: 64)")
    p.add_argument("--batch-agents", type=int, default=48, help="agents per batch (config/imitation_cpu.yaml: 48)")
    p.add_argument("--rounds", type=int, default=3, help="timed rounds per variant (the median is printed)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)  # as dhc-imitate runs
    rng = np.random.default_rng(args.seed)
    bench_local_expert(args, rng)
    bench_update(args, rng)


if __name__ == "__main__":
    main()
