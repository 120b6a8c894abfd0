#!/usr/bin/env bash
# Fresh machine with Python 3.11 -> .venv with everything installed -> the main job: the world
# node and 8 agent nodes (one process each) solving a shipped 40x40 instance over ROS 2.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Discovery stays on this machine; dhc-launch picks a free private ROS_DOMAIN_ID itself.
export ROS_AUTOMATIC_DISCOVERY_RANGE=${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}
CHECKPOINT=models/dhc_default.pt
[ -f "$CHECKPOINT" ] || CHECKPOINT=""  # '' = an untrained network, until a model is shipped
.venv/bin/dhc-launch --instances data/quickstart_40x40_8agents.npz --index 0 --checkpoint "$CHECKPOINT" "$@"
