"""``lap bench bus``: runs end to end (slow: about half a minute)."""

from __future__ import annotations

import pytest

from lap_common.tools.bench import bus


@pytest.mark.slow
def test_bench_bus_quick_runs_end_to_end() -> None:
    # Latency goals depend on the machine's load: the bench reports them, this checks that
    # every case ran through the router and nothing was lost.
    result = bus.run(quick=True)
    table = bus.format_table(result)
    assert "command query" in table
    assert result["query"]["lap"]["p99_ms"] > 0.0
    assert result["stream"]["lap"]["lost"] == 0
    assert result["stream"]["raw"]["lost"] == 0
    assert result["trajectory"]["payload_bytes"] > 2_000_000
