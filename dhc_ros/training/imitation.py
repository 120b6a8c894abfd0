"""Imitation pre-training of the DHC network from planner demonstrations (BC + DAgger).

An update is one optimizer step (one chunk of one batch).

The network runs through whole episodes tick by tick, all agents of an episode together,
with its GRU hidden state and the spec's communication (neighbours plus the diagonal) as
at test time. Several episodes form one batch as a single group whose attention mask is
block-diagonal, so agents of different episodes never talk. Gradients flow back through
`chunk` ticks (truncated BPTT); the hidden state carries on, detached, across chunks.

Loss: cross-entropy with the Q-values as logits, so argmax Q is the imitated action, plus
a small Huber term pulling Q of the demonstrated action towards its discounted return under
the spec's rewards (cross-entropy alone leaves the value's offset free), so Q stays on the
scale DQN fine-tuning expects.

Data: a buffer of recent demonstrations, refreshed continually. New episodes are the
planner's plans (behaviour cloning) and, once `dagger_start` updates have passed, a growing
share of DAgger episodes: the current policy drives, the planner labels every visited state.

Usage (`dhc-imitate` is `python -m dhc_ros.training.imitation`):
    dhc-imitate --run-dir runs/imitation_x [--config config/imitation_cpu.yaml] [--flags]
    dhc-imitate --resume runs/imitation_x [--max-hours H]
A run folder holds config.json, metrics.csv, latest.pt (resumable: optimizer, counters,
random states), best.pt (best evaluation so far) and log.txt when started detached.
"""

from __future__ import annotations

import argparse
import collections
import csv
import dataclasses
import json
import os
import random
import shutil
import signal
import sys
import threading
import time

import numpy as np
import torch
from torch.nn import functional as F

from dhc_msgs_py.params import argparse_help
from dhc_ros.policy.checkpoint import CheckpointError, load_checkpoint, read_checkpoint_file, save_checkpoint
from dhc_ros.policy.inference import DHCPolicy
from dhc_ros.policy.network import DHCNet, NetConfig
from dhc_ros.runtime.centralized import run_episode
from dhc_ros.training.config_files import ConfigError, check_scalar, read_config_file
from dhc_ros.training.demos import (
    NO_LABEL,
    RETURN_WINDOW,
    Demo,
    InstanceSampler,
    dagger_demo,
    expert_demo,
    local_expert_demo,
)
from dhc_ros.training.device import pick_device, warn_if_bf16_emulated
from dhc_ros.training.lossy_rescue import lossy_rescue
from dhc_ros.training.planner import PRIORITIES, PlannerConfig
from dhc_ros.training.rescue import rescue_search, with_rescues
from sim_world.instances import Instance, load_npz, random_instance
from sim_world.world import STEP_LIMIT


def _f(default, help_text):
    return dataclasses.field(default=default, metadata={"help": help_text})


