# Imitation of the planner on a 2-core CPU machine: the recipe of models/dhc_default.pt from the BC
# checkpoint on (run it with --init-from models/dhc_default.pt to continue that model). Fields and
# their meaning: dhc-imitate --help. One worker makes demonstrations beside the optimizer.
cnn_channels: 64
hidden_dim: 256
head_dim: 64
res_blocks: 3
lr: 3.0e-4
lr_final: 3.0e-5
lr_decay_updates: 8000
batch_agents: 48
chunk: 16
step_per_batch: 1
buffer_samples: 150000
reuse: 2.0
agents_start: 4
agents_end: 40
agents_ramp_updates: 3000
dagger_start: 2253
dagger_ramp_updates: 100
dagger_frac: 0.4
dagger_epsilon: 0.0
workers: 1
eval_seconds: 900
eval_dir: ""
