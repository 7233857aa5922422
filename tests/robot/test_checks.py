"""The robot layer's trajectory checks: what is refused, with which words, and the approach.

In process, no simulator: :func:`lap_common.robot.checks.check_path` is what robot-sim
(and any driver) runs on a request before it moves.
"""

from __future__ import annotations

import base64
import math

import numpy as np
import pytest

from lap_common.core.examples import EightSpec, eight_demo
from lap_common.robot import checks, kinematics
from lap_common.robot.checks import TrajectoryRejected, check_approach, check_path
from lap_common.robot.iiwa14 import (
    HOLDER_LENGTH_M,
    HOME_POSTURE,
    JOINT_SPEED,
    MAX_EXECUTION_S,
    MIN_REACH_M,
    SHOULDER,
    VELOCITY_MARGIN,
    WRIST_TO_FLANGE_M,
)
from lap_common.tools.reliability import fuzz

START = np.array([0.55, 0.0, 0.132])  # robot-sim's start: over the plate's centre


@pytest.fixture(scope="module")
def seed() -> np.ndarray:
    return kinematics.inverse_kinematics(START, HOME_POSTURE)


def _eight(duration_s: float = 20.0, rate_hz: float = 500.0) -> tuple[np.ndarray, np.ndarray]:
    d = eight_demo(EightSpec(duration_s=duration_s, rate_hz=rate_hz))
    return d.t, d.y


def _arrays(doc: dict[str, dict[str, object]]) -> tuple[np.ndarray, np.ndarray]:
    def dec(a: dict[str, object]) -> np.ndarray:
        raw = base64.b64decode(str(a["data"]))
        return np.frombuffer(raw, "<f8").reshape([int(v) for v in a["shape"]])  # type: ignore[attr-defined]

    return dec(doc["t"]), dec(doc["y"])


def test_the_eight_passes_with_its_joint_path(seed: np.ndarray) -> None:
    t, y = _eight()
    got = check_path(t + 3.0, y, 2.0, seed)
    np.testing.assert_allclose(got.t, t / 2.0)
    assert got.y is not None and got.q.shape == (t.size, 7)
    x, _ = kinematics.forward_kinematics(got.q)
    assert np.linalg.norm(x - y, axis=1).max() < 1e-6
    speed = np.abs(np.diff(got.q, axis=0)) / np.diff(got.t)[:, None]
    assert (speed <= JOINT_SPEED * VELOCITY_MARGIN).all()


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ("shape", r"expected t \(n,\) and y \(n, 3\)"),
        ("one sample", "too short: 1 samples"),
        ("nan", "NaN or infinite"),
        ("speed scale", r"speed scale must be in \(0, 10\]"),
        ("backwards", "time does not increase at sample 100"),
        ("short", "too short: 0.0"),
        ("long", "too long"),
        ("far", r"point 500 \(1.500, 0.000, 0.100\) m at 1.000 s is outside the reachable"),
        ("below", "outside the reachable workspace"),
        ("shoulder", "outside the reachable workspace"),
        ("fast", "would move at"),
    ],
)
def test_refusals_name_the_problem(seed: np.ndarray, change: str, words: str) -> None:
    t, y = _eight(10.0, 500.0)
    t, y = t.copy(), y.copy()
    scale = 1.0
    if change == "shape":
        y = y[:, :2]
    elif change == "one sample":
        t, y = t[:1], y[:1]
    elif change == "nan":
        y[10, 1] = np.nan
    elif change == "speed scale":
        scale = 11.0
    elif change == "backwards":
        t[100] = t[99]
    elif change == "short":
        t = t * 1e-3
    elif change == "long":
        t = t * (MAX_EXECUTION_S + 1.0) / t[-1]
    elif change == "far":
        y[500] = [1.5, 0.0, 0.1]
    elif change == "below":
        y[:, 2] -= 0.5
    elif change == "shoulder":
        y[40] = [0.0, 0.0, 0.2]
    elif change == "fast":
        scale = 4.0
    with pytest.raises(TrajectoryRejected, match=words):
        check_path(t, y, scale, seed)


def test_the_longest_work_cycle_is_accepted_and_no_longer(seed: np.ndarray) -> None:
    """300 s of eights at 100 Hz (30 001 samples, 15 laps) pass; the same a little
    slower is refused as too long, before any IK."""
    t, y = _eight(20.0, 100.0)
    laps = 15
    tt = np.concatenate([t[:-1] + 20.0 * k for k in range(laps)] + [[20.0 * laps]])
    yy = np.vstack([y[:-1]] * laps + [y[-1:]])
    assert tt[-1] == MAX_EXECUTION_S
    got = check_path(tt, yy, 1.0, seed)
    assert got.q.shape == (tt.size, 7)
    with pytest.raises(TrajectoryRejected, match="at most 300 s"):
        check_path(tt, yy, 0.999, seed)


