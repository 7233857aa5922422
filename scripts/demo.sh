#!/usr/bin/env bash
# The main job: the paper's eight-figure experiment through the live services on the
# embedded local setup (router, robot-sim, speech, learning, executor on 127.0.0.1).
# Arguments go to `lap demo` (e.g. --trials 1, --splice smooth, --out DIR).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
exec .venv/bin/lap demo "$@"
