# Imitation of the decentralised expert (dhc_ros.training.local_expert: each agent plans among the
# agents in its field of view) on a 2-core CPU machine, from models/dhc_default.pt:
#   dhc-imitate --config config/imitation_local.yaml --init-from models/dhc_default.pt --run-dir runs/NEW
# The rest is config/imitation_cpu.yaml, its head-on rule included (a new plan of a view holding a
# blocked pair orders it by the rule). Fields: dhc-imitate --help.
cnn_channels: 64
hidden_dim: 256
head_dim: 64
res_blocks: 3
lr: 8.0e-5
lr_final: 3.0e-5
lr_decay_updates: 5600
blocked_weight: 8.0
returned_weight: 6.0
batch_agents: 48
chunk: 16
step_per_batch: 1
buffer_samples: 150000
reuse: 2.5
agents_start: 4
agents_end: 40
agents_ramp_updates: 4000
dagger_start: 2253
dagger_ramp_updates: 100
dagger_frac: 0.7
dagger_epsilon: 0.0
dagger_max_steps: 200
dagger_stall_ticks: 32
dagger_resolve_blocks: 2
dagger_rule_memory: 16
workers: 2
eval_seconds: 0
snapshot_seconds: 900
local_radius: 4
