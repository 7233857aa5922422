"""Load against the real stack: adaptation cycles (memory), command bursts, a slow subscriber."""

from __future__ import annotations

import pytest
import zenoh

from lap_common.bus import keys
from lap_common.tools.reliability import load
from lap_common.tools.supervisor import Up

#: The issue's bound on memory growth over consecutive adaptation cycles.
GROWTH_BOUND = 0.10
#: The learning service's growth per correction over Zenoh, MB (over 100 cycles or more):
#: what it must keep of each version (its edit of the forcing term, its info, the
#: recording's entities of its figures) is ~0.06 MB measured; 0.2 MB was rerun's file
#: sink keeping a manifest row per chunk logged (recording.open_recording).
PER_CORRECTION_MB = 0.1


@pytest.mark.parametrize("cycles", [pytest.param(50), pytest.param(200, marks=pytest.mark.slow)])
def test_offline_adaptation_cycles_keep_memory_flat(cycles: int) -> None:
    res = load.adapt_offline(cycles, warmup=20)
    assert res.growth <= GROWTH_BOUND, res


@pytest.mark.slow  # a live lap up stack: the slow pass
@pytest.mark.parametrize("cycles", [40, 200])
def test_adaptation_cycles_over_zenoh_keep_the_learning_service_flat(
    stack: Up, client: zenoh.Session, cycles: int
) -> None:
    res = load.adapt_over_zenoh(client, cycles, warmup=20)
    assert res.growth <= GROWTH_BOUND, res
    if cycles - res.warmup >= 100:  # fewer: a few MB of allocator noise would dominate
        assert res.mb_per_cycle <= PER_CORRECTION_MB, res


@pytest.mark.slow  # a live lap up stack: the slow pass
def test_a_burst_of_10000_voice_commands_loses_none(stack: Up, client: zenoh.Session) -> None:
    res = load.speech_command_burst(client, 10_000)
    assert res.received == {"learning": 10_000, "executor": 10_000}, res
    assert res.dropped == {"learning": 0, "executor": 0}
    assert res.lost == 0


@pytest.mark.slow  # a live lap up stack: the slow pass
def test_a_burst_of_10000_queries_is_answered_in_full(stack: Up, client: zenoh.Session) -> None:
    res = load.status_query_burst(client, "learning", 10_000)
    assert res.received == {"learning": 10_000}, res
    assert res.handled == 10_000 and res.errors == {}, res  # the service answered each once
    assert res.key == keys.status("learning")


@pytest.mark.slow  # a live lap up stack: the slow pass
def test_a_slow_subscriber_does_not_slow_the_robot(stack: Up) -> None:
    res = load.slow_subscriber(stack.endpoint, seconds=2.0)
    assert res.slow_received > 0  # it was subscribed and really slow
    assert res.rate_with_slow_hz > 0
    # robot-sim runs as fast as it can here, so its speed also follows the load on the two
    # cores (lap bench reliability reports the ratio). A producer that waited for the slow
    # client would fall to its 20 samples/s (~1 % of alone); the loop must keep running
    # faster than real time, i.e. a real-time robot would not miss its pace.
    assert res.rtf_with_slow > 1.0, res
    assert res.ratio > 0.3, res
