"""The executor over real processes on 127.0.0.1 (router, robot-sim, learning, executor):
the eight at optimised speed within the limits, its plan and cycles on
lap/<cell>/production/event, a requested speed, wrong requests, halt right after run (nothing
reaches the robot), halt while producing (by query, and by voice with the learning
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

WAIT_S = 120.0  # deadlines, not timing goals: the machine may be loaded


@pytest.fixture(scope="module")
def st(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with stack(tmp_path_factory.mktemp("executor")) as s:
        demo = eight_demo(EightSpec(duration_s=20.0, rate_hz=100.0))  # the paper's eight
        s.learning(
            m.LearnRequest(skill="eight", demonstration=m.TrajectoryMsg.from_trajectory(demo))
        )
        yield s


@pytest.fixture
def events(st: Stack) -> Iterator[Collector]:
    c = Collector(st.session, keys.PRODUCTION_EVENT, m.ProductionEvent)
    try:
        yield c
    finally:
        c.close()


def _finished(events: Collector, run_id: str | None) -> m.ProductionEvent:
    assert run_id is not None
    ev: m.ProductionEvent = events.wait(
        lambda e: e.run_id == run_id and e.kind == "finished", timeout=WAIT_S
    )
    return ev


def _of(events: Collector, run_id: str | None, kind: str) -> list[m.ProductionEvent]:
    return [e for e in events.items if e.run_id == run_id and e.kind == kind]


def test_the_eight_at_optimised_speed_within_the_limits(st: Stack, events: Collector) -> None:
    t0, t0_unix = time.monotonic(), time.time()
    rep = st.production(skill="eight", cycles=2)
    replied = time.monotonic()
    assert rep.state == "planning" and rep.running and rep.version == 1
    with pytest.raises(RemoteError, match="in progress"):
        st.production(skill="eight")
    done = _finished(events, rep.run_id)
    assert done.state == "completed", done.message
    (plan,) = _of(events, rep.run_id, "planned")
    print(f"run answered in {(replied - t0) * 1000:.1f} ms (state {rep.state}); planned "
          f"{plan.stamp_s - t0_unix:.2f} s after the request")  # fmt: skip
    print(
        f"eight 20 s: {plan.cycle_time_s:.2f} s per cycle, {plan.speedup:.2f}x, binding "
        f"{plan.binding}, peaks v {plan.peak_velocity_ratio:.2f} "
        f"a {plan.peak_acceleration_ratio:.2f}"
    )
    assert plan.speedup is not None and plan.speedup >= 2.0 and plan.within_limits
    assert plan.peak_velocity_ratio is not None and plan.peak_velocity_ratio <= 0.81
    assert plan.peak_acceleration_ratio is not None and plan.peak_acceleration_ratio <= 0.81
    cycles = _of(events, rep.run_id, "cycle")
    assert [e.cycle for e in cycles] == [1, 2]
    for e in cycles:
        print(
            f"cycle {e.cycle}: tracking RMS {e.tracking_rms_mm:.3f} mm, max {e.tracking_max_mm:.3f}"
        )
        assert e.status == "completed"
        assert e.tracking_rms_mm is not None and e.tracking_rms_mm <= 1.0
    status = st.production(command="status")
    assert status.run_id == rep.run_id and status.state == "completed"
    assert status.speedup == plan.speedup and status.cycles_done == 2
    # a requested speed the uniform law cannot reach but the time-optimal one can: reached
    uni = st.production(skill="eight", scaling="uniform")
    _finished(events, uni.run_id)
    (uplan,) = _of(events, uni.run_id, "planned")
    assert uplan.speedup is not None and 2.0 <= uplan.speedup < plan.speedup
    assert "velocity" in uplan.binding
    speed = round(0.5 * (uplan.speedup + plan.speedup), 2)
    asked = st.production(skill="eight", speed=speed)
    assert _finished(events, asked.run_id).state == "completed"
    (aplan,) = _of(events, asked.run_id, "planned")
    assert aplan.speedup == pytest.approx(speed) and aplan.scaling == "optimal"
    too_fast = st.production(skill="eight", speed=min(10.0, plan.speedup * 1.5))
    refused = _finished(events, too_fast.run_id)
    assert refused.state == "failed" and refused.code == m.ErrorCode.INVALID_REQUEST
    assert "cannot be reached" in refused.message and "binds" in refused.message


def test_wrong_production_requests(st: Stack) -> None:
    with pytest.raises(RemoteError, match="no skill named 'nope'"):
        st.production(skill="nope")
    with pytest.raises(RemoteError, match="no version 9"):
        st.production(skill="eight", version=9)
    replies = st.session.get(keys.PRODUCTION_COMMAND, payload=b'{"command": "run"}', timeout=5)
    err = next(iter(replies)).err
    assert err is not None and b"skill" in err.payload.to_bytes()


@pytest.mark.slow  # timed against planning; in-process: test_executor_logic
def test_a_halt_right_after_run_cancels_it_before_the_robot_moves(
    st: Stack, events: Collector
) -> None:
    # a long skill, so that planning it (fetching 150 s at 500 Hz, re-timing it, checking
    # it with the robot) outlasts a halt's round trip: the 20 s eight planned before the
    # halt landed on an idle machine
    long = eight_demo(EightSpec(duration_s=150.0, rate_hz=500.0))
    st.learning(m.LearnRequest(skill="long-eight",
                               demonstration=m.TrajectoryMsg.from_trajectory(long)))  # fmt: skip
    states = Collector(st.session, keys.ROBOT_STATE, m.RobotState)
    try:
        rep = st.production(skill="long-eight", cycles=3)
        halt = st.production(command="halt")
        print(f"halt right after run: {halt.state}, {halt.message!r}")
        assert halt.halted and halt.state == "cancelled"
        assert "cancelled while planning" in halt.message
        done = _finished(events, rep.run_id)
        assert done.state == "cancelled"
        # the run's thread ends when its planning does, and says so in the log
        deadline = time.monotonic() + WAIT_S
        while f"run {rep.run_id}: halted before it started" not in st.log("executor"):
            assert time.monotonic() < deadline, st.log("executor")
            time.sleep(0.05)
        assert not any(
            s.execution_id is not None and s.execution_id.startswith(rep.run_id or "-")
            for s in states.items
        ), "the cancelled run reached the robot"
        assert _of(events, rep.run_id, "planned") == []
    finally:
        states.close()


def test_halt_while_producing_by_query(st: Stack, events: Collector) -> None:
    states = Collector(st.session, keys.ROBOT_STATE, m.RobotState)
    try:
        rep = st.production(skill="eight", cycles=3)
        states.wait(
            lambda s: s.execution_id is not None and s.execution_id.startswith(rep.run_id or "-"),
            timeout=WAIT_S,
        )
    finally:
        states.close()
    t0 = time.monotonic()
    halt = st.production(command="halt")
    print(f"halt query answered in {(time.monotonic() - t0) * 1000:.1f} ms")
    assert halt.halted
    done = _finished(events, rep.run_id)
    assert done.state == "stopped"
    assert [e.status for e in _of(events, rep.run_id, "cycle")] == ["stopped"]


def test_halt_by_voice_with_the_learning_service_down(st: Stack, events: Collector) -> None:
    states = Collector(st.session, keys.ROBOT_STATE, m.RobotState)
    try:
        rep = st.production(skill="eight", cycles=3)
        st.kill("learning")
        n = len(states.items)
        states.wait(
            lambda s: s.execution_id is not None and s.execution_id.startswith(rep.run_id or "-"),
            start=n,
            timeout=WAIT_S,
        )
        st.say(m.VoiceCommand.HALT)
        assert _finished(events, rep.run_id).state == "stopped"
        # the halt ends the run in its first cycle, or (when the voice command reaches the
        # executor late on a loaded machine: seen in CI beside another suite) in a later one
        # or between two: never all 3 cycles, and no cycle after the stopped one
        cycles = [e.status for e in _of(events, rep.run_id, "cycle")]
        assert cycles.count("completed") < 3, cycles
        assert cycles in (
            ["completed"] * len(cycles),
            ["completed"] * (len(cycles) - 1) + ["stopped"],
        ), cycles
        n = len(states.items)
        states.wait(lambda s: s.execution_id is None, start=n)
        stop = request(st.session, keys.ROBOT_STOP, m.StopRequest(), m.StopReply)
        assert not stop.stopped  # nothing was moving any more
    finally:
        states.close()
