#!/usr/bin/env bash
# The main job: the paper's eight-figure experiment, offline, through the
# numerical core — D1 (the wrong eight), D2 (its correction at half speed),
# L1 and L2 with both splices, and the paper's Tables 1 and 2.
# (It becomes `lap demo` through the live services once they exist.)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
out="${1:-out/example}"
.venv/bin/lap example --out "$out"
for splice in smooth hard; do
    echo
    echo "=== splice: $splice ==="
    .venv/bin/lap adapt --demo "$out/D1.csv" --correction "$out/D2.csv" \
        --splice "$splice" --out "$out/L2_$splice.csv"
done
echo
echo "paper (Tables 1-2, mean of 5 trials, mm²): L2 vs D2 whole X 443.5 Y 275.6;" \
    "in the segment X 52.3 Y 102.1"
echo "files: $out/D1.csv $out/D2.csv $out/L2_smooth.csv $out/L2_hard.csv"
