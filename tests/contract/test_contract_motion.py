"""The driver contract: one owner of motion, stop, owner death, free-drive
(docs/robot-driver.md)."""

from __future__ import annotations

import itertools
import os
import re
import signal
import time
from collections.abc import Callable

import numpy as np
import pytest

from lap_common.bus import messages as m
from tests.contract.driver import (
    HOLD_DRIFT_M,
    HOLD_SPEED_M_S,
    OWNER_A,
    OWNER_B,
    PATIENCE_S,
    STOP_HOLD_S,
    Driver,
    OwnerProcess,
    eight,
    msg,
    position,
    progress_rate,
    speed,
)


def _slowdown(motion: list[m.RobotState], sent: int) -> tuple[float, float | None, int]:
    """How one motion was brought to rest, from its states (in order) and the index of the
    first of them received after the stop (or the pre-emption) was sent.

    Returns (robot time its path's clock had begun to slow down, robot time it was not yet
    at rest or None if its states end before, states in between): the clock slows down
    when the progress falls behind its rate before the stop, and is at rest when the
    progress no longer advances. Each bound is taken on the side that makes the
    deceleration look shorter, so that a state the stream dropped never fails a driver.
    """
    rates = [progress_rate(a, b) for a, b in itertools.pairwise(motion[max(0, sent - 40) : sent])]
    nominal = float(np.median(rates))
    assert nominal > 0, "the motion did not advance before the stop"
    began, rest, between = None, None, 0
    for a, b in itertools.pairwise(motion[sent - 1 :]):
        r = progress_rate(a, b) / nominal
        if began is None and r < 0.95:
            began = b.sim_time_s
        elif began is not None:
            if r <= 0.05:
                rest = a.sim_time_s
                break
            between += 1
    assert began is not None, "the motion never slowed down"
    return began, rest, between


def _first_after(motion: list[m.RobotState], state: m.RobotState) -> int:
    """Index of the first state of ``motion`` from ``state`` on (len if none)."""
    return next((i for i, s in enumerate(motion) if s.seq >= state.seq), len(motion))


def _assert_holds(driver: Driver, duration_s: float = 1.0) -> None:
    """The arm stays within HOLD_DRIFT_M for ``duration_s`` of robot time."""
    start = len(driver.states)
    driver.states.wait_robot_time(duration_s)
    pts = np.array([s.ee_position for s in driver.states.since(start)])
    far = int(np.argmax(np.linalg.norm(pts - pts[0], axis=1)))
    drift = pts[far] - pts[0]
    assert np.linalg.norm(drift) < HOLD_DRIFT_M, (
        f"the arm drifted {np.linalg.norm(drift) * 1e3:.2f} mm in {duration_s:g} s "
        f"(by {np.round(drift * 1e3, 2).tolist()} mm, from {np.round(pts[0], 4).tolist()} m)"
    )


