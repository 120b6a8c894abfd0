# The DAgger stage of the from-scratch lineage: from the BC weights of
# runs/imitation_local_scratch (update 1,354, committed), DAgger on the decentralised expert in the
# order the agents can see, at a learning rate that does not wreck the greedy policy (that run's own
# DAgger at about 9e-4 took its 8-agent success from 0.53 to 0; models/dhc_default_experiments.md). The update
# counter goes on from the snapshot's, so DAgger is at full share from the start. On 2 CPU cores:
#   dhc-imitate --config config/imitation_local_dagger.yaml \
#       --init-from runs/imitation_local_scratch/snapshots/u0001354.pt --run-dir runs/NEW
# Fields: dhc-imitate --help.
cnn_channels: 64
hidden_dim: 256
head_dim: 64
res_blocks: 3
lr: 3.0e-4
lr_final: 3.0e-5
lr_decay_updates: 8000
blocked_weight: 8.0
returned_weight: 6.0
differed_weight: 4.0
batch_agents: 48
chunk: 16
step_per_batch: 1
buffer_samples: 150000
reuse: 2.5
agents_start: 20
agents_end: 40
agents_ramp_updates: 2000
dagger_start: 0
dagger_ramp_updates: 300
dagger_frac: 0.5
dagger_epsilon: 0.0
dagger_max_steps: 200
dagger_stall_ticks: 32
dagger_resolve_blocks: 2
dagger_rule_memory: 16
local_radius: 4
planner_priority: cell
workers: 1
eval_seconds: 0
snapshot_seconds: 600
bf16_autocast: 1  # a CPU with AMX or AVX512-BF16 (README); 0 elsewhere
