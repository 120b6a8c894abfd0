"""Checks of a network during a run, on generated validation instances, never the test sets."""

from __future__ import annotations

import numpy as np
import torch

from dhc_ros.policy.inference import DHCPolicy
from dhc_ros.policy.network import DHCNet
from dhc_ros.runtime.centralized import run_episode
from dhc_ros.training.imitation.config import ImitationConfig
from dhc_ros.training.imitation.demos import NO_LABEL, Demo
from sim_world.instances import Instance, random_instance
from sim_world.world import STEP_LIMIT


def validation_sets(config: ImitationConfig) -> dict[int, list[Instance]]:
    """`eval_instances` instances per agent count of `eval_sets`, drawn by the test sets' recipe
    (40x40, density 0.3) from `eval_seed`: the same instances on every call."""
    sets = {}
    for part in config.eval_sets.split(","):
        if part.strip():
            n = int(part)
            rng = np.random.default_rng([config.eval_seed, n])
            sets[n] = [
                random_instance(rng, 40, n, 0.3, name=f"validation_{n}agents_{i}") for i in range(config.eval_instances)
            ]
    return sets


def eval_key(config: ImitationConfig) -> str:
    """What the evaluations ran on: a best score only compares with scores on the same instances."""
    return f"generated seed {config.eval_seed}; sets {config.eval_sets}; {config.eval_instances} instances"


def cpu_copy(net: DHCNet) -> DHCNet:
    """`net` itself when it is on the CPU, else a CPU copy (rollouts and evaluation run on the CPU)."""
    if next(net.parameters()).device.type == "cpu":
        return net
    out = DHCNet(net.config)
    out.load_state_dict({k: v.cpu() for k, v in net.state_dict().items()})
    out.train(net.training)
    return out


def evaluate(
    net: DHCNet, sets: dict[int, list[Instance]], max_steps: int = STEP_LIMIT
) -> dict[int, tuple[float, float]]:
    """Success rate and average steps (failures count as `max_steps`) per agent count."""
    net.eval()
    policy = DHCPolicy(cpu_copy(net))  # the runner, as at test time, feeds the policy on the CPU
    out = {}
    for n, instances in sets.items():
        results = [run_episode(policy, inst, max_steps) for inst in instances]
        out[n] = (float(np.mean([r.success for r in results])), float(np.mean([r.steps for r in results])))
    net.train()
    return out


def eval_score(figures: dict[int, tuple[float, float]]) -> float:
    """Higher is better: mean success, then fewer steps."""
    if not figures:
        return 0.0
    return float(np.mean([s for s, _ in figures.values()]) - 1e-4 * np.mean([a for _, a in figures.values()]))


@torch.no_grad()
def imitation_accuracy(net: DHCNet, demos: list[Demo]) -> float:
    """Share of labelled agent-ticks where argmax Q is the demonstrated action (teacher-forced states)."""
    correct = count = 0
    for d in demos:
        h = net.initial_hidden(d.num_agents)
        for t in range(d.length):
            q, h = net(torch.from_numpy(d.obs[t].astype(np.float32)), h, torch.from_numpy(d.comm[t]))
            valid = d.labels[t] != NO_LABEL
            correct += int((q.argmax(-1).numpy() == d.labels[t])[valid].sum())
            count += int(valid.sum())
    return correct / max(count, 1)
