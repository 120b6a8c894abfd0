# Defaults of dhc-world (sim_world/node/world_core.py WorldConfig has every field's help text).
#   dhc-world --ros-args --params-file config/world.yaml -p instances:=SET.npz
dhc_world:
  ros__parameters:
    instances: ""          # test-set .npz; or map + scen; or random_seed >= 0
    index: 0
    count: 1               # -1: to the end of the .npz
    map: ""
    scen: ""
    random_seed: -1
    agents: 8
    size: 20
    density: 0.3
    max_steps: 256
    action_timeout: 10.0   # a missing action after this is `stay`, counted; the agent is then "lost"
    join_timeout: 120.0    # wait this long for every agent to be ready before an episode
    no_agent_timeout: 20.0 # with no live agent this long, the episode ends as failed
    tick_rate: 0.0         # 0: as fast as the agents answer
    result_path: ""        # JSON Lines: each finished episode appended as it ends
    trace: true
    comm_range: 4          # Chebyshev radio range of the relay (neighbours are always within 4)
    drop_probability: 0.0  # lossy-link test hook
    drop_seed: 0
    comm: relay            # relay | direct (agents subscribe to each other; the agents' comm must match)
    progress: true
    seed: 0                # run seed, announced with each episode: keys the agents' action-selection draws
    lifelong: false        # true: an agent on its goal gets its next one (in its sensing); throughput to max_steps
    goal_seed: 0           # lifelong: seed of the agents' goal generators
    key_file: ""           # shared key file: every message signed (HMAC-SHA256), unsigned ones dropped; same file for the agents
