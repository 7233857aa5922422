"""``lap bench reliability --quick --json`` end to end (slow: it runs every scenario)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_lap_bench_reliability_prints_the_figures() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "lap_common.cli", "bench", "reliability", "--quick", "--json"],
        env={k: v for k, v in os.environ.items() if not k.startswith(("LAP_", "ZENOH_"))},
        capture_output=True,
        timeout=900,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    res = json.loads(proc.stdout)
    assert res["fuzz"]["cases"] > 100 and res["fuzz"]["crashes"] == 0
    assert res["load"]["speech_command_burst"]["lost"] == 0
    assert res["faults"]["store"]["lost"] == 0
    assert res["faults"]["router"]["reconnect_max_s"] <= 5.0
