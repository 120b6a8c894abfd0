"""What the communication rounds change in a checkpoint's greedy decisions, on its own rollouts.

    .venv/bin/python benchmarks/comm_effect.py --checkpoint models/dhc_default.pt \
        --instances fresh/40x40_16agents_0.3density_seed4246.npz --limit 12

The checkpoint drives every agent greedily (DAgger rollouts as `dhc-imitate` makes them, labelled
by the local expert in distance order with the head-on rule and rule memory 16). At every visited
off-goal agent-tick it reads the dueling head twice: on the agent's message before the rounds
(what it would do from its own observation and memory alone) and after them (what it does). It
prints how often the rounds change the action, and how often each agrees with the label: at
encounters (another agent within 2 cells), with a neighbour further away, and alone. Why: the
rounds are where agents coordinate, and neither the loss nor the success rate says whether they
move decisions towards the expert's.
"""

from __future__ import annotations

import collections

import numpy as np
import torch
from rollout_args import checkpoint_parser, local_rollout, near_another  # beside this script

from dhc_ros.policy.inference import DHCPolicy
from dhc_ros.training.demos import NO_LABEL
from dhc_ros.training.planner import PlannerConfig
from sim_world.instances import load_npz

PLACES = ("encounter", "neighbour further away", "alone")


@torch.inference_mode()
def before_and_after(net, demo) -> tuple[np.ndarray, np.ndarray]:
    """`(T, n)` greedy actions from the messages before and after the rounds, along `demo`."""
    h = net.initial_hidden(demo.num_agents)
    pre, post = [], []
    for t in range(demo.length):
        e = net.encode(torch.from_numpy(demo.obs[t].astype(np.float32)), h)
        pre.append(net.q_values(e).argmax(-1).numpy())
        h = net.communicate(e, torch.from_numpy(demo.comm[t]))
        post.append(net.q_values(h).argmax(-1).numpy())
    return np.stack(pre), np.stack(post)


def main() -> None:
    args = checkpoint_parser(__doc__, limit=12).parse_args()
    torch.set_num_threads(1)
    net = DHCPolicy.from_checkpoint(args.checkpoint).net
    count = collections.Counter()
    insts = load_npz(args.instances, limit=args.limit)
    solved_count = 0
    for inst in insts:
        demo, solved = local_rollout(net, inst, PlannerConfig(restarts=10))
        solved_count += solved
        pre, post = before_and_after(net, demo)
        if not np.array_equal(post, demo.chosen):
            raise SystemExit(f"{inst.name}: the actions after the rounds are not the rollout's; the benchmark is wrong")
        near = near_another(demo)
        talks = demo.comm.sum(-1) > 1
        off = demo.off_goal() & (demo.labels != NO_LABEL)
        outcome = "solved" if solved else "failed"
        for place, mask in zip(PLACES, (off & near, off & ~near & talks, off & ~talks), strict=True):
            for key in (outcome, "all"):
                count[place, key, "n"] += int(mask.sum())
                count[place, key, "changed"] += int((pre != post)[mask].sum())
                count[place, key, "before"] += int((pre == demo.labels)[mask].sum())
                count[place, key, "after"] += int((post == demo.labels)[mask].sum())
    print(f"{args.checkpoint} on {len(insts)} instances of {args.instances}: {solved_count} solved\n")
    header = (
        "off-goal agent-ticks",
        "rollouts",
        "agent-ticks",
        "rounds change the action",
        "before = label",
        "after = label",
    )
    print("| " + " | ".join(header) + " |")
    print("|---|---|---:|---:|---:|---:|")
    for place in PLACES:
        for key in ("solved", "failed", "all"):
            n = count[place, key, "n"]
            cells = [f"{100 * count[place, key, k] / max(n, 1):.1f}%" for k in ("changed", "before", "after")]
            print(f"| {place} | {key} | {n} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
