"""The paths of the S1/S2 scenarios (lap_common/tools/reliability/motion.py) are the
reported attacks': checked in-process (the scenarios themselves run in `lap bench
reliability` against a live robot-sim)."""

from __future__ import annotations

import numpy as np

from lap_common.bus import messages as m
from lap_common.core.trajectory import Trajectory
from lap_common.tools.reliability import motion


def test_the_arc_goes_from_0_to_150_degrees_around_the_base_in_5_s() -> None:
    t, y = motion.arc_path(0.55, 0.132, 0.0, 150.0, 5.0)
    assert t[0] == 0.0 and abs(t[-1] - 5.0) < 1e-9
    np.testing.assert_allclose(np.hypot(y[:, 0], y[:, 1]), 0.55, atol=1e-12)
    np.testing.assert_allclose(y[:, 2], 0.132)
    angles = np.degrees(np.arctan2(y[:, 1], y[:, 0]))
    assert abs(angles[0]) < 1e-9 and abs(angles[-1] - 150.0) < 1e-9
    assert np.all(np.diff(angles) >= -1e-12)  # one way round, at rest at both ends
    np.testing.assert_allclose(y[-1], (-0.476, 0.275, 0.132), atol=1e-3)  # the report's point
    m.TrajectoryMsg.from_trajectory(Trajectory(t, y))  # a valid message


def test_the_long_paths_start_where_asked_and_last_as_long() -> None:
    start = (0.55, 0.0, 0.132)
    t, y = motion.circle_path(start, 150.0)
    assert t.size == 150 * int(motion.RATE_HZ)
    np.testing.assert_allclose(y[0], start, atol=1e-12)
    assert abs(t[-1] - 150.0) < 0.01
    assert np.abs(y - np.asarray(start)).max() <= 0.06 + 1e-12  # a 3 cm circle
    m.TrajectoryMsg.from_trajectory(Trajectory(t, y))