def test_stop_brings_the_arm_to_a_hold_within_100_ms_and_reports_it(
    driver: Driver, measure: Callable[[str, float], None]
) -> None:
    start = len(driver.states)
    path = msg(eight(20.0))  # the contract's reference: a 20 s path at 500 Hz
    t0 = time.monotonic()
    driver.execute("stop-me", path, OWNER_A)
    measure("execute_20s_reply_ms", round((time.monotonic() - t0) * 1e3, 1))
    driver.running("stop-me", 0.3)
    sent = len(driver.states)
    t0 = time.monotonic()
    reply = driver.stop("contract: stop during motion")
    measure("stop_reply_ms", round((time.monotonic() - t0) * 1e3, 1))
    assert reply.stopped
    assert reply.execution_id == "stop-me"
    assert reply.cancelled == ()
    result = driver.results.wait("stop-me")
    assert result.status == "stopped"
    assert result.executed is not None and result.executed.trajectory.duration_s > 1.0
    driver.states.wait(lambda s: s.execution_id is None, what="after the stop")
    _assert_holds(driver)
    states = driver.states.since(start)
    motion = [s for s in states if s.execution_id == "stop-me"]
    began, rest, _ = _slowdown(motion, _first_after(motion, states[sent - start]))
    # the arm (not only its reference) holds: it moved for the last time on the state
    # before the first still one after that
    k = next(i for i, s in enumerate(states) if s.sim_time_s >= began and speed(s) < HOLD_SPEED_M_S)
    held = max(states[k - 1].sim_time_s, began)
    measure("stop_hold_s", round(held - began, 4))
    # one state period of slack: the stream samples the motion
    period = float(np.median(np.diff([s.sim_time_s for s in states])))
    profile = [(round(s.sim_time_s - began, 3), round(s.progress, 5), round(speed(s), 4))
               for s in states if began <= s.sim_time_s <= held][::10]  # fmt: skip
    detail = (f"the path's clock slowed at {began:.3f} s and rested at {rest} s, the arm held "
              f"at {held:.3f} s; (t - slowed, progress, tool m/s): {profile[:30]}")  # fmt: skip
    assert rest is not None and rest - began <= STOP_HOLD_S + period, detail
    assert held - began <= STOP_HOLD_S + period, detail
    assert "contract: stop during motion" in result.message, result.message
    # nothing is left to stop
    again = driver.stop("contract: nothing runs")
    assert not again.stopped and again.execution_id is None and again.cancelled == ()


def test_an_execute_while_another_owner_s_motion_runs_is_busy_naming_it(driver: Driver) -> None:
    start = len(driver.states)
    driver.execute("busy-a", eight(20.0), OWNER_A)
    driver.running("busy-a", 0.05)
    path = msg(eight(10.0))
    for execution_id, owner, preempt in (
        ("busy-b", OWNER_B, False),
        ("busy-b-preempt", OWNER_B, True),  # only the running motion's owner may pre-empt
        ("busy-a-again", OWNER_A, False),  # its own owner too, unless it asks to pre-empt
    ):
        err = driver.refused(execution_id, path, owner, preempt=preempt)
        assert err.code == m.ErrorCode.BUSY, err
        assert "busy-a" in err.message and OWNER_A in err.message, err.message
    still = driver.states.latest()
    assert still.execution_id == "busy-a"
    assert driver.stop("contract: end of the busy test").execution_id == "busy-a"
    assert driver.results.wait("busy-a").status == "stopped"
    seen = {s.execution_id for s in driver.states.since(start)}
    assert seen <= {None, "busy-a"}, seen
    for refused in ("busy-b", "busy-b-preempt", "busy-a-again"):
        assert driver.results.get(refused) == []


def test_the_same_owner_may_pre_empt_its_own_motion(
    driver: Driver, measure: Callable[[str, float], None]
) -> None:
    # the deceleration is judged on the state stream, which drops samples under load (by
    # design: telemetry never waits); when every state of the first motion's deceleration
    # was lost (a gap in ``seq`` there), its shape was not observed: the scenario runs again
    # (found in CI beside another suite: "the motion never slowed down")
    for attempt in range(3):
        if _pre_empt_once(driver, measure, f"-{attempt}" if attempt else ""):
            return
    raise AssertionError("the state stream lost the deceleration in every one of 3 attempts")