def test_a_joint_at_its_range_is_refused(seed: np.ndarray) -> None:
    """Around the base to 175 degrees: A1 would pass its ±170 degrees (the IK follows the
    branch it is on, it does not jump to the other side)."""
    a = np.linspace(0.0, np.radians(175.0), 3001)
    y = np.column_stack([0.55 * np.cos(a), 0.55 * np.sin(a), np.full_like(a, 0.132)])
    t = np.linspace(0.0, 60.0, a.size)
    with pytest.raises(TrajectoryRejected, match=r"joint A1 would reach its range \(±170°\)"):
        check_path(t, y, 1.0, seed)
    check_path(t[:2000], y[:2000], 1.0, seed)  # to 117 degrees: fine


def test_a_wiggle_between_samples_is_refused_on_the_samples(seed: np.ndarray) -> None:
    """A 2 cm zig-zag at 100 Hz on a slow line: every 20 ms it looks still; every sample is
    checked, so the samples' own speeds are found."""
    t, y = _arrays(fuzz._wiggle())
    with pytest.raises(TrajectoryRejected, match="would move at"):
        check_path(t, y, 1.0, seed)
    check_path(t[::20], y[::20], 1.0, seed)  # what a 20 ms decimation would have seen


def test_a_speed_refusal_says_which_joint_when_and_how_fast(seed: np.ndarray) -> None:
    t, y = _eight(10.0, 500.0)
    with pytest.raises(TrajectoryRejected) as err:
        check_path(t, y, 4.0, seed)
    msg = str(err.value)
    assert msg.startswith("joint A") and "°/s at " in msg and "over 90% of its limit" in msg
    assert msg.endswith("slow the trajectory down")


def test_the_approach_through_the_base_is_refused(seed: np.ndarray) -> None:
    t = np.linspace(0.0, 5.0, 251)
    y = np.column_stack([np.full_like(t, -0.5), np.zeros_like(t), np.full_like(t, 0.15)])
    with pytest.raises(TrajectoryRejected, match=r"approach from the tool .* passes outside"):
        check_path(t, y, 1.0, seed)
    got = check_path(t, y, 1.0, seed, approach=False)  # as a path of its own, it is fine
    assert np.linalg.norm(kinematics.forward_kinematics(got.q)[0] - y, axis=1).max() < 1e-6
    with pytest.raises(TrajectoryRejected, match=r"point .* outside the reachable workspace"):
        check_path(*_arrays(fuzz._through_base()), 1.0, seed)


def _sampled_approach_enters(here: np.ndarray, first: np.ndarray) -> tuple[bool, float]:
    """The old sampled check (every 1 mm here): does the wrist enter the base ball? And how
    close does it come to the ball's surface (m, for borderline cases)."""
    n = max(2, int(np.ceil(np.linalg.norm(first - here) / 0.001)) + 1)
    line = here + np.linspace(0.0, 1.0, n)[:, None] * (first - here)
    wrist = line + np.array([0.0, 0.0, HOLDER_LENGTH_M + WRIST_TO_FLANGE_M])
    dist = np.linalg.norm(wrist - SHOULDER, axis=1)
    inside = dist < MIN_REACH_M
    entering = bool((inside & (np.cumsum(~inside) > 0)).any())
    return entering, abs(float(dist.min()) - MIN_REACH_M)


def test_the_closed_form_approach_agrees_with_sampling_the_line() -> None:
    rng = np.random.default_rng(3)
    seen = {True: 0, False: 0}
    for _ in range(3000):
        here = rng.uniform([-0.7, -0.7, 0.0], [0.7, 0.7, 0.5])
        first = rng.uniform([-0.7, -0.7, 0.0], [0.7, 0.7, 0.5])
        if checks.outside_workspace(first[None]) is not None:
            with pytest.raises(TrajectoryRejected, match=r"first point .* outside the reachable"):
                check_approach(here, first)
            continue
        entering, margin = _sampled_approach_enters(here, first)
        if margin < 2e-3:
            continue  # grazing the ball: sampling decides by where its samples fall
        if entering:
            with pytest.raises(TrajectoryRejected, match="through the robot's base"):
                check_approach(here, first)
        else:
            check_approach(here, first)
        seen[entering] += 1
    assert min(seen.values()) > 50  # both kinds were met


def test_the_approach_may_leave_the_base_column_not_enter_it() -> None:
    up = np.array([0.0, 0.0, HOLDER_LENGTH_M + WRIST_TO_FLANGE_M])
    inside = SHOULDER - up + np.array([0.05, 0.0, 0.0])  # wrist 5 cm from the shoulder
    check_approach(inside, np.array([0.55, 0.0, 0.132]))  # leaving: fine
    check_approach(START, START + np.array([1e-5, 0.0, 0.0]))  # already there: no approach
    with pytest.raises(TrajectoryRejected, match=r"through the robot's base at \(0.\d+"):
        check_approach(START, np.array([-0.45, 0.05, 0.132]))
    with pytest.raises(TrajectoryRejected, match="NaN"):
        check_approach(START, np.array([math.nan, 0.0, 0.1]))


def test_a_bad_seed_is_refused(seed: np.ndarray) -> None:
    t, y = _eight(10.0, 100.0)
    with pytest.raises(TrajectoryRejected, match="7 finite angles"):
        check_path(t, y, 1.0, np.full(7, np.nan))
