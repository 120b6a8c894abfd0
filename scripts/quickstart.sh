#!/usr/bin/env bash
# Fresh machine with Python 3.11 -> .venv with everything installed -> the main job: the world
# node and 8 agent nodes (one process each) solving a shipped 40x40 instance over ROS 2.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Discovery stays on this machine; the domain is ROS_DOMAIN_ID, else 42, as for every tool, and
# dhc-launch prints the dhc-echo command that reaches it from a second shell. The agents run the
# shipped model (models/dhc_default.pt), the default checkpoint.
export ROS_AUTOMATIC_DISCOVERY_RANGE=${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}
.venv/bin/dhc-launch --instances data/quickstart_40x40_8agents.npz --index 0 "$@"
