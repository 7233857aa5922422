#!/usr/bin/env bash
# The test command: set-up, lint, format check, strict typing, then pytest.
# Extra arguments go to pytest (e.g. `scripts/test.sh -m slow`).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/lap schemas --check
.venv/bin/python -m pytest "$@"
