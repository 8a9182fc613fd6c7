#!/usr/bin/env bash
# The whole test suite: lint (ruff), type check (mypy), tests (pytest).  Extra args go to pytest.
# Usage: bash scripts/test.sh [pytest args...]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
PY=.venv/bin/python

echo "== ruff check"
"$PY" -m ruff check .
echo "== mypy"
"$PY" -m mypy
echo "== pytest"
set +e
"$PY" -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then  # pytest: no tests collected
    echo "pytest collected no tests"
    exit 0
fi
exit "$rc"
