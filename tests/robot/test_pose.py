"""Full-pose motion in process: the tilted eight tracked in position and orientation,
rotational impedance, orientation in free-drive recordings, ``ref_t`` under a varying
progress speed, and the checks refusing a pose the arm cannot reach."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lap_common.core.examples import EightSpec, TiltSpec, eight_demo
from lap_common.core.rotation import (
    geodesic_deg,
    matrix_to_quat,
    nlerp_resample,
    quat_exp,
    quat_log,
    quat_multiply,
    quat_to_matrix,
)
from lap_common.robot.iiwa14 import TOOL_DOWN
from services.robot_sim.motion import TOOL_DOWN_Q
from services.robot_sim.scenarios import teach
from services.robot_sim.sim import Mode, Simulator, TrajectoryRejected

#: the tilted eight, shortened (the test's time): 20° tilt on the lower loop, ±15° yaw
EIGHT = EightSpec(duration_s=10.0)


def _interp(t_new: np.ndarray, t: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t_new, t, y[:, j]) for j in range(y.shape[1])])


def test_position_mode_tracks_the_tilted_eight_in_position_and_orientation() -> None:
    sim = Simulator()
    demo = eight_demo(EIGHT, tilt=TiltSpec())
    assert demo.orientation is not None
    ref = sim.execute(demo.t, demo.y, "pose", orientation=demo.orientation)
    pos_err, rot_err, turned = [], [], []
    while not sim.finished:
        sim.step(2)
        if ref.s > ref.approach_s:
            x, _, R, _ = sim.reference_pose()
            q = sim.tcp_quaternion()[None]
            pos_err.append(float(np.linalg.norm(sim.tcp_position() - x)))
            rot_err.append(float(geodesic_deg(q, matrix_to_quat(R)[None])[0]))
            turned.append(float(geodesic_deg(q, TOOL_DOWN_Q[None])[0]))
    rms = float(np.sqrt(np.mean(np.square(rot_err))))
    assert rms < 0.05, f"orientation RMS {rms:.4f}°"
    assert max(rot_err) < 0.2
    assert float(np.sqrt(np.mean(np.square(pos_err)))) < 0.3e-3
    assert max(turned) > 18.0  # the tool really was tilted (and yawed), not held down
    done = sim.finished[0]
    assert done.status == "completed"
    # the result carries what the tool did: the tilted eight, sample by sample
    rec = done.executed
    assert rec.orientation is not None and rec.ref_t is not None
    want = nlerp_resample(rec.ref_t, demo.t, demo.orientation)
    assert float(geodesic_deg(rec.orientation, want).max()) < 0.2
    # at rest the arm holds the path's last orientation, not the tool down
    sim.step(500)
    np.testing.assert_allclose(sim.hold_R, quat_to_matrix(demo.orientation[-1]), atol=1e-9)


def test_a_position_path_keeps_the_tool_down_and_the_approach_turns_it_there() -> None:
    sim = Simulator(start_tcp=np.array([0.55, 0.0, 0.16]))
    # tilt the tool by hand in free-drive first: 10° about x
    sim.set_mode(Mode.FREEDRIVE)
    sim.wrench_sources.append(lambda *_: (np.zeros(3), np.array([2.0, 0.0, 0.0])))
    sim.step(300)
    sim.wrench_sources.clear()
    sim.step(300)
    sim.set_mode(Mode.POSITION)
    sim.step(200)
    tilted = float(geodesic_deg(sim.tcp_quaternion()[None], TOOL_DOWN_Q[None])[0])
    assert tilted > 3.0  # held where the hand left it (not snapped back)
    demo = eight_demo(EIGHT)
    ref = sim.execute(demo.t, demo.y, "down")
    worst = 0.0
    while not sim.finished:
        sim.step(2)
        if ref.s > ref.approach_s:
            q = sim.tcp_quaternion()[None]
            worst = max(worst, float(geodesic_deg(q, TOOL_DOWN_Q[None])[0]))
    assert worst < 0.05


@pytest.mark.parametrize("stiffness", [20.0, 40.0])
def test_a_torque_turns_the_tool_by_torque_over_stiffness_in_impedance_mode(
    stiffness: float,
) -> None:
    sim = Simulator(start_tcp=np.array([0.55, 0.0, 0.16]))  # in the air: no contact
    sim.control = replace(sim.control, rot_stiffness_nm_rad=stiffness)
    sim.set_mode(Mode.IMPEDANCE)
    sim.step(300)
    q0 = sim.tcp_quaternion()
    torque = np.array([0.0, 1.0, 0.5])
    sim.wrench_sources.append(lambda *_: (np.zeros(3), torque))
    sim.step(1500)
    q1 = sim.tcp_quaternion()
    rel = quat_multiply(q1[None], (q0 * [-1, -1, -1, 1])[None])[0]  # world frame
    rel *= np.sign(rel[3])
    rotvec = quat_log(rel[None])[0]
    want = torque / stiffness  # rad
    np.testing.assert_allclose(rotvec, want, rtol=0.1, atol=0.002)
    # and the tool comes back when the hand lets go (but for the joints' friction)
    sim.wrench_sources.clear()
    sim.step(1500)
    back = float(geodesic_deg(sim.tcp_quaternion()[None], q0[None])[0])
    assert back < 0.1 * np.degrees(np.linalg.norm(want))


def test_free_drive_teaching_records_the_orientation_the_hand_turns_the_tool_to() -> None:
    sim = Simulator(start_tcp=np.array([0.55, 0.0, 0.16]))
    t = np.linspace(0.0, 3.0, 301)
    y = np.column_stack([0.55 + 0.05 * t / 3.0, np.zeros_like(t), np.full_like(t, 0.16)])
    # the hand tilts the pen up to 15° about x and yaws it 10° over the path
    r = np.column_stack([np.radians(15.0) * t / 3.0, np.zeros_like(t), np.radians(10) * t / 3])
    want = quat_multiply(quat_exp(r), TOOL_DOWN_Q[None])
    rec = teach(sim, t, y, orientation=want)
    assert rec.orientation is not None and rec.orientation.shape == (rec.t.size, 4)
    assert rec.ref_t is None  # an operator's recording tracks no trajectory
    np.testing.assert_allclose(np.linalg.norm(rec.orientation, axis=1), 1.0, atol=1e-9)
    got = geodesic_deg(rec.orientation, nlerp_resample(rec.t, t, want))
    tilt = geodesic_deg(rec.orientation, TOOL_DOWN_Q[None])
    assert tilt[-1] > 12.0  # the tool followed the hand's turn ...
    assert float(np.median(got[rec.t > 1.0])) < 3.0  # ... close to what it wanted
    # a sample's orientation is the tool's (x, y, z, w), not MuJoCo's (w, x, y, z)
    R = quat_to_matrix(rec.orientation[-1])
    assert float(np.dot(R[:, 2], [0.0, 0.0, -1.0])) > np.cos(np.radians(25.0))


def test_ref_t_is_the_tracked_time_whatever_the_progress_speed() -> None:
    sim = Simulator()
    demo = eight_demo(EightSpec(duration_s=15.0), tilt=TiltSpec())
    assert demo.orientation is not None
    ref = sim.execute(demo.t, demo.y, "rate", speed_scale=1.5, orientation=demo.orientation)
    tracked, progress_checks = [], []
    speeds = iter([0.3, 0.7, 0.2, 0.9, 0.5])
    while not sim.finished:
        sim.step(2)  # one recorded sample
        if sim.reference is not None and ref.s >= ref.approach_s:
            tracked.append(sim.reference_pose()[0])  # what the controller tracked
            state = sim.state_snapshot()
            progress_checks.append((float(state["progress"]) * demo.duration_s, ref.ref_t))  # type: ignore[arg-type]
        s = ref.ref_t
        # impedance at a speed that changes every 1.5 s of the trajectory's clock
        if 2.0 <= s < 12.5 and sim.mode == Mode.POSITION:
            sim.set_mode(Mode.IMPEDANCE)
        if sim.mode == Mode.IMPEDANCE and int(s / 1.5) != int((s - 0.004) / 1.5):
            sim.control = replace(sim.control, impedance_speed=next(speeds, 0.4))
        if s >= 12.5 and sim.mode == Mode.IMPEDANCE:
            sim.set_mode(Mode.POSITION)
    tracked.append(demo.y[-1])  # the last sample: the motion ended at the path's end
    done = sim.finished[0]
    rec = done.executed
    assert done.status == "completed"
    assert rec.ref_t is not None and rec.orientation is not None
    assert rec.ref_t.size == len(tracked)
    assert np.all(np.diff(rec.ref_t) >= 0.0)
    assert rec.ref_t[-1] == pytest.approx(demo.duration_s, abs=1e-9)
    assert rec.t[-1] > demo.duration_s / 1.5 + 3.0  # the slow part took longer
    imp = rec.impedance
    assert imp.any() and (~imp).any()
    # the trajectory at ref_t (its own clock) is the point the controller tracked then
    at_ref_t = _interp(rec.ref_t, demo.t, demo.y)
    np.testing.assert_allclose(at_ref_t, np.array(tracked), rtol=0, atol=1e-9)
    # and, in position mode, where the tool was (before the first switch: no transient)
    first = int(np.argmax(imp))
    assert np.linalg.norm(rec.y[:first] - at_ref_t[:first], axis=1).max() < 0.5e-3
    turn = geodesic_deg(rec.orientation, nlerp_resample(rec.ref_t, demo.t, demo.orientation))
    assert turn[:first].max() < 0.2
    # the sample's own time at the nominal speed would be centimetres off
    naive = np.clip(rec.t * 1.5, 0.0, demo.duration_s)
    assert np.linalg.norm(at_ref_t - _interp(naive, demo.t, demo.y), axis=1).max() > 0.02
    # RobotState's progress is ref_t / the trajectory's duration (its own clock)
    p = np.array(progress_checks)
    np.testing.assert_allclose(p[:, 0], p[:, 1], rtol=0, atol=1e-9)


def test_a_pose_the_arm_cannot_reach_is_refused_naming_the_sample() -> None:
    sim = Simulator()
    t = np.linspace(0.0, 4.0, 401)
    y = np.tile([0.55, 0.0, 0.132], (t.size, 1))
    # turning the pen a full turn about its own axis: beyond A7's range with the tool
    # in place
    r = np.outer(np.linspace(0.0, 2 * np.pi, t.size), [0.0, 0.0, 1.0])
    q = quat_multiply(quat_exp(r), TOOL_DOWN_Q[None])
    with pytest.raises(TrajectoryRejected, match=r"the pose at point \d+ \(0.550, 0.000, 0.132\) "
                       r"m at \d+\.\d+ s cannot be reached in its orientation"):  # fmt: skip
        sim.check_trajectory(t, y, orientation=q)
    # tilted 90° about y the wrist would be beside the tool, beyond the arm's reach
    r = np.outer(np.linspace(0.0, np.pi / 2, t.size), [0.0, 1.0, 0.0])
    q = quat_multiply(quat_exp(r), TOOL_DOWN_Q[None])
    with pytest.raises(TrajectoryRejected, match=r"point \d+ .* outside the reachable workspace"):
        sim.check_trajectory(t, y, orientation=q)
    # the same points with the tool down are fine
    sim.check_trajectory(t, y)
    np.testing.assert_allclose(quat_to_matrix(TOOL_DOWN_Q), TOOL_DOWN)
