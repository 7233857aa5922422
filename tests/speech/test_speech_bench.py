"""``lap bench speech --quick --json`` (about a minute: a router, the service, real time)."""

from __future__ import annotations

import json
import subprocess

import pytest

from lap_common.tools.supervisor import lap_command


@pytest.mark.slow
def test_bench_speech_quick_json() -> None:
    proc = subprocess.run(
        lap_command("bench", "speech", "--quick", "--json"),
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads(proc.stdout)
    assert set(r["goals"]) == {
        "latency_p95_ms",
        "phrases_recognised",
        "false_commands",
        "service_rss_mb",
    }
    assert r["goals"]["phrases_recognised"]["met"]
    assert r["goals"]["false_commands"]["met"]
    assert r["live"]["commands_received"] >= r["live"]["commands_sent"] - 1
    assert r["live"]["latency_ms"]["p95"] < 400
