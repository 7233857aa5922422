"""Motion hand-overs on the simulated iiwa, in-process: the approach is planned where the
motion starts (S2), a pre-emption decelerates like a stop (S3), free-drive ends a motion
honestly and holds still (S4), a physics blow-up is an error, not a silent reset."""

from __future__ import annotations

import re

import mujoco
import numpy as np
import pytest

from lap_common.core.dmp import min_jerk
from lap_common.core.examples import EightSpec, eight_demo
from lap_common.robot.iiwa14 import SHOULDER
from services.robot_sim.motion import Reference, plan_approach
from services.robot_sim.operator import OperatorConfig, SimulatedOperator
from services.robot_sim.sim import Mode, PhysicsError, Simulator, TrajectoryRejected

Z = 0.132  # m: 3 cm above the plate


def _arc(deg_from: float, deg_to: float, duration_s: float, radius: float = 0.55):
    """A minimum-jerk arc around the base axis at height Z: t (n,) s, y (n, 3) m."""
    t = np.linspace(0.0, duration_s, int(duration_s * 100) + 1)
    b, _, _ = min_jerk(t / duration_s)
    a = np.radians(deg_from + (deg_to - deg_from) * b)
    return t, np.column_stack([radius * np.cos(a), radius * np.sin(a), np.full(t.size, Z)])


def _slow_circle(duration_s: float = 120.0):
    """A 120 s circle of 5 cm radius starting at (0.55, 0, Z), sampled at 10 Hz."""
    t = np.linspace(0.0, duration_s, int(duration_s * 10) + 1)
    a = 2 * np.pi * t / duration_s
    return t, np.column_stack([0.5 + 0.05 * np.cos(a), 0.05 * np.sin(a), np.full(t.size, Z)])


def _wrist_clearance(x: np.ndarray, sim: Simulator) -> float:
    """Distance of the wrist point above a TCP at ``x`` from the shoulder, m."""
    wrist = x + np.array([0.0, 0.0, sim.spec.pen.holder_length_m + 0.126])
    return float(np.linalg.norm(wrist - SHOULDER))


def _run_until_finished(sim: Simulator, execution_id: str, limit_s: float) -> None:
    for _ in range(round(limit_s / 0.01)):
        if any(f.execution_id == execution_id for f in sim.finished):
            return
        sim.step(10)
    raise AssertionError(f"{execution_id} did not finish within {limit_s} s")


# ------------------------------------------------------------------ S2


def test_s2_an_approach_through_the_base_is_refused_where_the_motion_starts() -> None:
    """The attack: A, a 5 s arc 0 → 150° around the base; 0.3 s later B, a 120 s path from
    (0.55, 0, 0.132), checked from the state at that moment. B starts after A ended: its
    straight approach from A's end crosses the base column (0.142 m from the axis)."""
    sim = Simulator(start_tcp=np.array([0.55, 0.0, Z]))
    tA, yA = sim.check_trajectory(*_arc(0.0, 150.0, 5.0))
    sim.execute(tA, yA, "A")
    sim.step(300)
    # the request-time check of B: from where the arm is now (near B's first point) it passes
    tB, yB = sim.check_trajectory(*_slow_circle(), q_start=sim.data.qpos[:7].copy())
    _run_until_finished(sim, "A", 10.0)
    assert sim.finished[-1].status == "completed"
    here = sim.tcp_position()
    assert np.linalg.norm(here[:2] - [-0.476, 0.275]) < 0.01
    with pytest.raises(TrajectoryRejected, match="through the robot's base"):
        sim.execute(tB, yB, "B")
    assert sim.reference is None  # nothing moves
    sim.step(200)
    assert np.linalg.norm(sim.tcp_position() - here) < 1e-3


def test_s2_a_pre_empting_b_approaches_safely_from_where_a_came_to_rest() -> None:
    """The same B pre-empting A 0.3 s in: A decelerates, B's approach is planned from where
    the arm rests (near B's first point), never through the base; the arm follows it."""
    sim = Simulator(start_tcp=np.array([0.55, 0.0, Z]))
    tA, yA = sim.check_trajectory(*_arc(0.0, 150.0, 5.0))
    sim.execute(tA, yA, "A")
    sim.step(300)
    tB, yB = sim.check_trajectory(*_slow_circle(), q_start=sim.data.qpos[:7].copy())
    sim.execute(tB, yB, "B")
    worst_clearance, worst_off = np.inf, 0.0
    for _ in range(3000):  # A's stop and B's approach, 3 s
        sim.step(1)
        x = sim.tcp_position()
        worst_clearance = min(worst_clearance, _wrist_clearance(x, sim))
        worst_off = max(worst_off, float(np.linalg.norm(x - sim.reference_point()[0])))
    a = next(f for f in sim.finished if f.execution_id == "A")
    assert a.status == "stopped" and a.message == "pre-empted by B"
    assert sim.reference is not None and sim.reference.execution_id == "B"
    assert worst_clearance > 0.2
    assert worst_off < 2e-3  # the arm stays on its commanded line
    assert np.linalg.norm(sim.tcp_position() - sim.reference_point()[0]) < 1e-3


