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


def test_the_issue_17_rows_report_figures_and_failed_scenarios() -> None:
    """The table's S1/S2/V5 rows (in-process: no stack), and a failed section is a row,
    not a crash of the whole bench."""
    from lap_common.tools.bench import reliability as b

    access = {
        "limits": {"accept_pending": 2000, "accept_timeout": 10000},
        "runs": [
            {"idle_connections": 300, "attempts": 5, "succeeded": 5, "median_s": 0.004,
             "max_s": 0.02},
            {"idle_connections": 2500, "attempts": 5, "succeeded": 0, "median_s": None,
             "max_s": None},
        ],
    }  # fmt: skip
    rows = b._access_rows(access)
    assert rows[0] == ("V5 logins beside 300 idle TCP connections",
                       "5/5, median 4 ms, max 20 ms", "all")  # fmt: skip
    assert rows[1][1:] == ("0/5", "beyond the bound")
    failed = {"error": "RuntimeError: learning does not answer lap/<cell>/status/learning"}
    for fn in (b._access_rows, b._motion_rows, b._fault_rows):
        [(name, value, _)] = fn(failed)
        assert "scenario failed" in name and "learning does not answer" in value
