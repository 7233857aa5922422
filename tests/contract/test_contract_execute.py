"""The driver contract: executing a trajectory, and refusing one (docs/robot-driver.md)."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable

import numpy as np
import pytest

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import RemoteError, request
from lap_common.core.trajectory import Trajectory
from tests.contract.driver import (
    MAX_EXECUTION_S,
    OWNER_A,
    Driver,
    eight,
    msg,
    position,
)


def test_the_eight_is_executed_and_reported_with_what_the_robot_did(
    driver: Driver, measure: Callable[[str, float], None]
) -> None:
    path = eight(10.0)
    traj = msg(path)
    t0 = time.monotonic()
    reply = driver.execute("eight-1", traj, OWNER_A)
    measure("execute_10s_reply_ms", round((time.monotonic() - t0) * 1e3, 1))
    assert reply.execution_id == "eight-1"
    assert reply.result_key == keys.robot_execution("eight-1")
    # the path's 10 s, plus the approach to its first point
    assert path.duration_s <= reply.expected_duration_s < path.duration_s + 30.0
    result = driver.results.wait("eight-1")
    assert result.execution_id == "eight-1"
    assert result.status == "completed", result.message
    assert result.executed is not None
    done = result.executed.trajectory
    assert done.dims == 3
    assert done.t[0] == 0.0
    assert done.duration_s == pytest.approx(path.duration_s, abs=0.05)
    rate_hz = 1.0 / np.median(np.diff(done.t))
    assert rate_hz >= 100.0
    planned = np.column_stack([np.interp(done.t, path.t, path.y[:, j]) for j in range(3)])
    rms_m = float(np.sqrt(np.mean(np.sum((done.y - planned) ** 2, axis=1))))
    measure("tracking_rms_mm", round(rms_m * 1e3, 3))
    assert rms_m < 2e-3, f"tracking RMS {rms_m * 1e3:.2f} mm"
    assert len(driver.results.get("eight-1")) == 1  # one result per execution
    end = driver.states.wait(lambda s: s.execution_id is None, what="after the eight")
    assert np.linalg.norm(position(end) - path.y[-1]) < 2e-3


def _hold(at: np.ndarray, duration_s: float, rate_hz: float = 50.0) -> Trajectory:
    t = np.linspace(0.0, duration_s, round(duration_s * rate_hz) + 1)
    return Trajectory(t, np.tile(np.asarray(at, dtype=float), (t.size, 1)))


def _bad_paths() -> dict[str, tuple[m.TrajectoryMsg, dict[str, object], str]]:
    """name -> (trajectory, extra ExecuteRequest fields, what the refusal must name)."""
    base = eight(10.0, rate_hz=100.0)
    far = base.y.copy()
    far[300] = [1.4, 0.0, 0.2]
    ang = np.radians(np.linspace(0.0, 175.0, 401))
    arc = np.column_stack([0.55 * np.cos(ang), 0.55 * np.sin(ang), np.full(ang.size, 0.1)])
    return {
        "outside the workspace": (msg(Trajectory(base.t, far)), {}, r"workspace"),
        "below the table": (msg(_hold([0.55, 0.0, -0.05], 2.0)), {}, r"workspace"),
        "too fast": (msg(base), {"speed_scale": 4.0}, r"A\d.*(speed|move at|limit)"),
        "beyond a joint range": (
            msg(Trajectory(np.linspace(0.0, 20.0, ang.size), arc)), {},
            r"A\d|joint|range|cannot be followed",
        ),
        "through the base": (msg(_hold([-0.2, -0.2, 0.1], 2.0)), {}, r"base"),
        "2-D": (msg(Trajectory(base.t, base.y[:, :2])), {}, r"\(n, 3\)|3-D|3 columns|three"),
        "longer than a work cycle": (
            msg(_hold(base.y[0], MAX_EXECUTION_S + 1.0, rate_hz=10.0)), {},
            rf"{MAX_EXECUTION_S:.0f}",
        ),
        "in free-drive": (msg(base), {"mode": m.RobotMode.FREE_DRIVE}, r"free.drive"),
    }  # fmt: skip


BAD = _bad_paths()


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_trajectory_is_refused_naming_the_problem_before_any_motion(
    driver: Driver, case: str
) -> None:
    traj, extra, names = BAD[case]
    before = driver.states.latest()
    start = len(driver.states)
    execution_id = "bad-" + case.replace(" ", "-")
    err = driver.refused(execution_id, traj, OWNER_A, **extra)
    assert err.code == m.ErrorCode.INVALID_REQUEST, err
    assert err.key == keys.ROBOT_EXECUTE
    assert err.field in (None, "trajectory", "mode", "speed_scale"), err
    assert err.message and re.search(names, err.message), err.message
    # no motion: nothing ran under that id, the arm stayed where it was, no result
    after = driver.states.wait_robot_time(0.2)
    seen = {s.execution_id for s in driver.states.since(start)}
    assert execution_id not in seen
    assert np.linalg.norm(position(after) - position(before)) < 1e-3
    assert driver.results.get(execution_id) == []


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        (b'{"schema_version": 1, "execution_id": "x"}', "trajectory"),
        (b"\x00\xffgarbage", None),
    ],
)
def test_a_malformed_execute_is_refused_as_invalid_payload(
    driver: Driver, payload: bytes, field: str | None
) -> None:
    with pytest.raises(RemoteError) as err:
        request(driver.session, keys.ROBOT_EXECUTE, payload, m.ExecuteReply, timeout=60)
    assert err.value.reply.code == m.ErrorCode.INVALID_PAYLOAD
    if field is not None:
        assert err.value.reply.field == field


def test_an_execute_without_an_owner_is_refused_by_the_schema(driver: Driver) -> None:
    body = m.ExecuteRequest(execution_id="no-owner", trajectory=msg(eight(10.0)), owner="x")
    raw = body.model_dump_json(exclude={"owner"}).encode()
    with pytest.raises(RemoteError) as err:
        request(driver.session, keys.ROBOT_EXECUTE, raw, m.ExecuteReply, timeout=60)
    assert err.value.reply.code == m.ErrorCode.INVALID_PAYLOAD
    assert err.value.reply.field == "owner"


def test_more_samples_than_a_request_may_carry_are_refused_naming_the_limit(
    driver: Driver,
) -> None:
    n = m.MAX_SAMPLES + 1
    t = np.arange(n) / 2000.0
    y = np.tile([0.55, 0.0, 0.1], (n, 1))
    traj = {"t": m.Float64Array.encode(t).model_dump(), "y": m.Float64Array.encode(y).model_dump()}
    body = {"schema_version": 1, "execution_id": "huge", "owner": OWNER_A, "trajectory": traj}
    with pytest.raises(RemoteError) as err:
        request(driver.session, keys.ROBOT_EXECUTE, json.dumps(body).encode(), m.ExecuteReply,
                timeout=60)  # fmt: skip
    assert err.value.reply.code == m.ErrorCode.INVALID_PAYLOAD
    assert str(m.MAX_SAMPLES) in err.value.reply.message
