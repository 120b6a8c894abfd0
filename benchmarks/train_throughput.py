"""Throughput of dhc-train's parts on this machine: learner updates/s and actor env steps/s.

    .venv/bin/python benchmarks/train_throughput.py              # the full grid (a few minutes)
    .venv/bin/python benchmarks/train_throughput.py --quick      # fewer settings

Learner: one process, `--threads` torch threads, updates on replayed windows (random binary
observations; the cost does not depend on their content), for the paper-size network (the
baseline, printed first) and a small one, over batch sizes and sequence lengths. Windows
are single-agent or multi-agent (then every agent has neighbours and the attention runs).
The bfloat16 table runs the same updates with the learner's encoder under bfloat16 autocast,
beside float32 (the baseline), for both nets.
Actor: one process, one thread, real curriculum episodes (untrained greedy network, which
mostly runs to the step limit), env steps per second.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from dhc_ros.policy.network import DHCNet, NetConfig, count_parameters
from dhc_ros.training.dqn.actor import RolloutActor
from dhc_ros.training.dqn.config import TrainConfig
from dhc_ros.training.dqn.learner import Learner
from dhc_ros.training.dqn.replay import Episode, SequenceReplay, pack_obs

NETS = {
    "paper": NetConfig(),
    "small": NetConfig(cnn_channels=32, hidden_dim=128),
}


def synthetic_episode(length: int, agents: int, seq_len: int, hidden: int, rng) -> Episode:
    nbrs = np.full((length + 1, agents, 2), -1, dtype=np.int16)
    if agents > 1:
        nbrs[:, :, 0] = (np.arange(agents) + 1) % agents
        nbrs[:, :, 1] = (np.arange(agents) - 1) % agents if agents > 2 else -1
    return Episode(
        obs_bits=pack_obs(rng.integers(0, 2, (length + 1, agents, 6, 9, 9))),
        neighbours=nbrs,
        hidden=np.zeros((-(-length // seq_len), agents, hidden), dtype=np.float16),
        actions=rng.integers(0, 5, length),
        rewards=np.full(length, -0.075, dtype=np.float32),
        learner=0,
        success=False,
        task=(agents, 10),
    )


def learner_rate(  # noqa: PLR0913, PLR0917 - one measured setting per argument, as the table prints them
    net: NetConfig, batch: int, seq: int, agents: int, repeats: int, threads: int, bf16: bool = False
) -> float:
    cfg = TrainConfig(
        net=net.to_dict(), batch_size=batch, seq_len=seq, learner_threads=threads, device="cpu", bf16_autocast=bf16
    )
    rep = SequenceReplay(capacity=100_000, seq_len=seq, n_step=2, gamma=0.99)
    rng = np.random.default_rng(0)
    for _ in range(max(4, batch // 8)):
        rep.add(synthetic_episode(64, agents, seq, net.hidden_dim, rng))
    learner = Learner(cfg, rep)
    learner.train(1)  # warm-up
    start = time.perf_counter()
    learner.train(repeats)
    return repeats / (time.perf_counter() - start)


def actor_rate(net: NetConfig, task: tuple[int, int], episodes: int) -> float:
    cfg = TrainConfig(net=net.to_dict(), num_actors=1, max_episode_steps=64, seq_len=16)
    torch.manual_seed(0)
    actor = RolloutActor(cfg, 0)
    actor.run_episode(task)  # warm-up
    steps, start = 0, time.perf_counter()
    for _ in range(episodes):
        _, summary = actor.run_episode(task)
        steps += summary["steps"]
    return steps / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="batch 32/64, seq 8/16, 1 agent only; fewer actor tasks")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the learner")
    p.add_argument("--agents", type=int, nargs="*", default=[1, 4], help="agents per replayed window")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    batches = [32, 64] if args.quick else [32, 64, 192]
    agents_list = [1] if args.quick else args.agents
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; learner threads {args.threads}")
    for name, net in NETS.items():
        print(
            f"  net {name}: {net.cnn_channels} channels, hidden {net.hidden_dim}, "
            f"{count_parameters(DHCNet(net)):,} parameters"
        )

    print("\nlearner updates/s (paper-size net is the baseline; 'x' = small / paper)")
    print(f"{'agents':>6} {'batch':>5} {'seq':>4} {'paper':>9} {'small':>9} {'x':>6}  transitions/s (small)")
    for agents in agents_list:
        for seq in (8, 16):
            for batch in batches:
                # The paper-size net at batch 192 x seq 16 x 4 agents takes about a minute per update here.
                big = batch * seq * agents > 192 * 16
                paper = learner_rate(NETS["paper"], batch, seq, agents, 1, args.threads) if not big else float("nan")
                small = learner_rate(NETS["small"], batch, seq, agents, 2 if big else 3, args.threads)
                print(
                    f"{agents:>6} {batch:>5} {seq:>4} {paper:>9.3f} {small:>9.3f} {small / paper:>6.1f}"
                    f"  {small * batch * seq:>8.0f}",
                    flush=True,
                )

    print("\nlearner updates/s with the encoder in bfloat16 (--bf16-autocast; float32 is the baseline)")
    print(f"{'net':>6} {'agents':>6} {'batch':>5} {'seq':>4} {'float32':>9} {'bf16':>9} {'x':>6}")
    for name, net in NETS.items():
        for agents in agents_list:
            fp32 = learner_rate(net, 32, 8, agents, 2, args.threads)
            bf16 = learner_rate(net, 32, 8, agents, 2, args.threads, bf16=True)
            print(f"{name:>6} {agents:>6} {32:>5} {8:>4} {fp32:>9.3f} {bf16:>9.3f} {bf16 / fp32:>6.2f}", flush=True)

    print("\nactor env steps/s (one process, one thread; episodes of <= 64 steps)")
    tasks = [(1, 10), (4, 20)] if args.quick else [(1, 10), (4, 20), (8, 30), (12, 40)]
    print(f"{'task':>10} {'paper':>9} {'small':>9} {'x':>6}")
    for task in tasks:
        paper = actor_rate(NETS["paper"], task, 2)
        small = actor_rate(NETS["small"], task, 2)
        print(f"{f'{task[0]}a {task[1]}x{task[1]}':>10} {paper:>9.1f} {small:>9.1f} {small / paper:>6.1f}", flush=True)
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
