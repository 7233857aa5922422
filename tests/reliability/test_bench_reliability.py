"""``lap bench reliability --quick --json`` end to end (slow: it runs every scenario)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from lap_common.tools.supervisor import clean_env


@pytest.mark.slow
def test_lap_bench_reliability_prints_the_figures() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "lap_common.tools.cli", "bench", "reliability", "--quick", "--json"],
        env=clean_env(),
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
    # issue 17: the motion scenarios ran (their goals: robot-sim's own tests) and V5 held
    assert len(res["motion"]["s1"]) == 2 and "s2" in res["motion"]
    beside_300 = next(r for r in res["access"]["runs"] if r["idle_connections"] == 300)
    assert beside_300["succeeded"] == beside_300["attempts"] > 0
