#!/usr/bin/env bash
# The project's test command (README): static checks, then the whole test suite.
# Usage: scripts/run_tests.sh [pytest args...]   (uses .venv if present)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
echo "== ruff"
"$PY" -m ruff check .
echo "== mypy"
"$PY" -m mypy
echo "== pytest"
# Every ROS process the tests start is confined to loopback (tests/conftest.py).
"$PY" -m pytest "$@"