# ------------------------------------------------------------------ S3


def _moving_sim() -> tuple[Simulator, np.ndarray]:
    """The eight (10 s) 5 s in, at its fastest (0.28 m/s); and its samples y (n, 3) m."""
    sim = Simulator()
    demo = eight_demo(EightSpec(duration_s=10.0))
    ref = sim.execute(demo.t, demo.y, "A")
    sim.step(round((ref.approach_s + 5.0) / sim.dt))
    return sim, demo.y


def _peak_deceleration(sim: Simulator, steps: int) -> tuple[float, float]:
    """Peak TCP acceleration (m/s², over 5 ms differences) in the next ``steps`` steps, and
    the speed at their end."""
    v = []
    for _ in range(steps):
        sim.step(1)
        v.append(sim.tcp_twist()[:3])
    vel = np.array(v)
    acc = np.linalg.norm(vel[5:] - vel[:-5], axis=1) / (5 * sim.dt)
    return float(acc.max()), float(np.linalg.norm(vel[-1]))


def test_s3_a_pre_emption_decelerates_no_harder_than_a_stop() -> None:
    stopped, _ = _moving_sim()
    speed = float(np.linalg.norm(stopped.tcp_twist()[:3]))
    assert speed > 0.2  # moving at speed when it happens
    assert stopped.stop()
    stop_peak, _ = _peak_deceleration(stopped, 150)

    sim, _ = _moving_sim()
    # B starts 3 cm from where the stop will bring the arm: an approach after the stop
    start = sim.reference.position_at(sim.reference.rest_s(sim.dt, sim.control.stop_time_s))
    tb = np.linspace(0.0, 2.0, 201)
    yb = np.repeat((start + np.array([0.0, 0.03, 0.0]))[None], tb.size, axis=0)
    sim.execute(tb, yb, "B")
    assert sim.reference is not None and sim.reference.execution_id == "A"  # A decelerates
    handover_peak, rest_speed = _peak_deceleration(sim, 150)
    assert rest_speed < 0.02
    a = next(f for f in sim.finished if f.execution_id == "A")
    assert (a.status, a.message) == ("stopped", "pre-empted by B")
    assert sim.reference is not None and sim.reference.execution_id == "B"
    assert handover_peak <= 1.1 * stop_peak + 0.05, (handover_peak, stop_peak)
    _run_until_finished(sim, "B", 10.0)
    assert sim.finished[-1].status == "completed"


def test_a_motion_waiting_for_a_hand_over_is_cancelled_by_a_stop_or_a_newer_one() -> None:
    sim, _ = _moving_sim()
    here = sim.tcp_position()
    tb = np.linspace(0.0, 1.0, 101)
    yb = np.repeat(here[None], tb.size, axis=0)
    sim.execute(tb, yb, "B")
    sim.execute(tb, yb.copy(), "C")
    b = next(f for f in sim.finished if f.execution_id == "B")
    assert b.status == "cancelled" and "pre-empted by C" in b.message
    assert sim.stop("operator")
    c = next(f for f in sim.finished if f.execution_id == "C")
    assert c.status == "cancelled" and "operator" in c.message
    sim.step(200)
    a = next(f for f in sim.finished if f.execution_id == "A")
    assert (a.status, a.message) == ("stopped", "operator")
    assert sim.reference is None


def test_reference_rest_point_is_where_the_stop_brings_it() -> None:
    t = np.linspace(0.0, 4.0, 401)
    y = np.column_stack([0.5 + 0.1 * t, np.zeros_like(t), np.full_like(t, Z)])
    ref = Reference(t, y, "r")
    for _ in range(1000):
        ref.advance(0.001, 1.0, 0.08, 0.1)
    predicted = ref.rest_s(0.001, 0.08)
    ref.stopping = True
    while not ref.halted:
        ref.advance(0.001, 0.0, 0.08, 0.1)
    assert ref.s == pytest.approx(predicted, abs=1e-12)
    np.testing.assert_allclose(ref.position_at(ref.s), [0.5 + 0.1 * ref.s, 0.0, Z], atol=1e-12)
    _, vel = ref.point()
    np.testing.assert_allclose(vel, 0.0)


