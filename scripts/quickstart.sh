#!/usr/bin/env bash
# Fresh machine with Python 3.11 -> .venv with everything installed -> the main job.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
SETS=${DHC_TESTSETS:-../shared/data/dhc_testsets}
if [ -f models/dhc_default.pt ]; then POLICY=(--checkpoint models/dhc_default.pt); else POLICY=(--untrained 0); fi
.venv/bin/dhc-eval "${POLICY[@]}" --instances "$SETS/40x40_8agents_0.3density.npz" --limit 20
