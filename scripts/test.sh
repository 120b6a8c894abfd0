#!/usr/bin/env bash
# The whole test suite: lint, format check, the layering contracts (.importlinter), then pytest
# (ROS tests pick their own domain ids).
set -euo pipefail
cd "$(dirname "$0")/.."
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST  # never let DDS discovery leave loopback
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/lint-imports --no-cache
.venv/bin/python -m pytest "$@"
