#!/usr/bin/env bash
# Set up .venv (first time) and run the main job: plan the seed parkour and run it in simulation,
# every service in its own process.  Extra args go to `hopper run` (see: .venv/bin/hopper run --help);
# without --out the output goes to runs/latest/ (ignored by git).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
case " $* " in
  *" --out "*|*" --out="*) exec .venv/bin/hopper run "$@" ;;
  *) rm -rf runs/latest; exec .venv/bin/hopper run --out runs/latest "$@" ;;
esac
