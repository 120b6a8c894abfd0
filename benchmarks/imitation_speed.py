"""Speed of dhc-imitate's optimizer update on this machine, float32 (the baseline) beside bf16.

    .venv/bin/python benchmarks/imitation_speed.py                 # about a minute on one core
    .venv/bin/python benchmarks/imitation_speed.py --agents 32 --rounds 3

The update (`train_batch`, one step per batch) on one batch of real demonstrations (the planner's
plans of generated 40x40 instances), float32 against `bf16_autocast 1`: seconds per update, the
batch's cross-entropy under each, and the cosine between the two gradients (1 = the same direction).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np
import torch

from dhc_ros.policy.network import DHCNet
from dhc_ros.training.imitation.config import ImitationConfig
from dhc_ros.training.imitation.demos import expert_demo
from dhc_ros.training.imitation.losses import train_batch
from sim_world.instances import random_instance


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
    )
    demos = []
    while sum(d.num_agents for d in demos) < config.batch_agents:
        inst = random_instance(rng, 40, args.agents, 0.3)
        demo = expert_demo(inst, rng, config.planner_config())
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
    bench_update(args, rng)


if __name__ == "__main__":
    main()
