# The published recipe (DHC_SPEC.md, Training), as dhc-train's defaults spell it out.
# Needs a GPU learner and 16+ actor cores to finish in days; see train_cpu.yaml for a 2-core machine.
name: paper
num_actors: 16
actor_cpus: 1.0
net: {}                     # the paper's architecture (2,050,582 parameters)
batch_size: 192
seq_len: 16                 # reference code 16, paper 20
n_step: 2
gamma: 0.99
lr: 0.0001
lr_milestones: [100000, 300000]
lr_decay: 0.5
target_update_interval: 2000
grad_clip: 40.0
double_dqn: true
replay_capacity: 200000
alpha: 0.6
beta: 0.4
learning_starts: 50000
total_learner_steps: 500000  # reference code 600k
eps_base: 0.4
eps_alpha: 7.0
max_episode_steps: 256
start_agents: 1
start_size: 10
max_agents: 12
max_size: 40
success_threshold: 0.9
density_low: 0.0
density_mode: 0.33
density_high: 0.5
checkpoint_interval: 10000
