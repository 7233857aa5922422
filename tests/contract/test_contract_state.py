"""The driver contract: the state stream and the control modes (docs/robot-driver.md)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import RemoteError, request
from lap_common.robot.iiwa14 import JOINT_RANGE, JOINT_SPEED, JOINT_TORQUE, implausible_state
from tests.contract.driver import (
    OWNER_A,
    STATE_RATE_MIN_HZ,
    Driver,
    eight,
    position,
)


def _plausible(s: m.RobotState) -> None:
    q = np.array(s.q)
    assert (np.abs(q) <= JOINT_RANGE).all(), f"q {q} rad outside the joint ranges"
    assert implausible_state(q, position(s)) is None
    # rad/s and N·m, not °/s or N·cm: within the datasheet's speeds and torques
    assert (np.abs(s.dq) <= JOINT_SPEED * 1.05).all(), f"dq {s.dq} rad/s beyond the limits"
    assert (np.abs(s.tau) <= JOINT_TORQUE * 1.1).all(), f"tau {s.tau} N·m beyond the limits"
    assert np.linalg.norm(s.ee_velocity) < 2.0, f"tool at {s.ee_velocity} m/s"
    assert np.linalg.norm(s.ee_orientation) == pytest.approx(1.0, abs=1e-3)


def test_the_state_stream_is_fast_ordered_and_in_si_units(
    driver: Driver, measure: Callable[[str, float], None]
) -> None:
    start = len(driver.states)
    driver.states.wait_robot_time(2.0)
    got = driver.states.since(start)
    assert len(got) >= 50
    seq = np.array([s.seq for s in got])
    sim_t = np.array([s.sim_time_s for s in got])
    stamp = np.array([s.stamp_s for s in got])
    assert (np.diff(seq) > 0).all(), "seq must increase strictly"
    assert (np.diff(sim_t) > 0).all(), "sim_time_s must increase strictly"
    assert (np.diff(stamp) >= 0).all(), "stamp_s must not go back"
    # the rate the driver publishes at, on its own clock (a lost sample is a seq gap)
    rate_hz = (seq[-1] - seq[0]) / (sim_t[-1] - sim_t[0])
    assert rate_hz >= STATE_RATE_MIN_HZ, f"state at {rate_hz:.0f} Hz of robot time"
    # telemetry may drop under congestion (robot-sim --fast publishes 250 Hz of its clock,
    # many times that of the wall clock): how much arrived is reported, not bounded
    measure("state_received_fraction", round((len(got) - 1) / (seq[-1] - seq[0]), 3))
    for s in got:
        _plausible(s)
        assert s.execution_id is None and s.progress == 0.0  # idle
        assert s.mode == m.RobotMode.POSITION
    # idle in position mode: the arm holds still
    span = np.ptp(np.array([s.ee_position for s in got]), axis=0)
    assert span.max() < 1e-3, f"the idle arm moved {span} m"


def test_execution_id_and_progress_are_streamed_while_executing(driver: Driver) -> None:
    path = eight(10.0)
    start = len(driver.states)
    reply = driver.execute("state-eight", path, OWNER_A)
    result = driver.results.wait("state-eight")
    assert result.status == "completed", result.message
    # the result (another key, reliable) may overtake the motion's last states (dropped
    # first under congestion): wait for the stream to show the motion over
    first = driver.states.wait(lambda s: s.execution_id == "state-eight", start=start,
                               what="of the motion")  # fmt: skip
    i0 = start + driver.states.since(start).index(first)
    done = driver.states.wait(lambda s: s.execution_id is None, start=i0, what="after the motion")
    assert done.progress == 0.0
    states = driver.states.since(start)
    got = [s for s in states if s.execution_id == "state-eight"]
    assert len(got) > 100
    p = np.array([s.progress for s in got])
    t = np.array([s.sim_time_s for s in got])
    assert (np.diff(p) >= 0).all(), "progress must not go back"
    assert p[0] < 0.05, p[0]  # 0 while the robot approaches the path's first point
    # the fraction of the path done: at speed 1 in position mode it grows at 1 / 10 s
    moving = (p > 0.05) & (p < 0.95)
    slope = np.polyfit(t[moving], p[moving], 1)[0]
    assert slope == pytest.approx(1.0 / path.duration_s, rel=0.02), slope
    for s in got:
        _plausible(s)
    # the motion took as long as the reply said it would, on the robot's clock: between
    # the span of its states and that of the states around them (the stream may drop)
    i, k = states.index(got[0]), states.index(got[-1])
    shortest = got[-1].sim_time_s - got[0].sim_time_s
    longest = states[min(k + 1, len(states) - 1)].sim_time_s - states[max(i - 1, 0)].sim_time_s
    assert shortest - 0.1 <= reply.expected_duration_s <= longest + 0.1, (shortest, longest)
    # up to 1 at the end (when the stream lost none of the motion's last states)
    if k + 1 < len(states) and states[k + 1].seq == got[-1].seq + 1:
        assert p[-1] >= 0.99, p[-1]


def test_mode_switches_are_answered_and_streamed(driver: Driver) -> None:
    assert driver.mode(m.RobotMode.IMPEDANCE).previous == m.RobotMode.POSITION
    n = len(driver.states)
    driver.states.wait(lambda s: s.mode == m.RobotMode.IMPEDANCE, start=n, what="in impedance")
    stiff = m.Stiffness(translational=(500.0, 500.0, 500.0), rotational=(50.0, 50.0, 50.0))
    assert driver.mode(m.RobotMode.IMPEDANCE, stiffness=stiff).previous == m.RobotMode.IMPEDANCE
    assert driver.mode(m.RobotMode.FREE_DRIVE).previous == m.RobotMode.IMPEDANCE
    n = len(driver.states)
    driver.states.wait(lambda s: s.mode == m.RobotMode.FREE_DRIVE, start=n, what="free-drive")
    assert driver.mode(m.RobotMode.POSITION).previous == m.RobotMode.FREE_DRIVE
    n = len(driver.states)
    driver.states.wait(lambda s: s.mode == m.RobotMode.POSITION, start=n, what="in position")


def test_bad_mode_requests_are_refused_naming_the_field(driver: Driver) -> None:
    stiff = m.Stiffness(translational=(500.0, 500.0, 500.0), rotational=(50.0, 50.0, 50.0))
    with pytest.raises(RemoteError) as err:
        driver.mode(m.RobotMode.POSITION, stiffness=stiff)
    assert err.value.reply.code == m.ErrorCode.INVALID_REQUEST
    assert err.value.reply.field == "stiffness"
    with pytest.raises(RemoteError) as err:
        request(driver.session, keys.ROBOT_MODE, b'{"schema_version": 1, "mode": "turbo"}',
                m.ModeReply)  # fmt: skip
    assert err.value.reply.code == m.ErrorCode.INVALID_PAYLOAD
    assert err.value.reply.field == "mode"
    assert driver.states.latest().mode == m.RobotMode.POSITION


def test_impedance_during_an_execution_keeps_it_running_and_flags_the_samples(
    driver: Driver,
) -> None:
    driver.execute("state-imp", eight(10.0), OWNER_A)
    driver.running("state-imp", 0.3)
    driver.mode(m.RobotMode.IMPEDANCE)
    # a fifth of the path in impedance mode, however late the switch landed (the request
    # takes wall time, which is more of a fast driver's time)
    now = driver.states.latest()
    driver.running("state-imp", min(0.9, max(0.5, now.progress + 0.2)))
    driver.mode(m.RobotMode.POSITION)
    result = driver.results.wait("state-imp")
    assert result.status == "completed", result.message
    assert result.executed is not None
    flags = result.executed.trajectory.impedance
    assert flags is not None and 0.05 < flags.mean() < 0.9
