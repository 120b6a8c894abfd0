# A network trained from random weights on the decentralised expert's labels in the order the agents
# can see (dhc_ros.training.local_expert, --local-radius 4, --planner-priority cell): every label
# then depends only on the agents in the labelled agent's view, and who gives way on where the two
# stand. BC on the expert's own rollouts first, DAgger from update 1,500. On a 2-core CPU machine:
#   dhc-imitate --config config/imitation_local_scratch.yaml --run-dir runs/NEW
# Its BC phase worked; its DAgger phase at this lr (about 9e-4 at update 1,500) made the greedy
# policy worse with every snapshot (models/dhc_default_experiments.md), so the run went on from the BC weights
# of update 1,354 at lr 3e-4 as runs/imitation_local_dagger (config/imitation_local_dagger.yaml).
# Fields: dhc-imitate --help.
cnn_channels: 64
hidden_dim: 256
head_dim: 64
res_blocks: 3
lr: 1.0e-3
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
agents_start: 4
agents_end: 40
agents_ramp_updates: 3000
dagger_start: 1500
dagger_ramp_updates: 500
dagger_frac: 0.7
dagger_epsilon: 0.0
dagger_max_steps: 200
dagger_stall_ticks: 32
dagger_resolve_blocks: 2
dagger_rule_memory: 16
local_radius: 4
planner_priority: cell
workers: 1
eval_seconds: 0
snapshot_seconds: 900
bf16_autocast: 1  # from update 1,952 on: 1.8x the trained agent-ticks/s on a CPU with AMX (README)
