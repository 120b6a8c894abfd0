# Imitation of the planner on a 2-core CPU machine: the settings of the last stage of
# models/dhc_default.pt (stage 5, runs/imitation_dagger5; the earlier stages are in the model card). Run it
# with --init-from models/dhc_default.pt to continue that model (which was made with these plus
# --differed-weight 4, runs/imitation_differed): its counters come from the
# checkpoint, so the schedules below go on from its update. Fields: dhc-imitate --help.
# Two Ray workers make the demonstrations beside the optimizer (one torch thread).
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
dagger_max_steps: 200
dagger_stall_ticks: 32
dagger_resolve_blocks: 2
dagger_rule_memory: 16
workers: 2
eval_seconds: 0
snapshot_seconds: 900
