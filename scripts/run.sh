#!/usr/bin/env bash
# Set up .venv (first time) and run the main job: plan the seed parkour and run it in simulation,
# every service in its own process.  Extra args go to `hopper run` (see: .venv/bin/hopper run --help).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/hopper run "$@"