def test_plan_approach_starts_at_the_tool_and_rests_before_the_path() -> None:
    t = np.linspace(0.0, 1.0, 11)
    y = np.repeat(np.array([[0.55, 0.1, Z]]), t.size, axis=0)
    here = np.array([0.55, 0.0, Z])
    ta, ya, approach = plan_approach(here, t, y)
    np.testing.assert_allclose(ya[0], here)
    assert approach == pytest.approx(0.1 / 0.05 + 0.3)
    assert ta[-1] == pytest.approx(approach + 1.0)
    assert np.all(np.diff(ta) > 0)
    assert plan_approach(y[0], t, y)[2] == 0.0


# ------------------------------------------------------------------ S4


def test_s4_free_drive_during_an_execution_stops_it_and_says_how_far_from_the_end() -> None:
    sim, y = _moving_sim()
    assert sim.set_mode(Mode.FREEDRIVE) == Mode.POSITION
    sim.step(150)  # the stop's deceleration (<= 0.1 s), then free-drive
    assert sim.mode == Mode.FREEDRIVE
    (a,) = [f for f in sim.finished if f.execution_id == "A"]
    assert a.status == "stopped"
    m = re.fullmatch(
        r"switched to free-drive: the arm ended (\d+\.\d) mm from the path's end", a.message
    )
    assert m is not None, a.message
    assert float(m.group(1)) == pytest.approx(
        np.linalg.norm(sim.tcp_position() - y[-1]) * 1e3, abs=2.0
    )
    assert float(m.group(1)) > 10.0  # mid-path: far from the end
    assert sim.reference is None


def test_s4_idle_free_drive_holds_still_and_a_hand_still_moves_it() -> None:
    sim = Simulator()
    sim.step(500)
    sim.set_mode(Mode.FREEDRIVE)
    sim.step(100)
    x0 = sim.tcp_position()
    sim.step(10_000)  # 10 s, nobody pushing
    assert np.linalg.norm(sim.tcp_position() - x0) < 1e-3

    # a hand takes the tool 3 cm sideways (and lets go after 3 s): it gets there
    goal = x0 + np.array([0.0, 0.03, 0.0])
    hand = SimulatedOperator(lambda _t: goal, sim.time, sim.time + 3.0, OperatorConfig(seed=3))
    sim.wrench_sources.append(hand.wrench)
    sim.step(3000)
    assert np.linalg.norm(sim.tcp_position() - goal) < 3e-3
    sim.step(3000)  # let go: the last of the hand's motion dies out in the damping
    x1 = sim.tcp_position()
    sim.step(3000)
    assert np.linalg.norm(sim.tcp_position() - x1) < 1e-3  # and it stays there


def test_s4_free_drive_after_drawing_holds_though_the_pressed_marker_pushes_up() -> None:
    """Stopped while drawing (the marker's spring compressed on the plate), free-drive
    with nobody pushing holds the tool (the enabling-switch rule), instead of letting the
    spring lift the arm off the plate and drift away."""
    sim = Simulator()
    demo = eight_demo(EightSpec(duration_s=10.0))
    sim.execute(demo.t, demo.y, "draw")
    for _ in range(300):  # until the marker presses on the plate, mid-drawing
        sim.step(10)
        if sim.pen_force() > 1.0 and sim.reference is not None and sim.reference.progress > 0.3:
            break
    assert sim.pen_force() > 1.0
    sim.set_mode(Mode.FREEDRIVE)
    sim.step(500)  # the stop, the switch, settle
    assert sim.mode == Mode.FREEDRIVE and sim.reference is None
    x0 = sim.tcp_position()
    sim.step(10_000)  # 10 s, nobody pushing
    assert np.linalg.norm(sim.tcp_position() - x0) < 1e-3
    assert sim.pen_force() > 0.5  # still pressing on the plate where it stopped


# -------------------------------------------------------------- faults


def test_a_physics_blow_up_raises_instead_of_resetting_silently() -> None:
    sim = Simulator()
    sim.step(10)
    sim.wrench_sources.append(lambda *_: (np.array([np.nan, 0.0, 0.0]), np.zeros(3)))
    warned: list[str] = []
    mujoco.set_mju_user_warning(warned.append)  # (not MuJoCo's MUJOCO_LOG.TXT in the cwd)
    try:
        with pytest.raises(PhysicsError, match=r"unstable.*mjWARN_BADQACC"):
            sim.step(10)
    finally:
        mujoco.set_mju_user_warning(None)
    assert warned and "QACC" in warned[0]
