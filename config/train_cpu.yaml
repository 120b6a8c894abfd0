# Sized for a 2-core CPU machine (see the throughput table in the trainer's report):
# one core for the learner, one shared by two actor processes. A small net and short
# sequences keep an update around 0.2-0.4 s; the throttle keeps actors from starving it.
# Start from an imitation model with --init-from (its architecture then replaces `net`).
name: cpu
num_actors: 2
actor_cpus: 0.5
ray_num_cpus: 2
net:
  cnn_channels: 32
  hidden_dim: 128
batch_size: 64
seq_len: 8
lr: 0.001
lr_milestones: [30000, 80000]
target_update_interval: 500
learning_starts: 5000
replay_capacity: 100000
max_env_steps_per_update: 16
total_learner_steps: 100000
learner_chunk: 25
max_episode_steps: 128      # shorter than the paper's 256: early tasks are small maps
eps_alpha: 3.0              # two actors: epsilons 0.4 and 0.026
checkpoint_interval: 2000
keep_checkpoints: 2
log_interval_s: 30.0