@dataclasses.dataclass
class ImitationConfig:
    """Everything a run needs; stored as config.json in the run folder."""

    run_dir: str = _f("runs/imitation_default", "run folder (config, metrics, checkpoints)")
    seed: int = _f(0, "random seed")
    # architecture
    cnn_channels: int = _f(64, "conv encoder channels (paper: 128)")
    hidden_dim: int = _f(256, "GRU hidden size = message size (paper: 256)")
    head_dim: int = _f(64, "attention head size (paper: 64)")
    res_blocks: int = _f(3, "residual blocks (paper: 3)")
    # optimisation
    lr: float = _f(1e-3, "Adam learning rate")
    lr_final: float = _f(1e-4, "learning rate reached at lr_decay_updates (cosine)")
    lr_decay_updates: int = _f(20000, "updates over which the learning rate decays")
    grad_clip: float = _f(40.0, "gradient norm clip")
    td_weight: float = _f(0.1, "weight of the Huber term on Q(s, a_demo) vs the demo's return")
    push_again_weight: float = _f(
        0.0,
        "weight of an unlikelihood term, -log(1 - p(a)) with p the softmax of Q, on the move an agent was blocked "
        "with at the tick before (it pushed into another agent and stayed) where the label is another action: "
        "it asks only that the agent not push the same way again, which any other move satisfies; needs "
        "dagger_epsilon 0. 0: off",
    )
    blocked_memory_weight: float = _f(
        0.0,
        "weight of an auxiliary loss, kept in the trainer and out of the shipped weights: a linear head reads "
        "each agent's message before the communication rounds and names the move it was blocked with at the "
        "tick before (it pushed into another agent and stayed), or 'not blocked'; blocked and unblocked "
        "agent-ticks weigh half each. The view is egocentric, so a blocked agent sees the window of the tick "
        "before: only its recurrent state can hold that its move was refused, and this asks it to. Needs "
        "dagger_epsilon 0. 0: off",
    )
    blocked_memory_lr: float = _f(
        1e-3,
        "Adam learning rate of the blocked-memory head, constant: it starts fresh beside a trained network "
        "whose learning rate is low, and its gradient into the network means little until it reads well",
    )
    comm_dropout: float = _f(
        0.0,
        "in training only, each neighbour's message is left out of each communication round with this "
        "probability, as a ROS agent node leaves out one that misses its timeout (the rollouts and the shipped "
        "network communicate in full). 0: off",
    )
    blocked_weight: float = _f(
        1.0,
        "cross-entropy weight of an agent-tick right after the agent pushed into another agent and stayed "
        "(the deadlock states, a few percent of DAgger ticks); 1: weighted like every other tick",
    )
    returned_weight: float = _f(
        1.0,
        "cross-entropy weight of an agent-tick where the agent, off its goal, just moved back onto a cell "
        f"it stood on in the {RETURN_WINDOW} ticks before (an oscillation, where the policy tends to swing again "
        "whatever the label); 1: weighted like every other tick. A tick that is both takes the larger weight",
    )
    wait_weight: float = _f(
        1.0,
        "cross-entropy weight of an agent-tick labelled stay while the agent is off its goal (about 1% of "
        "DAgger labels, and the policy almost never takes them; weighted 2 or 8 it learned to stand still where "
        "waiting never ends: models/dhc_default_experiments.md); 1: weighted like every other tick. Combined with the "
        "weights above, a tick takes the largest",
    )
    step_aside_weight: float = _f(
        1.0,
        "cross-entropy weight of an agent-tick labelled a move while the agent is on its goal (a parked agent "
        "making way, which the policy often refuses); 1: weighted like every other tick",
    )
    detour_weight: float = _f(
        1.0,
        "cross-entropy weight of an agent-tick labelled a move that does not shorten the agent's way to its "
        "goal, while it is off the goal: giving way (the policy's commonest miss at encounters, and a miss "
        "there can cost a deadlock where a needless detour costs two steps); 1: weighted like every other tick",
    )
    differed_weight: float = _f(
        1.0,
        "cross-entropy weight of a DAgger agent-tick where the policy's greedy action was not the label "
        "(about 6% of them); 1: weighted like every other tick",
    )
    rescue_share: float = _f(
        0.0,
        "share of the failed DAgger rollouts searched for rescues (dhc_ros.training.rescue): at up to "
        "rescue_candidates ticks where an agent that ends off its goal was stuck, each other action is played "
        "out with the greedy policy, and one that solves the episode becomes that agent-tick's label; needs "
        "dagger_epsilon 0. Each search plays up to 4 x rescue_candidates episodes",
    )
    rescue_candidates: int = _f(8, "stuck agent-ticks tried per searched rollout")
    rescued_weight: float = _f(
        1.0, "cross-entropy weight of an agent-tick labelled by a rescue; 1: weighted like every other tick"
    )
    lossy_rescue_share: float = _f(
        0.0,
        "share of the failed DAgger rollouts played again with messages lost at random (dhc_ros.training."
        "lossy_rescue): the first of lossy_rescue_tries such episodes that solves the instance becomes a "
        "demonstration labelled with its own moves, beside the DAgger one; needs dagger_epsilon 0",
    )
    lossy_rescue_tries: int = _f(4, "lossy episodes played per searched rollout")
    lossy_rescue_drop: float = _f(
        0.1, "probability that each neighbour's message is lost, per receiver, sender, round and tick"
    )
    lossy_weight: float = _f(
        1.0,
        "cross-entropy weight of every agent-tick of a lossy rescue (where the full-message policy would have "
        "acted otherwise it is a differed tick too, and the larger weight counts); 1: weighted like every other tick",
    )
    dagger_keep_free_moves: int = _f(
        0,
        "1: a DAgger tick whose moves left the plan keeps those moves as its labels when the plan from where "
        "they led costs no more (sum of costs) than the plan they left, so the planner corrects only the moves "
        "that cost something, not its own arbitrary choices; 0: every tick labelled by the plan",
    )
    dagger_repair_plans: int = _f(
        0,
        "1: when the agents of a DAgger rollout left the plan, keep the plan's rest for every agent still where "
        "it put them and plan only the others around it (planner.plan_repair; a full replan when that finds no "
        "way), so an agent that took its label is not told to step back because of what others did; 0: replan all",
    )
    local_radius: int = _f(
        0,
        "0: labels from the centralized planner; r > 0: from the decentralised expert (training.local_expert), "
        "each agent's next move of a plan among the agents within Chebyshev distance r of it (4: its field of "
        "view), kept while they follow it, for the DAgger rollouts and, as its own rollouts, for the "
        "demonstrations; of the centralized "
        "plan's options only the head-on rule applies (dagger_resolve_blocks 0, 2 or 3, dagger_rule_memory); "
        "dagger_keep_free_moves, dagger_repair_plans and rescue_share must then be 0",
    )
    tolerated_weight: float = _f(
        1.0, "cross-entropy weight of an agent-tick labelled with the rollout's own move (dagger_keep_free_moves)"
    )
    failed_weight: float = _f(
        1.0,
        "cross-entropy weight of every agent-tick of a DAgger rollout the policy did not solve (its "
        "deadlocks and swings, and the moves around them that led there); 1: weighted like every other tick",
    )
    ema_decay: float = _f(
        0.0,
        "keep an exponential moving average of the weights: each update moves it (1 - decay) of the way "
        "to the trained weights (0.98 averages about the last 50 updates); snapshots, evaluations and "
        "best.pt hold the average, the optimizer and DAgger rollouts use the trained weights; 0: off",
    )
    batch_agents: int = _f(32, "agents per batch (episodes are added until this many)")
    chunk: int = _f(16, "ticks per gradient step (truncated BPTT length)")
    step_per_batch: int = _f(
        0,
        "1: one optimizer step per batch, every labelled agent-tick weighted alike (gradients of its "
        "chunks accumulate); 0: one step per chunk, each chunk weighted alike",
    )
    # data
    buffer_samples: int = _f(150000, "agent-ticks of demonstrations kept for sampling (oldest dropped)")
    reuse: float = _f(2.0, "trained agent-ticks per generated agent-tick (new data keeps this ratio)")
    warmup_samples: int = _f(20000, "agent-ticks generated before the first update")
    sizes: str = _f("10,15,20,25,30,35,40", "map sizes of training instances (comma-separated)")
    size_weights: str = _f("1,1,1,1,1,1,6", "relative frequency of each size (the test sets are 40x40)")
    agents_start: int = _f(4, "most agents per training instance at the start")
    agents_end: int = _f(40, "most agents per training instance after the ramp")
    agents_min: int = _f(
        1,
        "fewest agents per training instance (a map with room for fewer gets as many as it has room for); "
        "above 1 it leaves out the easy instances, e.g. to work on the crowded ones where the policy fails",
    )
    agents_ramp_updates: int = _f(3000, "updates over which the most agents grows")
    dagger_start: int = _f(1500, "updates before DAgger episodes start")
    dagger_ramp_updates: int = _f(2000, "updates over which the DAgger share grows to dagger_frac")
    dagger_frac: float = _f(0.5, "final share of new episodes that are DAgger rollouts")
    dagger_epsilon: float = _f(0.02, "per-agent random-action probability in DAgger rollouts")
    dagger_max_steps: int = _f(200, "tick limit of DAgger rollouts")
    dagger_stall_ticks: int = _f(12, "end a DAgger rollout after this many ticks without any agent moving")
    dagger_cycle_ticks: int = _f(
        0,
        "end a DAgger rollout once the joint positions of all agents have repeated with one period of at most "
        "this many ticks over the last this many ticks (a swing, not only a stall); 0: never",
    )
    dagger_resolve_blocks: int = _f(
        0,
        "labels after a tick where agents pushed into each other: 0 the planner's default order (longest "
        "distance first), 1 the cheapest plan over the orders letting either agent of each pair go first, "
        "2 in each head-on pair the agent that pushed down or right goes first (observable by both), "
        "3 as 2 but once per encounter: a pair still in the rule memory keeps its order at a later block",
    )
    dagger_rule_memory: int = _f(
        0,
        "with dagger_resolve_blocks 2 or 3: for this many ticks after a head-on block, relabelling plans keep "
        "its order (the agent that gave way keeps giving way after it stepped aside); 0: only while blocked",
    )
    planner_restarts: int = _f(10, "priority orders the planner tries")
    planner_expansions: int = _f(20000, "A* expansions per agent before the planner gives up on an order")
    planner_fewest_moves: int = _f(
        0,
        "1: among equally early paths the planner takes one with the fewest moves, so its demonstrations wait "
        "where plain A* steps towards the goal and back (a swing); 0: plain A*",
    )
    planner_priority: str = _f(
        "distance",
        "the planner's first priority order (centralized and local expert alike): 'distance', longest distance "
        "to the goal first; 'cell', agents off their goals by cell (upper rows, then left columns, first) and "
        "agents on their goals last, an order that two agents meeting can both tell from what they see",
    )
    device: str = _f("cpu", "where the optimizer runs: cpu, cuda, or auto (cuda when torch sees one)")
    bf16_autocast: int = _f(
        0,
        "1: the optimizer's forward and backward run under bfloat16 autocast (weights, Adam and losses stay "
        "float32); 1.8x the trained agent-ticks/s on a 2-core CPU with AMX, 1/15 on an AMD EPYC without bfloat16 "
        "units (README; the trainer warns on such a CPU). Rollouts and shipped weights are unchanged",
    )
    augment_transpose: int = _f(
        0,
        "1: each episode drawn for a batch is trained on as recorded or, with probability 1/2, on the "
        "transposed instance (rows and columns swapped, moves mapped: Demo.transposed), doubling what the "
        "buffer shows at no planning cost. Rotations are not offered: they would reverse the head-on rule",
    )
    workers: int = _f(
        0,
        "Ray actors that make demonstrations beside the optimizer (0: the training process makes them "
        "between its steps)",
    )
    worker_ticks: int = _f(3000, "agent-ticks a worker makes per call; it gets the current weights with each call")
    address: str = _f("", "Ray cluster to join (empty: start a local Ray on loopback)")
    # bookkeeping
    max_updates: int = _f(10**9, "stop after this many updates in total")
    max_hours: float = _f(1e9, "stop after this many hours of this process")
    log_seconds: float = _f(60.0, "seconds between metric rows")
    checkpoint_seconds: float = _f(300.0, "seconds between resumable checkpoints")
    snapshot_seconds: float = _f(
        0.0,
        "seconds between weights-only snapshots snapshots/u<update>.pt, inputs for dhc-average-checkpoints (0: none)",
    )
    eval_seconds: float = _f(900.0, "seconds between evaluations (0: never)")
    eval_sets: str = _f("4,8,16", "agent counts of the 40x40 density-0.3 sets to evaluate on")
    eval_instances: int = _f(20, "instances per set in evaluations")
    eval_dir: str = _f(
        "",
        "empty: validation instances drawn by the test sets' recipe (seed eval_seed), so choosing the best "
        "checkpoint never looks at the test sets; else a folder of such .npz sets (e.g. the shared test sets)",
    )
    eval_seed: int = _f(20261215, "seed of the generated validation instances")
    init_from: str = _f(
        "",
        "when the run folder has no latest.pt: start from these weights (e.g. models/dhc_default.pt), "
        "counters from its metadata, fresh optimizer",
    )
    export_best: str = _f("", "copy the best checkpoint here as well (e.g. models/dhc_default.pt)")

    def __post_init__(self):
        if self.dagger_resolve_blocks not in (0, 1, 2, 3):
            raise ConfigError(f"dagger_resolve_blocks must be 0, 1, 2 or 3, got {self.dagger_resolve_blocks!r}")
        if self.agents_min < 1:
            raise ConfigError(f"agents_min must be 1 or more, got {self.agents_min!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ConfigError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if self.dagger_rule_memory < 0:
            raise ConfigError(f"dagger_rule_memory must be 0 or more ticks, got {self.dagger_rule_memory!r}")
        if not 0.0 <= self.rescue_share <= 1.0:
            raise ConfigError(f"rescue_share must be in [0, 1], got {self.rescue_share!r}")
        if self.rescue_share > 0 and self.dagger_epsilon > 0:
            # the search replays the rollout greedily: random actions would make it another episode
            raise ConfigError(f"rescue_share > 0 needs dagger_epsilon 0, got {self.dagger_epsilon!r}")
        if not 0.0 <= self.lossy_rescue_share <= 1.0:
            raise ConfigError(f"lossy_rescue_share must be in [0, 1], got {self.lossy_rescue_share!r}")
        if self.lossy_rescue_share > 0 and self.dagger_epsilon > 0:
            # with random actions a failed rollout need not be a failure of the greedy policy, the one to rescue
            raise ConfigError(f"lossy_rescue_share > 0 needs dagger_epsilon 0, got {self.dagger_epsilon!r}")
        if self.lossy_rescue_tries < 1:
            raise ConfigError(f"lossy_rescue_tries must be 1 or more, got {self.lossy_rescue_tries!r}")
        if not 0.0 < self.lossy_rescue_drop < 1.0:
            raise ConfigError(f"lossy_rescue_drop must be in (0, 1), got {self.lossy_rescue_drop!r}")
        if self.dagger_keep_free_moves not in (0, 1):
            raise ConfigError(f"dagger_keep_free_moves must be 0 or 1, got {self.dagger_keep_free_moves!r}")
        if self.dagger_repair_plans not in (0, 1):
            raise ConfigError(f"dagger_repair_plans must be 0 or 1, got {self.dagger_repair_plans!r}")
        if self.bf16_autocast not in (0, 1):
            raise ConfigError(f"bf16_autocast must be 0 or 1, got {self.bf16_autocast!r}")
        if self.augment_transpose not in (0, 1):
            raise ConfigError(f"augment_transpose must be 0 or 1, got {self.augment_transpose!r}")
        if self.local_radius < 0:
            raise ConfigError(f"local_radius must be 0 or more, got {self.local_radius!r}")
        if self.local_radius:
            central = ("dagger_keep_free_moves", "dagger_repair_plans", "rescue_share")
            set_ = [k for k in central if getattr(self, k)]
            if self.dagger_resolve_blocks == 1:
                set_.insert(0, "dagger_resolve_blocks 1 (plan_resolving)")
            if set_:
                raise ConfigError(
                    f"local_radius {self.local_radius} labels with the decentralised expert, which has no "
                    f"{', '.join(set_)}: set them to 0"
                )
        if self.planner_priority not in PRIORITIES:
            raise ConfigError(f"planner_priority must be one of {', '.join(PRIORITIES)}, got {self.planner_priority!r}")
        if self.push_again_weight < 0:
            raise ConfigError(f"push_again_weight must be 0 or more, got {self.push_again_weight!r}")
        if self.push_again_weight > 0 and self.dagger_epsilon > 0:
            # with random actions in the rollouts, `chosen` is not always the move that was blocked
            raise ConfigError(f"push_again_weight > 0 needs dagger_epsilon 0, got {self.dagger_epsilon!r}")
        if self.blocked_memory_weight < 0:
            raise ConfigError(f"blocked_memory_weight must be 0 or more, got {self.blocked_memory_weight!r}")
        if self.blocked_memory_lr <= 0:
            raise ConfigError(f"blocked_memory_lr must be above 0, got {self.blocked_memory_lr!r}")
        if self.blocked_memory_weight > 0 and self.dagger_epsilon > 0:
            # its target is the move taken at the tick before, which `chosen` is only without random actions
            raise ConfigError(f"blocked_memory_weight > 0 needs dagger_epsilon 0, got {self.dagger_epsilon!r}")
        if not 0.0 <= self.comm_dropout < 1.0:
            raise ConfigError(f"comm_dropout must be in [0, 1), got {self.comm_dropout!r}")
        if self.rescue_candidates < 1:
            raise ConfigError(f"rescue_candidates must be 1 or more, got {self.rescue_candidates!r}")

    def net_config(self) -> NetConfig:
        return NetConfig(
            cnn_channels=self.cnn_channels,
            hidden_dim=self.hidden_dim,
            head_dim=self.head_dim,
            res_blocks=self.res_blocks,
        )

    def planner_config(self) -> PlannerConfig:
        return PlannerConfig(
            STEP_LIMIT,
            self.planner_restarts,
            self.planner_expansions,
            bool(self.planner_fewest_moves),
            self.planner_priority,
        )

    def instance_sampler(self) -> InstanceSampler:
        return InstanceSampler(
            sizes=tuple(int(v) for v in self.sizes.split(",")),
            size_weights=tuple(float(v) for v in self.size_weights.split(",")),
            min_agents=self.agents_min,
        )


METRIC_FIELDS = [
    "update",
    "samples",
    "episodes",
    "wall_s",
    "loss",
    "ce",
    "td",
    "accuracy",
    "blocked_accuracy",
    "returned_accuracy",
    "wait_accuracy",
    "step_aside_accuracy",
    "detour_accuracy",
    "differed_accuracy",
    "rescued_accuracy",
    "tolerated_accuracy",
    "failed_accuracy",
    "lossy_accuracy",
    "pushed_again",
    "memory_recall",
    "memory_specificity",
    "lr",
    "max_agents",
    "dagger_share",
    "dagger_success",
    "rescue_found",
    "lossy_found",
    "eval_success",
    "eval_avg_steps",
    "eval_detail",
]


# agent-ticks with their own weight (`<name>_weight`) and accuracy column: right after a block, back
# on a recent cell, told to wait off the goal, told to leave the goal, told to give way off it, where
# the rollout's policy chose otherwise, labelled by a rescue, labelled with the rollout's own move, in
# a failed rollout, in a lossy rescue
MARKED_TICKS = {
    "blocked": Demo.blocked_mask,
    "returned": Demo.returned_mask,
    "wait": Demo.wait_mask,
    "step_aside": Demo.step_aside_mask,
    "detour": Demo.detour_mask,
    "differed": Demo.differed_mask,
    "rescued": Demo.rescued_mask,
    "tolerated": Demo.tolerated_mask,
    "failed": Demo.failed_mask,
    "lossy": Demo.lossy_mask,
}

# --------------------------------------------------------------------------- batches


def block_mask(masks: list[np.ndarray]) -> np.ndarray:
    """Block-diagonal `(N, N)` of per-episode `(n_e, n_e)` masks."""
    total = sum(m.shape[0] for m in masks)
    out = np.zeros((total, total), dtype=bool)
    o = 0
    for m in masks:
        k = m.shape[0]
        out[o : o + k, o : o + k] = m
        o += k
    return out


def marked_ticks(demo: Demo) -> dict[str, np.ndarray]:
    """`MARKED_TICKS` name -> `(T, n)` bool of `demo`."""
    return {k: mask(demo) for k, mask in MARKED_TICKS.items()}


def tick_weights(demo: Demo, config: ImitationConfig, marks: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """`(T, n)` cross-entropy weight of each agent-tick of `demo`: a marked tick its mark's weight,
    the largest where it has several. `marks`: `marked_ticks(demo)` when the caller has it."""
    w = np.ones(demo.labels.shape, dtype=np.float32)
    any_mark = np.zeros(demo.labels.shape, dtype=bool)
    for k, mask in (marks or marked_ticks(demo)).items():
        weight = getattr(config, f"{k}_weight")
        w[mask] = np.where(any_mark[mask], np.maximum(w[mask], weight), weight)
        any_mark |= mask
    return w


class BlockedMemoryHead(torch.nn.Module):
    """The trainer's auxiliary head of `blocked_memory_weight`: a message before the rounds -> logits
    of 'not blocked' (0) and of the move (1-4) the agent was blocked with at the tick before. It
    never enters a checkpoint's network, so the shipped state_dict keeps the spec's layout."""

    def __init__(self, hidden_dim: int):
        super().__init__()
        self.linear = torch.nn.Linear(hidden_dim, 5)

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        return self.linear(e)


def _forward_tick(
    net: DHCNet,
    x: torch.Tensor,
    h: torch.Tensor,
    comm: torch.Tensor,
    config: ImitationConfig,
    memory: tuple[BlockedMemoryHead, torch.optim.Optimizer] | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """One tick of the batch: `(q, next hidden, the memory head's logits or None)`, all float32 even
    under bf16 autocast, so the hidden state carried through the chunk and the losses keep full precision."""
    logits = None
    if config.comm_dropout > 0 or memory is not None:
        h = net.encode(x, h)
        if memory is not None:
            logits = memory[0](h).float()

        def keep() -> torch.Tensor:
            return torch.rand(comm.shape, device=comm.device) >= config.comm_dropout

        h = net.communicate(h, comm, keep if config.comm_dropout > 0 else None)
        q = net.q_values(h)
    else:
        q, h = net(x, h, comm)
    return q.float(), h.float(), logits


def train_batch(
    net: DHCNet,
    opt: torch.optim.Optimizer,
    demos: list[Demo],
    config: ImitationConfig,
    memory: tuple[BlockedMemoryHead, torch.optim.Optimizer] | None = None,
) -> dict[str, float]:
    """Run `demos` together through time, one optimizer step per chunk (or per batch with
    `config.step_per_batch`). `memory`: the blocked-memory head and its optimizer, trained beside
    the network when `config.blocked_memory_weight` > 0. Returns mean metrics."""
    per_batch = bool(config.step_per_batch)
    device = next(net.parameters()).device
    marks = [marked_ticks(d) for d in demos]
    weights = [tick_weights(d, config, m) for d, m in zip(demos, marks, strict=True)]
    pushes = [d.pushed_again() for d in demos]
    moved = [d.blocked_move() for d in demos]
    labelled = sum(float(w[d.labels != NO_LABEL].sum()) for d, w in zip(demos, weights, strict=True))
    td_labelled = sum(int(((d.labels != NO_LABEL) & np.isfinite(d.returns)).sum()) for d in demos)
    # each half of the memory loss is a mean over its own agent-ticks: blocked ones are a few percent
    memory_ticks = {
        "pos": max(sum(int((m > 0).sum()) for m in moved), 1),
        "neg": max(sum(int((m == 0).sum()) for m in moved), 1),
    }
    if memory is not None and config.blocked_memory_weight <= 0:
        memory = None
    if per_batch:
        opt.zero_grad(set_to_none=True)
        if memory is not None:
            memory[1].zero_grad(set_to_none=True)
    sizes = [d.num_agents for d in demos]
    hidden = [torch.zeros(n, config.hidden_dim, device=device) for n in sizes]
    longest = max(d.length for d in demos)
    totals = collections.Counter()
    for start in range(0, longest, config.chunk):
        active = [i for i, d in enumerate(demos) if d.length > start]
        h = torch.cat([hidden[i] for i in active])
        stop = min(start + config.chunk, longest)
        ce_sum = td_sum = push_sum = torch.zeros(())
        memory_sums = {"pos": torch.zeros(()), "neg": torch.zeros(())}
        memory_counts = {"pos": 0, "neg": 0}
        count = correct = td_count = weight_sum = 0
        for t in range(start, stop):
            obs, masks, labels, rets, wt, pushed, was_blocked = [], [], [], [], [], [], []
            marked = {k: [] for k in MARKED_TICKS}
            for i in active:
                d = demos[i]
                tt = min(t, d.length - 1)  # an episode that ended repeats its last tick, unlabelled
                obs.append(d.obs[tt])
                masks.append(d.comm[tt])
                labels.append(d.labels[tt] if t < d.length else np.full(d.num_agents, NO_LABEL))
                pushed.append(pushes[i][tt] if t < d.length else np.full(d.num_agents, NO_LABEL))
                was_blocked.append(moved[i][tt] if t < d.length else np.full(d.num_agents, NO_LABEL))
                rets.append(d.returns[tt] if t < d.length else np.full(d.num_agents, np.nan, np.float32))
                for k in MARKED_TICKS:
                    marked[k].append(marks[i][k][tt])
                wt.append(weights[i][tt])
            x = torch.from_numpy(np.concatenate(obs).astype(np.float32)).to(device)
            comm = torch.from_numpy(block_mask(masks)).to(device)
            precision = torch.autocast(device.type, dtype=torch.bfloat16, enabled=bool(config.bf16_autocast))
            with precision:
                q, h, memory_logits = _forward_tick(net, x, h, comm, config, memory)
            if memory_logits is not None:
                target = torch.from_numpy(np.concatenate(was_blocked)).to(device)
                for half, rows in (("pos", target > 0), ("neg", target == 0)):
                    if rows.any():
                        memory_sums[half] = memory_sums[half] + F.cross_entropy(
                            memory_logits[rows], target[rows], reduction="sum"
                        )
                        memory_counts[half] += int(rows.sum())
                        totals[f"memory_{half}_correct"] += int((memory_logits[rows].argmax(-1) == target[rows]).sum())
                        totals[f"memory_{half}_count"] += int(rows.sum())
            lab = torch.from_numpy(np.concatenate(labels)).to(device)
            ret = torch.from_numpy(np.concatenate(rets)).to(device)
            valid = lab != NO_LABEL
            if valid.any():
                qv, lv = q[valid], lab[valid]
                vv = valid.cpu().numpy()
                wv = torch.from_numpy(np.concatenate(wt)[vv]).to(device)
                ce_sum = ce_sum + (F.cross_entropy(qv, lv, reduction="none") * wv).sum()
                weight_sum += float(wv.sum())
                hit = (qv.argmax(-1) == lv).cpu().numpy()
                correct += int(hit.sum())
                count += int(valid.sum())
                for k in MARKED_TICKS:
                    m = np.concatenate(marked[k])[vv]
                    totals[f"{k}_correct"] += int(hit[m].sum())
                    totals[f"{k}_count"] += int(m.sum())
                again = np.concatenate(pushed)
                if (again != NO_LABEL).any():
                    rows = torch.from_numpy(np.flatnonzero(again != NO_LABEL)).to(device)
                    a = torch.from_numpy(again[again != NO_LABEL]).to(device)
                    totals["push_count"] += len(a)
                    totals["push_again"] += int((q[rows].argmax(-1) == a).sum())
                    if config.push_again_weight > 0:
                        # clamped: a confident push rounds p to 1 in float32, and -log(0) is inf
                        p_a = F.softmax(q[rows], -1).gather(1, a[:, None])[:, 0].clamp(max=1 - 1e-6)
                        push_sum = push_sum - torch.log1p(-p_a).sum()
                has_ret = torch.isfinite(ret[valid])
                if has_ret.any():
                    q_demo = qv.gather(1, lv[:, None])[:, 0][has_ret]
                    td_sum = td_sum + F.smooth_l1_loss(q_demo, ret[valid][has_ret], reduction="sum")
                    td_count += int(has_ret.sum())
        if count:
            ce = ce_sum / max(weight_sum, 1e-12)  # weight 0 on every tick of a chunk: 0, not NaN
            td = td_sum / max(td_count, 1)
            loss = ce + config.td_weight * td + config.push_again_weight * push_sum / max(weight_sum, 1e-12)
            if memory is not None:
                per = memory_ticks if per_batch else {k: max(v, 1) for k, v in memory_counts.items()}
                memory_loss = 0.5 * (memory_sums["pos"] / per["pos"] + memory_sums["neg"] / per["neg"])
            if per_batch:
                (
                    (ce_sum + config.push_again_weight * push_sum) / max(labelled, 1)
                    + config.td_weight * td_sum / max(td_labelled, 1)
                    + (config.blocked_memory_weight * memory_loss if memory is not None else 0.0)
                ).backward()
            else:
                opt.zero_grad(set_to_none=True)
                if memory is not None:
                    memory[1].zero_grad(set_to_none=True)
                    loss = loss + config.blocked_memory_weight * memory_loss
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
                opt.step()
                if memory is not None:
                    memory[1].step()
            totals["ce_sum"] += float(ce_sum.detach())
            totals["weight"] += weight_sum
            totals["td_sum"] += float(td_sum.detach())
            totals["td_count"] += td_count
            totals["correct"] += correct
            totals["count"] += count
            totals["steps"] += 1
        h = h.detach()
        o = 0
        for i in active:
            hidden[i] = h[o : o + sizes[i]]
            o += sizes[i]
    if per_batch and totals["count"]:
        torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
        opt.step()
        if memory is not None:
            memory[1].step()
        totals["steps"] = 1
    c = max(totals["count"], 1)
    # over the whole batch, as the per-batch step weighs them: ce the weighted mean, td
    # the mean over the ticks whose return is known
    ce_mean = totals["ce_sum"] / max(totals["weight"], 1e-12)
    td_mean = totals["td_sum"] / max(totals["td_count"], 1)
    return {
        "loss": ce_mean + config.td_weight * td_mean,
        "ce": ce_mean,
        "td": td_mean,
        "accuracy": totals["correct"] / c,
        "push_count": totals["push_count"],
        "push_again": totals["push_again"],
        **{f"memory_{h}_{v}": totals[f"memory_{h}_{v}"] for h in ("pos", "neg") for v in ("correct", "count")},
        **{f"{k}_{v}": totals[f"{k}_{v}"] for k in MARKED_TICKS for v in ("correct", "count")},
        "samples": totals["count"],
        "steps": totals["steps"],
    }


# --------------------------------------------------------------------------- evaluation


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


def load_eval_sets(config: ImitationConfig) -> dict[int, list[Instance]]:
    sets = {}
    for part in config.eval_sets.split(","):
        if part.strip():
            n = int(part)
            if config.eval_dir:
                path = os.path.join(config.eval_dir, f"40x40_{n}agents_0.3density.npz")
                sets[n] = load_npz(path, limit=config.eval_instances)
            else:
                rng = np.random.default_rng([config.eval_seed, n])
                sets[n] = [
                    random_instance(rng, 40, n, 0.3, name=f"validation_{n}agents_{i}")
                    for i in range(config.eval_instances)
                ]
    return sets


def eval_key(config: ImitationConfig) -> str:
    """What the evaluations ran on: a best score only compares with scores on the same instances."""
    source = config.eval_dir or f"generated seed {config.eval_seed}"
    return f"{source}; sets {config.eval_sets}; {config.eval_instances} instances"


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


def cpu_copy(net: DHCNet) -> DHCNet:
    """`net` itself when it is on the CPU, else a CPU copy (rollouts and evaluation run on the CPU)."""
    if next(net.parameters()).device.type == "cpu":
        return net
    out = DHCNet(net.config)
    out.load_state_dict({k: v.cpu() for k, v in net.state_dict().items()})
    out.train(net.training)
    return out


def eval_score(figures: dict[int, tuple[float, float]]) -> float:
    """Higher is better: mean success, then fewer steps."""
    if not figures:
        return 0.0
    return float(np.mean([s for s, _ in figures.values()]) - 1e-4 * np.mean([a for _, a in figures.values()]))


# --------------------------------------------------------------------------- data


def make_demo(
    net: DHCNet, config: ImitationConfig, rng: np.random.Generator, max_agents: int, dagger_share: float
) -> tuple[Demo | None, bool | None, Demo | None]:
    """One new demonstration: a DAgger rollout with probability `dagger_share` (a failed one
    searched for rescues with probability `config.rescue_share`), else the planner's plan (with
    `config.local_radius`, the local expert's own rollout). Returns (demo or None when it holds no
    label, solved for DAgger rollouts else None, the lossy rescue of a failed DAgger rollout or None:
    one is searched for with probability `config.lossy_rescue_share`)."""
    inst = config.instance_sampler().sample(rng, max_agents)
    solved = None
    lossy = None
    if rng.random() < dagger_share:
        was_training = net.training
        net.eval()
        demo, solved, _ = dagger_demo(
            net,
            inst,
            rng,
            config.planner_config(),
            config.dagger_max_steps,
            config.dagger_epsilon,
            config.dagger_stall_ticks,
            config.dagger_resolve_blocks,
            config.dagger_rule_memory,
            bool(config.dagger_keep_free_moves),
            bool(config.dagger_repair_plans),
            config.local_radius,
            config.dagger_cycle_ticks,
        )
        if demo is not None and not solved and config.rescue_share > 0 and rng.random() < config.rescue_share:
            rescues = rescue_search(net, inst, candidates=config.rescue_candidates, before=demo.length)
            demo = with_rescues(demo, rescues)
        if demo is not None and not solved:
            demo = dataclasses.replace(demo, failed=True)
        if not solved and config.lossy_rescue_share > 0 and rng.random() < config.lossy_rescue_share:
            lossy = lossy_rescue(
                net, inst, rng, config.lossy_rescue_drop, config.lossy_rescue_tries, config.dagger_max_steps
            )
        net.train(was_training)
    elif config.local_radius:
        demo, _ = local_expert_demo(
            inst,
            rng,
            config.planner_config(),
            config.local_radius,
            config.dagger_max_steps,
            config.dagger_stall_ticks,
            config.dagger_resolve_blocks,
            config.dagger_rule_memory,
        )
    else:
        demo = expert_demo(inst, rng, config.planner_config())
    if demo is None or not (demo.labels != NO_LABEL).any():
        return None, solved, lossy
    return demo, solved, lossy


class DemoWorker:
    """Makes demonstrations in its own process (run as a Ray actor), so planning and DAgger
    rollouts use another core instead of stalling the optimizer between its steps."""

    def __init__(self, config: ImitationConfig, seed: list[int]):
        torch.set_num_threads(1)
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.net = DHCNet(config.net_config())
        self.net.eval()

    def generate(
        self, weights: dict | None, max_agents: int, dagger_share: float, agent_ticks: int
    ) -> list[tuple[Demo | None, bool | None, Demo | None]]:
        """Demonstrations worth at least `agent_ticks`, DAgger ones driven by `weights`: `make_demo`'s
        results, lossy rescues counted in."""
        if weights is not None:
            self.net.load_state_dict({k: torch.tensor(v) for k, v in weights.items()})  # Ray's arrays are read-only
        out, made = [], 0
        while made < agent_ticks:
            demo, solved, lossy = make_demo(self.net, self.config, self.rng, max_agents, dagger_share)
            if demo is not None or solved is not None or lossy is not None:
                out.append((demo, solved, lossy))
            made += sum(d.length * d.num_agents for d in (demo, lossy) if d is not None)
        return out


# --------------------------------------------------------------------------- the run


def window_share(window: collections.Counter, hits: str, count: str) -> float | str:
    """`window[hits] / window[count]` for a metric row, empty where nothing was counted."""
    return round(window[hits] / window[count], 4) if window[count] else ""


class Trainer:
    """State of one imitation run; `run()` trains until a budget ends."""

    def __init__(self, config: ImitationConfig, resume: bool = False):
        self.config = config
        os.makedirs(config.run_dir, exist_ok=True)
        self.latest_path = os.path.join(config.run_dir, "latest.pt")
        self.best_path = os.path.join(config.run_dir, "best.pt")
        self.metrics_path = os.path.join(config.run_dir, "metrics.csv")
        self.stop_requested: list[bool] = []  # non-empty once SIGTERM came: save and return
        self._metrics_header_checked = False
        self.counters = {"update": 0, "samples": 0, "episodes": 0, "wall_s": 0.0, "best_score": -1.0}
        self.best_figures: dict = {}
        self.np_rng = np.random.default_rng(config.seed)
        torch.manual_seed(config.seed)
        random.seed(config.seed)
        if config.device not in ("cpu", "cuda", "auto"):
            raise ValueError(f"device '{config.device}': expected cpu, cuda or auto")
        self.device = pick_device(config.device)
        warn_if_bf16_emulated(self.device, bool(config.bf16_autocast))
        self.net = DHCNet(config.net_config()).to(self.device)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=config.lr)
        self.ema: DHCNet | None = None
        self.memory: tuple[BlockedMemoryHead, torch.optim.Optimizer] | None = None
        if config.blocked_memory_weight > 0:
            head = BlockedMemoryHead(config.hidden_dim).to(self.device)
            self.memory = (head, torch.optim.Adam(head.parameters(), lr=config.blocked_memory_lr))
        if resume:
            self._restore()
        elif config.init_from:
            self._init_from(config.init_from)
        if config.ema_decay > 0 and self.ema is None:  # a new run, or one that turns the average on
            self.ema = self._copy_for_ema(self.net.state_dict())
        key = eval_key(config)
        if self.counters.get("eval_key") != key:
            if self.counters["best_score"] >= 0:
                print(f"evaluations now run on {key}: the best score starts over")
            self.counters.update(best_score=-1.0, eval_key=key)
            self.best_figures = {}
        with open(os.path.join(config.run_dir, "config.json"), "w") as f:
            json.dump(dataclasses.asdict(config), f, indent=2)
        self.buffer: collections.deque[Demo] = collections.deque()
        self.buffer_size = 0
        self.workers: list = []
        self.pending: dict = {}  # Ray future -> worker
        self.started_ray = False
        self.dagger_results: collections.deque[bool] = collections.deque(maxlen=50)
        self.rescue_results: collections.deque[bool] = collections.deque(maxlen=50)  # searched: found any
        self.lossy_results: collections.deque[bool] = collections.deque(maxlen=50)  # failed DAgger: rescued
        self.generated = 0  # agent-ticks generated by this process
        self.trained = 0  # agent-ticks trained by this process

    # ---- schedules

    def max_agents(self) -> int:
        c = self.config
        frac = min(1.0, self.counters["update"] / max(1, c.agents_ramp_updates))
        return round(c.agents_start + frac * (c.agents_end - c.agents_start))

    def dagger_share(self) -> float:
        c = self.config
        u = self.counters["update"] - c.dagger_start
        if u < 0 or c.dagger_frac <= 0:
            return 0.0
        return c.dagger_frac * min(1.0, u / max(1, c.dagger_ramp_updates))

    def lr(self) -> float:
        c = self.config
        frac = min(1.0, self.counters["update"] / max(1, c.lr_decay_updates))
        return float(c.lr_final + 0.5 * (c.lr - c.lr_final) * (1 + np.cos(np.pi * frac)))

    # ---- data

    def new_demo(self) -> None:
        """Make one demonstration here, or (with workers) wait for the next worker's batch."""
        if self.workers:
            self._collect(block=True)
            return
        net = cpu_copy(self.net) if self.dagger_share() > 0 else self.net
        self._add(*make_demo(net, self.config, self.np_rng, self.max_agents(), self.dagger_share()))

    def _add(self, demo: Demo | None, solved: bool | None, lossy: Demo | None = None) -> None:
        if solved is not None:
            self.dagger_results.append(solved)
        if solved is False:
            self.lossy_results.append(lossy is not None)
        if lossy is not None:
            self._add(lossy, None)
        if demo is not None and demo.rescued is not None:
            self.rescue_results.append(bool(demo.rescued.any()))
        if demo is not None:
            self.buffer.append(demo)
            size = demo.length * demo.num_agents
            self.buffer_size += size
            self.generated += size
            self.counters["episodes"] += 1
            while self.buffer_size > self.config.buffer_samples and len(self.buffer) > 1:
                old = self.buffer.popleft()
                self.buffer_size -= old.length * old.num_agents

    # ---- workers

    def start_workers(self) -> None:
        import ray

        from dhc_ros.training.ray_setup import start_ray

        self.started_ray = start_ray(self.config.address, self.config.workers)
        actor = ray.remote(num_cpus=1)(DemoWorker)
        base = [self.config.seed, self.counters["update"]]
        self.workers = [actor.remote(self.config, [*base, i + 1]) for i in range(self.config.workers)]
        for w in self.workers:
            self._submit(w)

    def _submit(self, worker) -> None:
        weights = None
        if self.dagger_share() > 0:
            weights = {k: v.detach().cpu().numpy().copy() for k, v in self.net.state_dict().items()}
        ref = worker.generate.remote(weights, self.max_agents(), self.dagger_share(), self.config.worker_ticks)
        self.pending[ref] = worker

    def _collect(self, block: bool) -> None:
        """Take every finished worker batch (waiting for one when `block`) and give the worker
        the current weights for its next."""
        import ray

        ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=0)
        # a worker's batch can take minutes: a stop request must not wait for it
        while block and not ready and not self.stop_requested:
            ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=1.0)
        for ref in ready:
            worker = self.pending.pop(ref)
            for made in ray.get(ref):
                self._add(*made)
            self._submit(worker)

    def stop_workers(self) -> None:
        import ray

        for w in self.workers:
            ray.kill(w)
        self.workers, self.pending = [], {}
        if self.started_ray:
            ray.shutdown()
            self.started_ray = False

    def sample_batch(self) -> list[Demo]:
        chosen, agents = [], 0
        while agents < self.config.batch_agents:
            d = self.buffer[int(self.np_rng.integers(len(self.buffer)))]
            if self.config.augment_transpose and self.np_rng.random() < 0.5:
                d = d.transposed()
            chosen.append(d)
            agents += d.num_agents
        return chosen

    # ---- weight averaging

    def _copy_for_ema(self, state: dict) -> DHCNet:
        ema = DHCNet(self.config.net_config()).to(self.device)
        ema.load_state_dict(state)
        ema.eval()
        ema.requires_grad_(False)
        return ema

    def update_ema(self, steps: int = 1) -> None:
        """ema <- decay^steps * ema + (1 - decay^steps) * weights: Polyak averaging of the trained
        weights, as if it had run after each of the batch's `steps` optimizer steps."""
        if self.ema is None or steps <= 0:
            return
        with torch.no_grad():
            for e, w in zip(self.ema.state_dict().values(), self.net.state_dict().values(), strict=True):
                if e.is_floating_point():
                    e.lerp_(w, 1.0 - self.config.ema_decay**steps)
                else:
                    e.copy_(w)

    def shipped_net(self) -> DHCNet:
        """The weights a snapshot, an evaluation or best.pt holds: the average when there is one."""
        return self.ema if self.ema is not None else self.net

    # ---- checkpoints

    def _metadata(self) -> dict:
        c = self.config
        expert = (
            f"a decentralised expert (prioritized space-time A* among the agents within {c.local_radius} cells)"
            if c.local_radius
            else "a prioritized space-time A* planner"
        ) + (f", priority order '{c.planner_priority}'" if c.planner_priority != "distance" else "")
        return {
            "method": f"imitation (behaviour cloning + DAgger) of {expert}",
            "trainer": "dhc_ros.training.imitation",
            "updates": self.counters["update"],
            "samples": self.counters["samples"],
            "episodes": self.counters["episodes"],
            "wall_hours": round(self.counters["wall_s"] / 3600, 3),
            "run_dir": c.run_dir,
            "eval": {str(k): list(v) for k, v in self.best_figures.items()},
            "eval_on": self.counters.get("eval_key", ""),
        }

    def _shipped_metadata(self) -> dict:
        """Metadata of the weights `shipped_net` holds (latest.pt's main weights are the trained ones)."""
        meta = self._metadata()
        if self.ema is not None:
            meta["weights"] = f"exponential moving average, decay {self.config.ema_decay}"
        return meta

    def save(self, path: str) -> None:
        save_checkpoint(
            path,
            self.net,
            self._metadata(),
            optimizer=self.opt.state_dict(),
            counters=dict(self.counters),
            best_figures={str(k): list(v) for k, v in self.best_figures.items()},
            np_rng=self.np_rng.bit_generator.state,
            torch_rng=torch.get_rng_state(),
            **(
                {"ema_state_dict": {k: v.detach().cpu() for k, v in self.ema.state_dict().items()}}
                if self.ema is not None
                else {}
            ),
            **(
                {
                    "memory_head": {k: v.detach().cpu() for k, v in self.memory[0].state_dict().items()},
                    "memory_optimizer": self.memory[1].state_dict(),
                }
                if self.memory is not None
                else {}
            ),
        )

    def snapshot(self) -> str:
        """Weights and metadata of this update under snapshots/, kept (latest.pt is overwritten)."""
        folder = os.path.join(self.config.run_dir, "snapshots")
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, f"u{self.counters['update']:07d}.pt")
        save_checkpoint(path, self.shipped_net(), self._shipped_metadata())
        return path

    def _restore(self) -> None:
        if not os.path.isfile(self.latest_path) and self.config.init_from:
            self._init_from(self.config.init_from)
            return
        raw = read_checkpoint_file(self.latest_path)
        ckpt = load_checkpoint(self.latest_path, expect=self.config.net_config())
        self.net.load_state_dict(ckpt.net.state_dict())
        self.net.train()
        self.opt.load_state_dict(raw["optimizer"])
        self.counters.update(raw["counters"])
        self.best_figures = {int(k): tuple(v) for k, v in raw.get("best_figures", {}).items()}
        self.np_rng.bit_generator.state = raw["np_rng"]
        torch.set_rng_state(raw["torch_rng"])
        if self.config.ema_decay > 0 and isinstance(raw.get("ema_state_dict"), dict):
            try:
                self.ema = self._copy_for_ema(raw["ema_state_dict"])
            except RuntimeError as exc:
                raise CheckpointError(f"{self.latest_path}: key 'ema_state_dict': {exc}") from None
        if self.memory is not None and isinstance(raw.get("memory_head"), dict):
            # a run that turns the head on later starts it fresh
            try:
                self.memory[0].load_state_dict(raw["memory_head"])
                self.memory[1].load_state_dict(raw["memory_optimizer"])
            except (RuntimeError, KeyError, ValueError) as exc:
                raise CheckpointError(f"{self.latest_path}: key 'memory_head': {exc}") from None

    def _init_from(self, path: str) -> None:
        """Weights of a shipped checkpoint (which carries no optimizer state); counters from its metadata."""
        ckpt = load_checkpoint(path, expect=self.config.net_config())
        self.net.load_state_dict(ckpt.net.state_dict())
        self.net.train()
        meta = ckpt.metadata
        self.counters.update(
            update=int(meta.get("updates", 0)),
            samples=int(meta.get("samples", 0)),
            episodes=int(meta.get("episodes", 0)),
            wall_s=float(meta.get("wall_hours", 0.0)) * 3600,
        )
        self.best_figures = {int(k): tuple(v) for k, v in (meta.get("eval") or {}).items()}
        self.counters["best_score"] = eval_score(self.best_figures) if self.best_figures else -1.0
        self.np_rng = np.random.default_rng([self.config.seed, self.counters["update"]])
        print(f"no {self.latest_path}: starting from the weights of {path} at update {self.counters['update']}")

    # ---- metrics

    def write_row(self, row: dict) -> None:
        new = not os.path.exists(self.metrics_path)
        if not new and not self._metrics_header_checked:
            self._upgrade_metrics_header()
        self._metrics_header_checked = True
        with open(self.metrics_path, "a", newline="") as f:
            w = csv.DictWriter(f, METRIC_FIELDS)
            if new:
                w.writeheader()
            w.writerow({k: row.get(k, "") for k in METRIC_FIELDS})

    def _upgrade_metrics_header(self) -> None:
        """A run resumed by a newer version gets the current columns; old rows keep their values."""
        with open(self.metrics_path, newline="") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames == METRIC_FIELDS:
                return
            rows = list(reader)
        tmp = self.metrics_path + ".tmp"
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, METRIC_FIELDS)
            w.writeheader()
            for r in rows:
                w.writerow({k: r.get(k, "") for k in METRIC_FIELDS})
        os.replace(tmp, self.metrics_path)

    def run(self, eval_sets: dict[int, list[Instance]] | None = None) -> dict:
        """Train until a budget ends (or SIGTERM); the resumable state is saved either way."""
        main = threading.current_thread() is threading.main_thread()
        previous = signal.getsignal(signal.SIGTERM) if main else None
        if self.config.workers > 0:
            self.start_workers()
        if main:
            # A killed session sends SIGTERM: save the resumable state before going. After
            # start_workers, as ray.init installs a handler that exits at once.
            signal.signal(signal.SIGTERM, lambda *_: self.stop_requested.append(True))
        try:
            return self._run(eval_sets)
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
            self.stop_workers()

    def _run(self, eval_sets: dict[int, list[Instance]] | None) -> dict:
        c = self.config
        if eval_sets is None:
            eval_sets = load_eval_sets(c) if c.eval_seconds > 0 else {}
        began = time.time()
        wall0 = self.counters["wall_s"]
        last_log = last_ckpt = last_eval = last_snap = time.time()
        window = collections.Counter()
        last = {}
        stop = self.stop_requested
        while not stop and self.buffer_size < min(c.warmup_samples, c.buffer_samples):
            self.new_demo()
        while not stop and self.counters["update"] < c.max_updates and time.time() - began < c.max_hours * 3600:
            if self.workers:
                self._collect(block=False)
            while not stop and self.generated * c.reuse < self.trained:
                self.new_demo()
            if stop:
                break
            for group in self.opt.param_groups:
                group["lr"] = self.lr()
            stats = train_batch(self.net, self.opt, self.sample_batch(), c, self.memory)
            self.update_ema(stats["steps"])
            self.counters["update"] += stats["steps"]
            self.counters["samples"] += stats["samples"]
            self.trained += stats["samples"]
            self.counters["wall_s"] = wall0 + time.time() - began
            for k in ("loss", "ce", "td"):
                window[k] += stats[k] * stats["samples"]
            window["correct"] += stats["accuracy"] * stats["samples"]
            for k in MARKED_TICKS:
                window[f"{k}_correct"] += stats[f"{k}_correct"]
                window[f"{k}_count"] += stats[f"{k}_count"]
            window["count"] += stats["samples"]
            window["push_count"] += stats["push_count"]
            window["push_again"] += stats["push_again"]
            for k in ("memory_pos_correct", "memory_pos_count", "memory_neg_correct", "memory_neg_count"):
                window[k] += stats[k]
            now = time.time()
            do_eval = bool(eval_sets) and c.eval_seconds > 0 and now - last_eval >= c.eval_seconds
            if now - last_log >= c.log_seconds or do_eval or self.counters["update"] >= c.max_updates:
                n = max(window["count"], 1)
                last = {
                    **{k: self.counters[k] for k in ("update", "samples", "episodes")},
                    "wall_s": round(self.counters["wall_s"], 1),
                    "loss": round(window["loss"] / n, 4),
                    "ce": round(window["ce"] / n, 4),
                    "td": round(window["td"] / n, 4),
                    "accuracy": round(window["correct"] / n, 4),
                    # the ticks a deadlock is made of: what the overall accuracy hides
                    **{f"{k}_accuracy": window_share(window, f"{k}_correct", f"{k}_count") for k in MARKED_TICKS},
                    # where the label says otherwise, how often the policy would push the blocked way again
                    "pushed_again": window_share(window, "push_again", "push_count"),
                    # how well the blocked-memory head reads the last tick's block off the message
                    "memory_recall": window_share(window, "memory_pos_correct", "memory_pos_count"),
                    "memory_specificity": window_share(window, "memory_neg_correct", "memory_neg_count"),
                    "lr": f"{self.lr():.2e}",
                    "max_agents": self.max_agents(),
                    "dagger_share": round(self.dagger_share(), 3),
                    "dagger_success": round(float(np.mean(self.dagger_results)), 3) if self.dagger_results else "",
                    "rescue_found": round(float(np.mean(self.rescue_results)), 3) if self.rescue_results else "",
                    # of the last failed DAgger rollouts, the share with a lossy rescue (all searched at share 1)
                    "lossy_found": round(float(np.mean(self.lossy_results)), 3) if self.lossy_results else "",
                }
                window.clear()
                if do_eval:
                    figures = evaluate(self.shipped_net(), eval_sets)
                    last["eval_success"] = round(float(np.mean([s for s, _ in figures.values()])), 3)
                    last["eval_avg_steps"] = round(float(np.mean([a for _, a in figures.values()])), 2)
                    last["eval_detail"] = " ".join(f"{k}:{s:.2f}/{a:.1f}" for k, (s, a) in figures.items())
                    score = eval_score(figures)
                    if score > self.counters["best_score"]:
                        self.counters["best_score"] = score
                        self.best_figures = figures
                        # weights only: shippable
                        save_checkpoint(self.best_path, self.shipped_net(), self._shipped_metadata())
                        if c.export_best:
                            shutil.copyfile(self.best_path, c.export_best + ".tmp")
                            os.replace(c.export_best + ".tmp", c.export_best)
                    last_eval = time.time()
                self.write_row(last)
                print(json.dumps(last), flush=True)
                last_log = time.time()
            if time.time() - last_ckpt >= c.checkpoint_seconds:
                self.save(self.latest_path)
                last_ckpt = time.time()
            if c.snapshot_seconds > 0 and time.time() - last_snap >= c.snapshot_seconds:
                self.snapshot()
                last_snap = time.time()
        self.save(self.latest_path)
        return last


