"""The executor over real processes on 127.0.0.1: the eight at optimised speed within the
limits, wrong requests, halt while producing (by query, and by voice with the learning
service down)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import RemoteError, request
from lap_common.core.examples import EightSpec, eight_demo
from tests.learning.stack import Collector, Stack, stack


@pytest.fixture(scope="module")
def st(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with stack(tmp_path_factory.mktemp("executor")) as s:
        demo = eight_demo(EightSpec(duration_s=20.0, rate_hz=100.0))  # the paper's eight
        s.learning(
            m.LearnRequest(skill="eight", demonstration=m.TrajectoryMsg.from_trajectory(demo))
        )
        yield s


def _wait_done(st: Stack, timeout: float = 90.0) -> m.ProductionReply:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = st.production(command="status")
        if not s.running:
            return s
        time.sleep(0.1)
    raise AssertionError("production did not finish")


def test_the_eight_at_optimised_speed_within_the_limits(st: Stack) -> None:
    rep = st.production(skill="eight", cycles=2)
    print(
        f"eight 20 s: {rep.duration_s:.2f} s per cycle, {rep.speedup:.2f}x, binding "
        f"{rep.binding}, peaks v {rep.peak_velocity_ratio:.2f} a {rep.peak_acceleration_ratio:.2f}"
    )
    assert rep.speedup >= 2.0 and rep.within_limits
    assert rep.peak_velocity_ratio <= 0.81 and rep.peak_acceleration_ratio <= 0.81
    with pytest.raises(RemoteError, match="in progress"):
        st.production(skill="eight")
    done = _wait_done(st)
    cycles = [e for e in done.events if e.execution_id.startswith(rep.execution_id)]
    assert [e.cycle for e in cycles] == [1, 2]
    for e in cycles:
        print(
            f"cycle {e.cycle}: tracking RMS {e.tracking_rms_mm:.3f} mm, max {e.tracking_max_mm:.3f}"
        )
        assert e.status == "completed"
        assert e.tracking_rms_mm is not None and e.tracking_rms_mm <= 1.0
    uni = st.production(skill="eight", scaling="uniform")
    assert 2.0 <= uni.speedup < rep.speedup and "velocity" in uni.binding
    st.production(command="halt")
    _wait_done(st)


def test_wrong_production_requests(st: Stack) -> None:
    with pytest.raises(RemoteError, match="no skill named 'nope'"):
        st.production(skill="nope")
    with pytest.raises(RemoteError, match="no version 9"):
        st.production(skill="eight", version=9)
    replies = st.session.get(keys.PRODUCTION_COMMAND, payload=b'{"command": "run"}', timeout=5)
    err = next(iter(replies)).err
    assert err is not None and b"skill" in err.payload.to_bytes()


def test_halt_while_producing_by_query(st: Stack) -> None:
    states = Collector(st.session, keys.ROBOT_STATE, m.RobotState)
    try:
        rep = st.production(skill="eight", cycles=3)
        states.wait(lambda s: s.execution_id is not None and s.execution_id.startswith("prod-"))
    finally:
        states.close()
    t0 = time.monotonic()
    halt = st.production(command="halt")
    print(f"halt query answered in {(time.monotonic() - t0) * 1000:.1f} ms")
    assert halt.halted
    done = _wait_done(st)
    mine = [e for e in done.events if e.execution_id.startswith(rep.execution_id)]
    assert [e.status for e in mine] == ["stopped"]


def test_halt_by_voice_with_the_learning_service_down(st: Stack) -> None:
    states = Collector(st.session, keys.ROBOT_STATE, m.RobotState)
    try:
        rep = st.production(skill="eight", cycles=3)
        st.kill("learning")
        n = len(states.items)
        states.wait(lambda s: s.execution_id is not None and s.execution_id.startswith("prod-"),
                    start=n)  # fmt: skip
        st.say(m.VoiceCommand.HALT)
        done = _wait_done(st)
        mine = [e for e in done.events if e.execution_id.startswith(rep.execution_id)]
        assert [e.status for e in mine] == ["stopped"]
        n = len(states.items)
        states.wait(lambda s: s.execution_id is None, start=n)
        stop = request(st.session, keys.ROBOT_STOP, m.StopRequest(), m.StopReply)
        assert not stop.stopped  # nothing was moving any more
    finally:
        states.close()
