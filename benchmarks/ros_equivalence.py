"""A larger equivalence run than CI's: the ROS execution against the centralized runner, tick for tick.

Three groups, as issue 3 asks: seeded random 20x20 maps with 8 agents, and the shared test
sets' 40x40 instances with 16 and 32 agents (the first N of each). Each group runs through
`dhc_ros.runtime.ros.evaluate` (a real world process and agent processes over DDS, or all agents
in one process with --single-process) and through `dhc_ros.runtime.centralized.run_episode`, and the script
prints, per group, how many instances agree in every action and position, the solved counts,
the timeouts and malformed counters the world reported, and the ticks per second.

    .venv/bin/python benchmarks/ros_equivalence.py                                   # untrained, 4 per group
    .venv/bin/python benchmarks/ros_equivalence.py --checkpoint models/dhc_default.pt --instances 8
    .venv/bin/python benchmarks/ros_equivalence.py --groups 8 16 --single-process
    .venv/bin/python benchmarks/ros_equivalence.py --comm direct --instances 7        # agents subscribe to each other

A script, not a test: with 32 agents on two cores a group takes minutes. Exit 0 when every
instance agreed, 1 otherwise. ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a private domain per run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

TESTSET = "/work/shared/data/dhc_testsets/40x40_{n}agents_0.3density.npz"
RANDOM_SEED = 2024  # of the 8-agent 20x20 group


def group_instances(agents: int, count: int):
    """The group's instances: random 20x20 maps for 8 agents, else the shared 40x40 test set's first ones."""
    from sim_world.instances import load_npz, random_instance

    if agents == 8:
        rng = np.random.default_rng(RANDOM_SEED)
        return [random_instance(rng, 20, 8, 0.3, f"random20_s{RANDOM_SEED}[{i}]") for i in range(count)], "random 20x20"
    path = TESTSET.format(n=agents)
    return load_npz(path, limit=count), os.path.basename(path)


def same(ros, ref) -> bool:
    return (
        ros.success == ref.success
        and ros.steps == ref.steps
        and np.array_equal(ros.actions, ref.actions)
        and np.array_equal(ros.positions, ref.positions)
    )


def first_difference(ros, ref) -> str:
    ticks = min(len(ros.actions), len(ref.actions))
    for t in range(ticks):
        if not np.array_equal(ros.actions[t], ref.actions[t]):
            agents = np.flatnonzero(ros.actions[t] != ref.actions[t]).tolist()
            return f"tick {t}, agents {agents}"
    return f"lengths {len(ros.actions)} vs {len(ref.actions)}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", default="", help="network of every agent (default: the shipped model)")
    p.add_argument("--untrained", action="store_true", help="the paper-size untrained network (seed 0) instead")
    p.add_argument("--instances", type=int, default=4, help="instances per group")
    p.add_argument("--groups", type=int, nargs="+", default=[8, 16, 32], help="agent counts (8: random 20x20)")
    p.add_argument("--max-steps", type=int, default=64, help="step limit of every episode")
    p.add_argument("--single-process", action="store_true", help="host all agent nodes in one process")
    p.add_argument("--single-from", type=int, default=16, help="groups this large run single-process anyway")
    p.add_argument("--json", default=None, help="also write the per-group summary here")
    p.add_argument("--seed", type=int, default=0, help="run seed of the action-selection draws")
    p.add_argument(
        "--comm",
        choices=["relay", "direct"],
        default="relay",
        help="agents' messages through the world's relay, or direct between the agents",
    )
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from dhc_ros.policy.contract import CheckpointError
    from dhc_ros.policy.loader import UNTRAINED, describe, load_policy
    from dhc_ros.runtime import ros as ros_runtime
    from dhc_ros.runtime.centralized import run_episode

    checkpoint = UNTRAINED if args.untrained else os.path.abspath(args.checkpoint) if args.checkpoint else ""
    try:
        policy = load_policy(checkpoint)  # the agents' own loader: same weights, same refusals
    except CheckpointError as err:
        print(f"ros_equivalence: {err}", file=sys.stderr)
        return 2
    print(
        f"network: {describe(checkpoint)}, {policy.backend} backend; action selection {policy.selection.mode}, "
        f"seed {args.seed}; step limit {args.max_steps}; comm {args.comm}",
        flush=True,
    )
    summary = []
    for agents in args.groups:
        instances, source = group_instances(agents, args.instances)
        single = args.single_process or agents >= args.single_from
        start = time.monotonic()
        counters: list[dict] = []
        try:
            results = ros_runtime.evaluate(
                checkpoint,
                instances,
                args.max_steps,
                single_process=single,
                counters=counters,
                seed=args.seed,
                comm=args.comm,
            )
        except ros_runtime.RosRuntimeError as err:
            print(f"{agents} agents ({source}): ROS run failed: {err}", flush=True)
            summary.append({"agents": agents, "source": source, "error": str(err)})
            continue
        wall = time.monotonic() - start
        # Episode k of the group's run: the same draws as the world keyed them.
        refs = [run_episode(policy, inst, args.max_steps, args.seed, k) for k, inst in enumerate(instances)]
        equal = [same(r, ref) for r, ref in zip(results, refs, strict=True)]
        row = {
            "agents": agents,
            "source": source,
            "hosting": "single process" if single else "one process each",
            "comm": args.comm,
            "equal": sum(equal),
            "total": len(equal),
            "solved_ros": sum(r.success for r in results),
            "solved_centralized": sum(r.success for r in refs),
            "msg_timeouts": sum(sum(c["msg_timeouts"]) for c in counters),
            "action_timeouts": sum(sum(c["action_timeouts"]) for c in counters),
            "malformed": sum(sum(c["malformed"].values()) + sum(c["agent_malformed"]) for c in counters),
            "ticks_per_s_median": float(np.median([c["ticks_per_s"] for c in counters if c["ticks_per_s"]])),
            "join_s_median": float(np.median([c.get("join_s", 0.0) for c in counters])),
            "wall_s": round(wall, 1),
            "differences": {
                instances[k].name: first_difference(results[k], refs[k]) for k, ok in enumerate(equal) if not ok
            },
        }
        summary.append(row)
        print(
            f"{agents} agents ({source}, {row['hosting']}): equal {row['equal']}/{row['total']}, "
            f"solved {row['solved_ros']} (centralized {row['solved_centralized']}), "
            f"timeouts msg {row['msg_timeouts']} / action {row['action_timeouts']}, malformed {row['malformed']}, "
            f"{row['ticks_per_s_median']:.1f} ticks/s median, {wall:.0f} s"
            + (f"; first differences {row['differences']}" if row["differences"] else ""),
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"checkpoint": checkpoint, "max_steps": args.max_steps, "groups": summary}, f, indent=1)
    ok = all(r.get("equal") == r.get("total") and "error" not in r for r in summary)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