def _pre_empt_once(driver: Driver, measure: Callable[[str, float], None], tag: str) -> bool:
    """One pre-emption; False when the stream lost the first motion's deceleration."""
    first_id, second_id = f"first{tag}", f"second{tag}"
    start = len(driver.states)
    driver.execute(first_id, eight(20.0), OWNER_A)
    driver.running(first_id, 0.2)
    sent = len(driver.states)
    # 40 s (5 s of wall time at the suite's rate): still running when the stop below lands
    # on a loaded machine (a 10 s one had completed, 1.25 s of wall time, at a load of 18)
    reply = driver.execute(second_id, eight(40.0), OWNER_A, preempt=True)
    assert reply.execution_id == second_id
    old = driver.results.wait(first_id)
    assert old.status == "stopped"
    assert re.search(r"pre-?empted", old.message) and second_id in old.message, old.message
    driver.running(second_id, 0.05)  # then the second runs (its completion would add nothing)
    assert driver.stop("contract: the second ran").execution_id == second_id
    assert driver.results.wait(second_id).status == "stopped"
    states = driver.states.since(start)
    ids = [s.execution_id for s in states if s.execution_id]
    # the first ran, then the second: never interleaved
    assert ids and ids[0] == first_id and ids[-1] == second_id
    assert ids.index(second_id) > len(ids) - 1 - ids[::-1].index(first_id)
    # the first was decelerated as a stop decelerates, not dropped at full speed: its
    # path's clock slowed down over several states, and came to rest within the stop's time
    first = [s for s in states if s.execution_id == first_id]
    at = _first_after(first, states[sent - start])
    after = states[sent - start :]
    to_second = next((i for i, st in enumerate(after) if st.execution_id == second_id), len(after))
    window = [st.seq for st in after[: to_second + 1]]  # the first's end, up to the second's
    lost = any(b - a > 1 for a, b in itertools.pairwise(window))
    if lost:
        try:
            began, rest, between = _slowdown(first, at)
        except AssertionError:
            return False
        if between < 3 or rest is None:
            return False
    began, rest, between = _slowdown(first, at)
    assert between >= 3 and rest is not None, "the first motion ended at full speed"
    measure("preempt_decel_s", round(rest - began, 4))
    period = float(np.median(np.diff([s.sim_time_s for s in states])))
    assert rest - began <= STOP_HOLD_S + period, f"decelerated over {rest - began:.3f} s"
    return True


def test_an_owner_without_a_liveliness_token_is_refused(driver: Driver) -> None:
    start = len(driver.states)
    err = driver.refused("orphan", eight(10.0), "contract-nobody")
    assert err.code == m.ErrorCode.INVALID_REQUEST, err
    assert "alive/contract-nobody" in err.message, err.message
    driver.states.wait_robot_time(0.2)
    assert all(s.execution_id != "orphan" for s in driver.states.since(start))
    assert driver.results.get("orphan") == []


def test_stop_cancels_a_motion_whose_check_is_still_running(driver: Driver) -> None:
    """A stop arrives while a long request is checked: it cancels it, and nothing moves."""
    path = _long_path()
    start = len(driver.states)
    before = driver.states.latest()
    reply = driver.send("long-check", path, OWNER_A)
    try:
        # stop until a stop finds the request accepted (it is sent, decoded, then checked)
        deadline = time.monotonic() + PATIENCE_S
        while True:
            stop = driver.stop("contract: stop during the check")
            if stop.stopped or reply.poll() is not None or time.monotonic() > deadline:
                break
            time.sleep(0.01)
        assert stop.stopped, f"no stop found the request accepted; it was answered {reply.poll()}"
        if stop.execution_id == "long-check" and not stop.cancelled:
            _missed(driver, "long-check")
        assert stop.cancelled == ("long-check",), stop
        assert stop.execution_id is None, stop
        answer = reply.wait()
        assert isinstance(answer, m.ErrorReply), answer
        assert re.search(r"cancel", answer.message), answer
        result = driver.results.wait("long-check")
        assert result.status == "cancelled"
        assert "contract: stop during the check" in result.message
        driver.states.wait_robot_time(0.5)
        assert all(s.execution_id != "long-check" for s in driver.states.since(start))
        after = driver.states.latest()
        assert np.linalg.norm(position(after) - position(before)) < 1e-3
    finally:
        driver.stop("contract: clean up after the long check")


def test_the_motion_of_an_owner_killed_with_sigkill_is_stopped(
    driver: Driver, owner_process: OwnerProcess
) -> None:
    name = owner_process.name
    driver.execute("doomed", eight(20.0), name)
    driver.running("doomed", 0.1)
    os.kill(owner_process.proc.pid, signal.SIGKILL)
    owner_process.proc.wait()
    result = driver.results.wait("doomed")
    assert result.status == "stopped"
    assert name in result.message and "went away" in result.message, result.message
    driver.states.wait(lambda s: s.execution_id is None, what="after the owner died")
    _assert_holds(driver)
    # and it may not start anything more
    err = driver.refused("doomed-again", eight(10.0), name)
    assert f"alive/{name}" in err.message


