"""The commanders' watch on a robot's state stream (lap_common.robot.silence), pure."""

from __future__ import annotations

import pytest

from lap_common.robot.silence import check_limit, overslept, robot_silence


def test_robot_silence_counts_from_the_later_of_the_motion_and_its_last_state() -> None:
    assert robot_silence(10.0, None, 14.9, 5.0) is None  # no state yet, 4.9 s into it
    assert robot_silence(10.0, None, 15.5, 5.0) == pytest.approx(5.5)
    assert robot_silence(10.0, 3.0, 14.0, 5.0) is None  # silence before it: not counted
    assert robot_silence(10.0, 12.0, 16.9, 5.0) is None
    assert robot_silence(10.0, 12.0, 17.5, 5.0) == pytest.approx(5.5)


def test_a_watch_that_overslept_is_told_so() -> None:
    assert not overslept(10.0, 10.3, 0.25) and overslept(10.0, 11.2, 0.25)
    assert not overslept(10.0, 11.9, 0.5) and overslept(10.0, 12.1, 0.5)  # 4 periods


def test_a_silence_limit_must_be_positive() -> None:
    assert check_limit(None) is None and check_limit(0.5) == 0.5
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="robot_silence_s must be > 0"):
            check_limit(bad)