# --------------------------------------------------------------------------- command line


def parse_args(argv: list[str] | None = None) -> tuple[ImitationConfig, bool]:
    p = argparse.ArgumentParser(description="Imitation pre-training of DHC from planner demonstrations.")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from latest.pt")
    p.add_argument("--config", metavar="FILE", help="YAML or JSON file of config fields (flags override it)")
    for f in dataclasses.fields(ImitationConfig):
        text = argparse_help(f"{f.metadata['help']} (default {f.default!r})")
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=None, help=text)
    args = p.parse_args(argv)
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(ImitationConfig)}
    given = {k: v for k, v in given.items() if v is not None}
    if args.config:
        try:
            values = read_config_file(args.config)
        except ConfigError as exc:
            p.error(str(exc))
        names = {f.name: f for f in dataclasses.fields(ImitationConfig)}
        for key, value in values.items():
            if key not in names:
                p.error(f"{args.config}: unknown field '{key}'")
            try:
                check_scalar(key, type(names[key].default), value, args.config)
            except ConfigError as exc:
                p.error(str(exc))
        given = {**values, **given}
    if args.resume:
        path = os.path.join(args.resume, "config.json")
        if not os.path.isfile(path):
            p.error(f"--resume {args.resume}: no config.json there")
        with open(path) as f:
            base = json.load(f)
        base.update(given)  # budgets and schedules may change on resume
        base["run_dir"] = args.resume
        given = base
    try:
        return ImitationConfig(**given), bool(args.resume)
    except ConfigError as exc:
        p.error(str(exc))


def main(argv: list[str] | None = None) -> int:
    torch.set_num_threads(1)
    config, resume = parse_args(argv)
    trainer = Trainer(config, resume=resume)
    print(
        f"imitation run {config.run_dir}: {'resumed at update ' + str(trainer.counters['update']) if resume else 'new'}"
    )
    trainer.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
