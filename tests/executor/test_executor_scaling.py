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


def test_a_requested_speed_is_reached_exactly_or_refused_naming_the_limit() -> None:
    s, q = _path()
    uni = scaling.time_scale(s, q, method="uniform")
    opt = scaling.time_scale(s, q)
    assert opt.max_speedup == pytest.approx(opt.speedup)
    # every speed up to the time-optimal one, beyond the uniform maximum too: never slower
    for speed in (
        0.5,
        1.0,
        1.5,
        3.0,
        uni.speedup,
        0.5 * (uni.speedup + opt.speedup),
        0.999 * opt.speedup,
    ):
        sc = scaling.time_scale(s, q, speed=speed)
        assert sc.method == "optimal" and sc.within_limits, speed
        assert sc.speedup == pytest.approx(speed, rel=1e-6)
        assert sc.max_speedup == pytest.approx(opt.speedup)
        assert sc.binding.startswith("requested speed")
        qd = np.gradient(q, sc.t, axis=0)
        assert (np.abs(qd) / JOINT_SPEED).max() <= 0.8 * 1.01
    slow = scaling.time_scale(s, q, speed=1.5, method="uniform")
    np.testing.assert_allclose(slow.t, s / 1.5)
    with pytest.raises(scaling.SpeedOutOfReachError, match=r"fastest is .*A2 acceleration binds"):
        scaling.time_scale(s, q, speed=opt.speedup * 1.01)
    with pytest.raises(scaling.SpeedOutOfReachError, match="uniform scaling"):
        scaling.time_scale(s, q, speed=uni.speedup * 1.01, method="uniform")
    with pytest.raises(ValueError, match="margin"):
        scaling.time_scale(s, q, margin=1.5)


def test_capping_a_profile_gives_the_asked_duration() -> None:
    s = np.linspace(0.0, 2.0, 201)
    v = np.minimum(np.minimum(s, 2.0 - s) * 4.0, 3.0)  # triangle, flat top
    base = scaling.times_of(s, v)[-1]
    for duration in (base, 1.5 * base, 10 * base):
        capped = scaling.capped_speeds(s, v, duration)
        assert scaling.times_of(s, capped)[-1] == pytest.approx(duration, rel=1e-9)
        assert (capped <= v + 1e-12).all()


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


def _nearly_stopping_path(drift: float) -> tuple[np.ndarray, np.ndarray]:
    """Seven joints along a path whose progress nearly stops from s = 2 to 8 s (it moves
    ``drift`` of its normal pace there): the shape of a skill whose correction paused."""
    s = np.linspace(0.0, 10.0, 1000)
    u = np.where(
        s < 2.0, s, np.where(s < 8.0, 2.0 + drift * (s - 2.0), 2.0 + drift * 6.0 + s - 8.0)
    )
    amps = (0.3, -0.4, 0.2, 0.45, -0.25, 0.35, 0.1)
    freqs = (0.5, 1.0, 1.5, 0.7, 1.2, 0.9, 1.8)
    q = np.stack([a * np.sin(f * u + p) for p, (a, f) in enumerate(zip(amps, freqs, strict=True))],
                 axis=1)  # fmt: skip
    return s, q


def test_a_path_that_nearly_stops_is_timed_within_the_limits() -> None:
    """Found by two CI runs of `lap demo` beside other suites: 'no timing within the joint
    limits was found (A2 acceleration: peaks v 0.07, a 1.53)'. Where the path moves by
    1e-12 per sample, the time-optimal profile stayed over the finite-difference check
    however it was tightened (1.67 here); the uniform law, within the limits by
    construction, is taken instead: production runs, slower, never outside the limits."""
    s, q = _nearly_stopping_path(1e-12)
    r = scaling.time_scale(s, q)
    assert r.within_limits, r
    assert r.peak_acceleration <= 0.8 * 1.005 and r.peak_velocity <= 0.8 * 1.005
    assert r.method == "uniform" and r.speedup == pytest.approx(r.max_speedup)
    with pytest.raises(scaling.SpeedOutOfReachError, match="binds"):
        scaling.time_scale(s, q, speed=r.max_speedup * 1.5)
    # a path that slows to half its pace there keeps the time-optimal law
    s2, q2 = _nearly_stopping_path(0.5)
    r2 = scaling.time_scale(s2, q2)
    assert r2.within_limits and r2.method == "optimal", r2
