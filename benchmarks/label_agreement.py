"""Where a checkpoint's greedy moves differ from the decentralised expert's labels, on its own rollouts.

    .venv/bin/python benchmarks/label_agreement.py --checkpoint models/dhc_default.pt \
        --instances val/40x40_16agents_0.3density_seed4242.npz --limit 30

The checkpoint drives every agent greedily (DAgger rollouts, as `dhc-imitate` makes them, with the
head-on rule and rule memory 16); the local expert labels each visited state once per priority
order of `--priorities`. The first table compares the orders' labels with each other and with
the policy; the second sorts the policy's differences from the first order's labels by kind, at
encounters (an off-goal agent-tick with another agent within 2 cells) and away from them. Why: the
figures say which decisions the policy gets wrong (models/dhc_default_experiments.md, section "A priority
order the agents can see"), and nothing in training prints them.
"""

import collections

import numpy as np
import torch
from rollout_args import checkpoint_parser, local_rollout, near_another  # beside this script

from dhc_ros.policy.inference import DHCPolicy
from dhc_ros.training.demos import NO_LABEL
from dhc_ros.training.planner import PRIORITIES, PlannerConfig
from sim_world.instances import load_npz

OPPOSITE = np.array([0, 2, 1, 4, 3])  # the move back, per action
KINDS = (
    "label steps aside, policy heads for its goal",
    "policy steps aside, label heads for the goal",
    "another move as short (a tie)",
    "another move, neither shortens the way",
    "the opposite move",
    "label waits, policy moves",
    "label moves, policy waits",
)


def kinds_of(labels: np.ndarray, chosen: np.ndarray, shortens: np.ndarray) -> list[np.ndarray]:
    """Masks, one per entry of KINDS, over agent-ticks where `chosen` differs from `labels`;
    `shortens (m, 4)` says which of the four moves shortens the way to the goal."""
    rows = np.arange(len(labels))
    lab_short = shortens[rows, np.clip(labels - 1, 0, 3)]
    pol_short = shortens[rows, np.clip(chosen - 1, 0, 3)]
    moves = (labels != 0) & (chosen != 0)
    other = moves & (chosen != labels) & (chosen != OPPOSITE[labels])
    return [
        other & pol_short & ~lab_short,
        other & ~pol_short & lab_short,
        other & pol_short & lab_short,
        other & ~pol_short & ~lab_short,
        moves & (chosen == OPPOSITE[labels]),
        (labels == 0) & (chosen != 0),
        (labels != 0) & (chosen == 0),
    ]


def main() -> None:
    parser = checkpoint_parser(__doc__, limit=30)
    parser.add_argument(
        "--priorities", nargs="+", default=list(PRIORITIES), choices=PRIORITIES, help="orders to label with"
    )
    parser.add_argument(
        "--max-steps", type=int, default=200, help="rollout length limit (dhc-imitate's dagger_max_steps)"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    net = DHCPolicy.from_checkpoint(args.checkpoint).net
    net.eval()
    agree = collections.Counter()
    kinds = collections.Counter()
    solved_count = 0
    insts = load_npz(args.instances, limit=args.limit)
    for inst in insts:
        demos = []
        for priority in args.priorities:
            planner = PlannerConfig(restarts=10, priority=priority)
            demo, solved = local_rollout(net, inst, planner, args.max_steps)
            demos.append(demo)
        first = demos[0]
        if any(not np.array_equal(d.chosen, first.chosen) for d in demos):
            raise SystemExit(f"{inst.name}: the rollouts differ between orders; the policy must be deterministic")
        solved_count += solved
        labelled = np.logical_and.reduce([d.labels != NO_LABEL for d in demos])
        off = first.off_goal() & labelled
        c = first.obs.shape[-1] // 2
        near = near_another(first)
        for where, mask in (("encounters", off & near), ("elsewhere", off & ~near)):
            agree[where, "agent-ticks"] += int(mask.sum())
            for p, d in zip(args.priorities, demos, strict=True):
                agree[where, f"policy = {p} label"] += int((d.chosen == d.labels)[mask].sum())
            if len(demos) > 1:
                agree[where, "labels agree"] += int(
                    np.logical_and.reduce([d.labels == first.labels for d in demos])[mask].sum()
                )
            outcome = "solved" if solved else "failed"
            labels, chosen = first.labels[mask], first.chosen[mask]
            shortens = first.obs[:, :, 2:6, c, c][mask] > 0
            kinds[where, outcome, "differ"] += int((labels != chosen).sum())
            kinds[where, outcome, "agent-ticks"] += int(mask.sum())
            for name, m in zip(KINDS, kinds_of(labels, chosen, shortens), strict=True):
                kinds[where, outcome, name] += int(m.sum())
    print(f"{args.checkpoint} on {len(insts)} instances of {args.instances}: {solved_count} solved")
    columns = [f"policy = {p} label" for p in args.priorities] + (["labels agree"] if len(args.priorities) > 1 else [])
    print("\n| off-goal agent-ticks at | agent-ticks | " + " | ".join(columns) + " |")
    print("|---|" + "---:|" * (1 + len(columns)))
    for where in ("encounters", "elsewhere"):
        n = agree[where, "agent-ticks"]
        cells = [str(n)] + [f"{100 * agree[where, k] / max(n, 1):.1f}%" for k in columns]
        print(f"| {where} | " + " | ".join(cells) + " |")
    print(f"\nDifferences from the {args.priorities[0]} labels, by kind:\n")
    print("| where | rollouts | agent-ticks | differ | " + " | ".join(KINDS) + " |")
    print("|---|---|" + "---:|" * (2 + len(KINDS)))
    for where in ("encounters", "elsewhere"):
        for outcome in ("solved", "failed"):
            row = [kinds[where, outcome, k] for k in ("agent-ticks", "differ", *KINDS)]
            print(f"| {where} | {outcome} | " + " | ".join(str(v) for v in row) + " |")


if __name__ == "__main__":
    main()
