# Defaults of dhc-agent; `/**` applies to every agent node (dhc_agent_0, dhc_agent_1, ...).
#   dhc-agent --ros-args --params-file config/agent.yaml -p agent_id:=3
/**:
  ros__parameters:
    checkpoint: ""         # '' = the shipped model; 'untrained' = random weights (tests only)
    msg_timeout: 2.0       # skip a neighbour's message not come within this (counted)
    suspect_grace: 0.05    # wait for a neighbour that timed out before only this long
    action_selection: ""   # greedy | escape; '' = the checkpoint's own (the shipped model: escape)
    backend: auto          # auto | torch | numpy (auto: numpy for the shipped model and .npz files)
    key_file: ""           # shared key file, the same as the world's: every message signed, unsigned ones dropped
    comm: relay            # relay | direct: must match the world's comm
