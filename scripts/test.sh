#!/usr/bin/env bash
# The whole test suite: lint (ruff), type check (mypy), tests (pytest).  Extra args go to pytest.
# Usage: bash scripts/test.sh [pytest args...]
# pytest runs in two parts: every test not marked `serial` on both cores (pytest-xdist, -n 2), then the `serial`
# ones alone (they measure real time: a test beside them would steal the CPU they time; tests/conftest.py).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
PY=.venv/bin/python
WORKERS=${HOPPER_TEST_WORKERS:-2}

echo "== ruff check"
"$PY" -m ruff check .
echo "== mypy"
"$PY" -m mypy

status=0
part() {  # one pytest run; "no tests collected" (5) is no failure
    set +e
    "$PY" -m pytest "$@"
    local rc=$?
    set -e
    if [ "$rc" -eq 5 ]; then
        echo "pytest collected no tests"
    elif [ "$rc" -ne 0 ]; then
        status=$rc
    fi
}
echo "== pytest, in parallel ($WORKERS workers)"
part -n "$WORKERS" --dist worksteal -m "not serial" "$@"
echo "== pytest, serial (real-time tests alone)"
part -p no:xdist -m serial "$@"
exit "$status"
