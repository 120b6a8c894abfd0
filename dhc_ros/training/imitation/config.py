"""`ImitationConfig`: every setting of `dhc-imitate`, with help text and range checks.

The defaults are the first stage's (behaviour cloning from random weights); `config/imitation_cpu.yaml`
holds the settings that made the shipped model's last stages. A config comes from the defaults, then
a YAML/JSON file, then the flags generated from the fields, and is saved as `config.json` in the run
folder (a resume reads it back).
"""

from __future__ import annotations

import dataclasses

from dhc_ros.policy.network import NetConfig
from dhc_ros.training.config_files import ConfigError
from dhc_ros.training.imitation.demos import RETURN_WINDOW, DaggerSettings, InstanceSampler
from dhc_ros.training.imitation.planner import PlannerConfig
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
    differed_weight: float = _f(
        1.0,
        "cross-entropy weight of a DAgger agent-tick where the policy's greedy action was not the label "
        "(about 6% of them); 1: weighted like every other tick. A tick with several marks takes the largest weight",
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
    agents_ramp_updates: int = _f(3000, "updates over which the most agents grows")
    dagger_start: int = _f(1500, "updates before DAgger episodes start")
    dagger_ramp_updates: int = _f(2000, "updates over which the DAgger share grows to dagger_frac")
    dagger_frac: float = _f(0.5, "final share of new episodes that are DAgger rollouts")
    dagger_max_steps: int = _f(200, "tick limit of DAgger rollouts")
    dagger_stall_ticks: int = _f(12, "end a DAgger rollout after this many ticks without any agent moving")
    dagger_resolve_blocks: int = _f(
        0,
        "labels after a tick where agents pushed into each other: 0 the planner's default order (longest "
        "distance first, which neither agent can see), 2 in each head-on pair the agent that pushed down or "
        "right goes first (observable by both)",
    )
    dagger_rule_memory: int = _f(
        0,
        "with dagger_resolve_blocks 2: for this many ticks after a head-on block, relabelling plans keep "
        "its order (the agent that gave way keeps giving way after it stepped aside); 0: only while blocked",
    )
    planner_restarts: int = _f(10, "priority orders the planner tries")
    planner_expansions: int = _f(20000, "A* expansions per agent before the planner gives up on an order")
    device: str = _f("cpu", "where the optimizer runs: cpu, cuda, or auto (cuda when torch sees one)")
    bf16_autocast: int = _f(
        0,
        "1: the optimizer's forward and backward run under bfloat16 autocast (weights, Adam and losses stay "
        "float32); faster on a CPU with AMX or AVX512-BF16, many times slower on one without bfloat16 units "
        "(docs/training.md; the trainer warns on such a CPU). Rollouts and shipped weights are unchanged",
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
        0.0, "seconds between weights-only snapshots snapshots/u<update>.pt, kept for a later choice (0: none)"
    )
    eval_seconds: float = _f(900.0, "seconds between evaluations on the generated validation sets (0: never)")
    eval_sets: str = _f("4,8,16", "agent counts of the 40x40 density-0.3 validation sets")
    eval_instances: int = _f(20, "instances per validation set")
    eval_seed: int = _f(
        20261215,
        "seed of the validation instances, drawn by the test sets' recipe, so choosing the best checkpoint "
        "never looks at the test sets",
    )
    init_from: str = _f(
        "",
        "when the run folder has no latest.pt: start from these weights (e.g. models/dhc_default.pt), "
        "counters from its metadata, fresh optimizer",
    )
    export_best: str = _f("", "copy the best checkpoint here as well (e.g. models/dhc_default.pt)")

    def __post_init__(self):
        if self.dagger_resolve_blocks not in (0, 2):
            raise ConfigError(f"dagger_resolve_blocks must be 0 or 2, got {self.dagger_resolve_blocks!r}")
        if self.dagger_rule_memory < 0:
            raise ConfigError(f"dagger_rule_memory must be 0 or more ticks, got {self.dagger_rule_memory!r}")
        if self.step_per_batch not in (0, 1):
            raise ConfigError(f"step_per_batch must be 0 or 1, got {self.step_per_batch!r}")
        if self.bf16_autocast not in (0, 1):
            raise ConfigError(f"bf16_autocast must be 0 or 1, got {self.bf16_autocast!r}")
        if self.device not in ("cpu", "cuda", "auto"):
            raise ConfigError(f"device must be cpu, cuda or auto, got {self.device!r}")

    def net_config(self) -> NetConfig:
        return NetConfig(
            cnn_channels=self.cnn_channels,
            hidden_dim=self.hidden_dim,
            head_dim=self.head_dim,
            res_blocks=self.res_blocks,
        )

    def planner_config(self) -> PlannerConfig:
        return PlannerConfig(STEP_LIMIT, self.planner_restarts, self.planner_expansions)

    def dagger_settings(self) -> DaggerSettings:
        return DaggerSettings(
            planner=self.planner_config(),
            max_steps=self.dagger_max_steps,
            stall_ticks=self.dagger_stall_ticks,
            head_on_rule=self.dagger_resolve_blocks == 2,
            rule_memory=self.dagger_rule_memory,
        )

    def instance_sampler(self) -> InstanceSampler:
        return InstanceSampler(
            sizes=tuple(int(v) for v in self.sizes.split(",")),
            size_weights=tuple(float(v) for v in self.size_weights.split(",")),
        )
