#!/usr/bin/env bash
# Set up .venv if needed, check the house style (ruff, configured in pyproject.toml), then run the
# whole test suite (slow tests included) in two processes, a test file per process at a time
# (module fixtures are built once), showing the 15 slowest tests.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check --quiet . || { echo "test.sh: ruff check failed (see above)" >&2; exit 1; }
exec .venv/bin/python -m pytest -n 2 --dist loadfile --durations=15 "$@"
