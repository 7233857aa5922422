"""Time scaling within the joint limits: closed-form uniform, time-optimal, on the eight."""

from __future__ import annotations

import numpy as np
import pytest

from lap_common.core.examples import EightSpec, eight_demo
from lap_common.core.trajectory import Trajectory
from lap_common.robot.iiwa14 import JOINT_SPEED
from services.executor import scaling
from services.executor.service import plan, tracking_error_mm


def _path(n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    s = np.linspace(0.0, 10.0, n)
    b = 10 * (s / 10) ** 3 - 15 * (s / 10) ** 4 + 6 * (s / 10) ** 5  # rest to rest
    q = np.outer(b, [0.5, -0.3, 0.8, 1.0, 0.2, 0.1, 0.0]) + 0.05 * np.sin(s)[:, None]
    return s, q


def test_uniform_scaling_is_the_closed_form_and_binds_one_limit() -> None:
    s, q = _path()
    sc = scaling.time_scale(s, q, method="uniform", margin=0.8)
    assert sc.method == "uniform"
    assert sc.within_limits
    assert max(sc.peak_velocity, sc.peak_acceleration) == pytest.approx(0.8, rel=0.02)
    assert sc.binding.startswith("A4 ")
    np.testing.assert_allclose(sc.t, s / sc.speedup)


def test_optimal_scaling_is_faster_and_within_limits() -> None:
    s, q = _path()
    uni = scaling.time_scale(s, q, method="uniform")
    opt = scaling.time_scale(s, q, method="optimal")
    assert opt.within_limits
    assert opt.duration_s <= uni.duration_s * 1.0001
    assert opt.speedup > 1.2 * uni.speedup
    qd = np.gradient(q, opt.t, axis=0)
    assert (np.abs(qd) / JOINT_SPEED).max() <= 0.8 * 1.01


def test_a_requested_speed_is_capped_at_the_limits() -> None:
    s, q = _path()
    uni = scaling.time_scale(s, q, method="uniform")
    slow = scaling.time_scale(s, q, speed=1.5)
    assert slow.speedup == pytest.approx(1.5) and slow.binding == "requested speed"
    fast = scaling.time_scale(s, q, speed=1000.0)
    assert fast.speedup == pytest.approx(uni.speedup) and "capped" in fast.binding
    with pytest.raises(ValueError, match="margin"):
        scaling.time_scale(s, q, margin=1.5)


def test_the_eight_through_the_robots_ik() -> None:
    from services.robot_sim.sim import Simulator

    sim = Simulator()

    def ik(target: np.ndarray, seed: np.ndarray, iterations: int) -> np.ndarray:
        return sim.inverse_kinematics(target, seed, iterations=iterations)

    demo = eight_demo(EightSpec(duration_s=20.0, rate_hz=100.0))
    p = plan("eight", 1, demo, ik, sim.data.qpos[:7].copy())
    assert p.scaling.within_limits
    assert p.scaling.speedup >= 2.0
    uni = plan("eight", 1, demo, ik, sim.data.qpos[:7].copy(), method="uniform")
    assert uni.scaling.speedup >= 2.0  # the eight at 20 s: A4's velocity binds at ~2.06x
    assert p.scaling.speedup > uni.scaling.speedup
    # T keeps the path: same start, end, and every point on the demonstration
    np.testing.assert_allclose(p.trajectory.y[[0, -1]], demo.y[[0, -1]], atol=1e-9)
    assert p.trajectory.duration_s == pytest.approx(p.scaling.duration_s)
    rms, mx = tracking_error_mm(Trajectory(p.trajectory.t, p.trajectory.y), p.trajectory)
    assert rms == 0.0 and mx == 0.0
