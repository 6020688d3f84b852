#!/usr/bin/env bash
# The project's test command (README): static checks, then the whole test suite.
# Usage: scripts/run_tests.sh [pytest args...]   (uses .venv if present)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
# tests/test_tools_report.py opens analyze_bag's HTML report in Debian's chromium (/usr/bin/chromium,
# driven by playwright from the dev extra); it must not skip, so a failed install stops here
# (a fresh machine needs nothing installed by hand: this is the README's test command).
if [ ! -x /usr/bin/chromium ]; then
  echo "== install chromium (apt-get)"
  if ! (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver) \
      >/tmp/purpose_chromium_install.log 2>&1 || [ ! -x /usr/bin/chromium ]; then
    tail -n 30 /tmp/purpose_chromium_install.log >&2
    echo "run_tests.sh: chromium could not be installed (apt-get install -y chromium chromium-driver)" >&2
    exit 1
  fi
fi
echo "== ruff"
"$PY" -m ruff check .
echo "== mypy"
"$PY" -m mypy
echo "== pytest"
# Every ROS process the tests start is confined to loopback (tests/conftest.py).
"$PY" -m pytest "$@"
