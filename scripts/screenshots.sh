#!/usr/bin/env bash
# The README's pictures, from a real run of the current code: one demo trial, then its
# recordings opened as `rerun DIR/lap.rbl DIR/*.rrd` would, in a headless viewer (Mesa's
# lavapipe on the CPU: scripts/setup.sh installs it), one screenshot per tab. Fails when a
# view is blank. Run it on an idle machine: the demo's timing is the robot's.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
out="${1:-out/screenshots}"
.venv/bin/lap demo --trials 1 --splice smooth --out "$out"
rm -rf "$out/png"
.venv/bin/lap look "$out" --png "$out/png"
mkdir -p docs/img
# tab 1: the skill (Fig. 5, forcing terms, Fig. 6, tables, production); tab 2: the robot
cp "$out"/png/1-*.png docs/img/recording-skill.png
cp "$out"/png/2-robot.png docs/img/recording-robot.png
echo "screenshots: docs/img/recording-skill.png docs/img/recording-robot.png"
