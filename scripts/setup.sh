#!/usr/bin/env bash
# Idempotent set-up: creates .venv in the repository root and installs LAP
# with its dev and bench extras. Re-runs only when pyproject.toml changed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
python="${PYTHON:-python3}"
if ! "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    echo "setup: Python >= 3.11 is required (found $("$python" --version 2>&1))" >&2
    exit 1
fi
[ -x .venv/bin/python ] || "$python" -m venv .venv
stamp=.venv/.lap-installed
want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "setup: installing LAP and its pinned dependencies into .venv (log: .venv/install.log)"
    if ! { .venv/bin/python -m pip install --upgrade pip \
        && .venv/bin/python -m pip install -e ".[dev,bench]"; } > .venv/install.log 2>&1; then
        tail -n 30 .venv/install.log >&2
        echo "setup: pip install failed; the full log is .venv/install.log" >&2
        exit 1
    fi
    echo "$want" > "$stamp"
fi
