# A tiny, fast run for tests and a first look: 1 agent on 10x10, a small net, 2 actors.
# It learns to follow the heuristic channels within a few hundred updates on a laptop CPU.
name: smoke
num_actors: 2
actor_cpus: 0.5
ray_num_cpus: 2
net:
  cnn_channels: 16
  res_blocks: 1
  latent_channels: 16
  hidden_dim: 64
  head_dim: 32
batch_size: 32
seq_len: 8
lr: 0.003
lr_milestones: []
target_update_interval: 20
learning_starts: 500
replay_capacity: 20000
max_env_steps_per_update: 20
total_learner_steps: 600
learner_chunk: 20
max_episode_steps: 50
eps_alpha: 1.0          # actor epsilons 0.4 and 0.16: both explore
density_mode: 0.1       # easier maps than the paper's triangular(0, 0.33, 0.5)
density_high: 0.25
max_agents: 1           # stay on the first task
max_size: 10
log_interval_s: 2.0
checkpoint_interval: 100
progress: false
