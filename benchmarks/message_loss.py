"""How a checkpoint solves instances when neighbours' messages are lost.

    .venv/bin/python benchmarks/message_loss.py --checkpoint models/dhc_default.pt \
        --instances ../shared/data/dhc_testsets/40x40_16agents_0.3density.npz --limit 100 --drop 0 0.1 0.3 1

Each agent runs the spec's two communication rounds with the neighbours the spec's rule gives it,
but in each round each neighbour's message is lost with probability `--drop`, independently per
(receiver, sender, round, tick). A lost message is left out of that round, which is what a ROS
agent node does with a message that misses its `msg_timeout` (`dhc_ros.agent.core`); with every
message lost, each agent decides from its own message alone. Drop 0 is the baseline: it is checked
to give `dhc_ros.runtime.centralized.run_episode`'s results exactly. Why: the ROS stack is meant to keep going
when messages drop, and how much a lost message costs is a property of the trained network that
no test can state.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from rollout_args import checkpoint_parser  # beside this script

from dhc_ros.policy.inference import DHCPolicy, greedy
from dhc_ros.runtime.centralized import EpisodeResult, run_episode, run_world
from sim_world.instances import Instance, load_npz
from sim_world.sensing import neighbour_mask
from sim_world.world import World


@torch.inference_mode()
def lossy_episode(
    policy: DHCPolicy, instance: Instance, drop: float, rng: np.random.Generator
) -> tuple[EpisodeResult, int]:
    """Greedy episode with lost messages; returns its result and the messages delivered."""
    net, cfg = policy.net, policy.config
    hidden = torch.from_numpy(policy.initial_hidden(instance.num_agents))
    eye = np.eye(instance.num_agents, dtype=bool)
    delivered = 0

    def choose(world: World) -> np.ndarray:
        nonlocal hidden, delivered
        nbr = neighbour_mask(world.positions, cfg.max_neighbours, cfg.fov_radius)
        e = net.encode(torch.from_numpy(world.observe(cfg.fov_radius).astype(np.float32)), hidden)

        def keep() -> torch.Tensor:
            nonlocal delivered
            kept = rng.random(nbr.shape) >= drop
            delivered += int((nbr & kept).sum())
            return torch.from_numpy(kept)

        e = net.communicate(e, torch.from_numpy(nbr | eye), keep)
        hidden = e
        return greedy(net.q_values(e).numpy())

    result = run_world(World(instance, 256), choose)
    return result, delivered


def main() -> None:
    parser = checkpoint_parser(__doc__, limit=100)
    parser.add_argument(
        "--drop", type=float, nargs="+", default=[0.0, 0.1, 0.3, 1.0], help="message loss probabilities"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the losses")
    args = parser.parse_args()
    if any(not 0.0 <= p <= 1.0 for p in args.drop):
        parser.error(f"--drop: probabilities must be in [0, 1], got {args.drop}")
    torch.set_num_threads(1)
    policy = DHCPolicy.from_checkpoint(args.checkpoint)
    insts = load_npz(args.instances, limit=args.limit)
    print(f"{args.checkpoint} on {len(insts)} instances of {args.instances}\n")
    print("| message loss | success | average step | messages delivered per agent-tick | s |")
    print("|---:|---:|---:|---:|---:|")
    for p in args.drop:
        rng = np.random.default_rng(args.seed)
        t0 = time.perf_counter()
        solved = steps = delivered = agent_ticks = 0
        for k, inst in enumerate(insts):
            result, sent = lossy_episode(policy, inst, p, rng)
            if p == 0 and k == 0:
                ref = run_episode(policy, inst)
                if not np.array_equal(ref.actions, result.actions):
                    raise SystemExit(f"{inst.name}: drop 0 differs from run_episode; the benchmark is wrong")
            solved += result.success
            steps += result.steps
            delivered += sent
            agent_ticks += result.steps * inst.num_agents
        n = len(insts)
        rate = delivered / max(agent_ticks, 1)
        print(f"| {p:.2f} | {solved / n:.3f} | {steps / n:.2f} | {rate:.2f} | {time.perf_counter() - t0:.0f} |")


if __name__ == "__main__":
    main()
