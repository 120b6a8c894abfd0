# Imitation of the planner with the paper-size network, the optimizer on a GPU and demonstrations made
# by 14 Ray workers on the CPUs of a 16-core GPU machine. For a few lent minutes: checkpoints every
# minute and a stop after 9, so the run folder resumes anywhere (dhc-imitate --resume RUN_DIR, with
# --device cpu --workers 1 on a CPU machine). Untested on a GPU so far (none was lent).
# The GPU machines lent in this workplace have no Ray, and its wheel is over what a call carries
# (models/dhc_default.md, "Continuing from here"): there, run it with --workers 0.
cnn_channels: 128
hidden_dim: 256
head_dim: 64
res_blocks: 3
device: auto
lr: 1.0e-3
lr_final: 1.0e-4
lr_decay_updates: 20000
batch_agents: 256
chunk: 16
step_per_batch: 0
buffer_samples: 400000
reuse: 2.0
warmup_samples: 50000
agents_start: 4
agents_end: 64
agents_ramp_updates: 1500
dagger_start: 1000
dagger_ramp_updates: 500
dagger_frac: 0.4
workers: 14
worker_ticks: 3000
max_hours: 0.15
checkpoint_seconds: 60
eval_seconds: 180
