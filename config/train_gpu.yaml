# The paper-size network with its learner on one GPU, for a short prepared run on a
# 16-core GPU machine: 14 actors, frequent checkpoints so minutes of GPU time leave a
# resumable run folder (dhc-train --resume RUN_DIR continues it on any machine).
name: gpu
num_actors: 14
actor_cpus: 1.0
device: auto
bf16_autocast: true      # the learner's encoder in bfloat16 (Q-values, TD and Adam stay float32); not yet timed on a GPU
net: {}
batch_size: 192
seq_len: 16
lr: 0.0001
learning_starts: 20000
replay_capacity: 200000
target_update_interval: 2000
total_learner_steps: 500000
max_wall_hours: 0.15        # stop (and checkpoint) after 9 minutes
learner_chunk: 20
checkpoint_interval: 500
keep_checkpoints: 2
log_interval_s: 10.0
