"""``lap bench bus``: runs end to end (slow: about half a minute)."""

from __future__ import annotations

import pytest

from lap_common.tools.bench import bus


@pytest.mark.slow
def test_bench_bus_quick_runs_end_to_end() -> None:
    # Latency and loss goals depend on the machine's load (the streams are telemetry, which
    # may drop when the machine cannot keep up: CI lost 37 of raw Zenoh's samples with a
    # second test suite running): the bench reports them; this checks that every case ran
    # through the router and that its books add up.
    result = bus.run(quick=True)
    table = bus.format_table(result)
    assert "command query" in table
    assert result["query"]["lap"]["p99_ms"] > 0.0
    streams = result["stream"]
    for variant in ("lap", "raw"):
        stream = streams[variant]
        assert stream["received"] > 0, stream
        assert stream["received"] + stream["lost"] == stream["sent"], stream
    assert f"(lost {streams['lap']['lost']}/{streams['raw']['lost']})" in table  # shown
    assert result["trajectory"]["payload_bytes"] > 2_000_000