def test_free_drive_during_an_execution_stops_it_first_and_then_holds_still(
    driver: Driver,
) -> None:
    path = eight(20.0)
    driver.execute("to-free", path, OWNER_A)
    driver.running("to-free", 0.3)
    assert driver.mode(m.RobotMode.FREE_DRIVE).previous == m.RobotMode.POSITION
    result = driver.results.wait("to-free")
    assert result.status == "stopped"
    end = driver.states.wait(lambda s: s.execution_id is None, what="after free-drive")
    gap_mm = float(np.linalg.norm(position(end) - path.y[-1])) * 1e3
    driver.states.wait(lambda s: s.mode == m.RobotMode.FREE_DRIVE, what="in free-drive")
    driver.states.wait_robot_time(0.5)  # settled
    # nobody pushes: free-drive holds still (3 s of an idle driver are 3 s of wall time;
    # the 10 s holds after drawing and from idle are robot-sim's in-process tests)
    _assert_holds(driver, 3.0)
    assert re.search(r"free.drive", result.message), result.message
    mm = re.search(r"(\d+(?:\.\d+)?) mm", result.message)
    assert mm, f"the message does not say how far from the path's end: {result.message}"
    assert float(mm.group(1)) == pytest.approx(gap_mm, abs=5.0), result.message


def _long_path() -> m.TrajectoryMsg:
    """A long request, whose check takes a while: 150 s at 1 kHz (150,001 samples; robot-sim
    checks it in seconds, the contract allows it about 1.5 s)."""
    return msg(eight(150.0, rate_hz=1000.0))


def _missed(driver: Driver, what: str) -> None:
    """The driver checked the long request before the test could act on it: a fault of
    robot-sim (its check takes seconds), a skip for another driver (it may be faster)."""
    text = f"the driver started {what} before the test could act during its check"
    if not driver.external:
        raise AssertionError(text)
    pytest.skip(text)


def test_nothing_starts_whose_owner_was_killed_while_it_was_checked(
    driver: Driver, owner_process: OwnerProcess, measure: Callable[[str, float], None]
) -> None:
    """The owner dies after sending a long request: refused at its arrival (no token) or
    cancelled while it is checked (no result but ``cancelled``), and nothing moves."""
    name = owner_process.name
    path = _long_path()
    start = len(driver.states)
    before = driver.states.latest()
    reply = driver.send("orphaned", path, name)
    try:
        driver.states.wait_robot_time(1.0)  # the request arrives, and is being checked
        os.kill(owner_process.proc.pid, signal.SIGKILL)
        owner_process.proc.wait()
        answer = reply.wait()
        if isinstance(answer, m.ExecuteReply):  # it started: right only if its owner was alive
            n = len(driver.states)  # then, and its death must stop it (not 7.5 s later)
            driver.states.wait(lambda s: s.execution_id != "orphaned" or s.progress > 0.05,
                               start=n, what="of the orphaned motion ending")  # fmt: skip
            got = driver.results.get("orphaned")
            assert got and got[0].status == "stopped", "the motion of a killed owner runs on"
            _missed(driver, "orphaned")
        assert isinstance(answer, m.ErrorReply), answer
        reason = answer.message
        accepted = re.search(r"cancel", reason) is not None
        measure("orphan_was_accepted", float(accepted))
        if accepted:  # cancelled while it was checked, because its owner went away
            result = driver.results.wait("orphaned")
            assert result.status == "cancelled", result
            assert name in result.message and "went away" in result.message, result
        else:  # the owner was gone when it arrived
            assert f"alive/{name}" in reason, reason
            assert driver.results.get("orphaned") == []
        driver.states.wait_robot_time(0.5)
        assert all(s.execution_id != "orphaned" for s in driver.states.since(start))
        assert np.linalg.norm(position(driver.states.latest()) - position(before)) < 1e-3
    finally:
        driver.stop("contract: clean up after the orphaned request")
