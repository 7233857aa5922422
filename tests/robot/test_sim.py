"""The simulated iiwa: kinematics against the datasheet, limits, modes, operator, stop."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from lap_common.core.examples import CorrectionSpec, EightSpec, eight_correction, eight_demo
from lap_common.robot.kinematics import forward_kinematics
from services.robot_sim.model import JOINT_RANGE, JOINT_SPEED, JOINT_TORQUE
from services.robot_sim.operator import OperatorConfig, SimulatedOperator
from services.robot_sim.scenarios import correct, teach
from services.robot_sim.sim import Mode, Simulator, TrajectoryRejected


@pytest.fixture(scope="module")
def eight10() -> tuple[np.ndarray, np.ndarray]:
    d1 = eight_demo(EightSpec(duration_s=10.0))
    return d1.t, d1.y


def test_forward_kinematics_matches_an_independent_datasheet_chain() -> None:
    sim = Simulator()
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-JOINT_RANGE, JOINT_RANGE)
        sim.data.qpos[:7] = q
        mujoco.mj_kinematics(sim.model, sim.data)
        x, R = forward_kinematics(q[None])
        np.testing.assert_allclose(sim.data.site_xpos[sim.tcp_site], x[0], atol=1e-12)
        np.testing.assert_allclose(sim.data.site_xmat[sim.tcp_site].reshape(3, 3), R[0], atol=1e-12)
    # straight up: the datasheet offsets add up to the flange height
    x, _ = forward_kinematics(np.zeros((1, 7)), holder_length_m=0.0)
    assert x[0, 2] == pytest.approx(0.36 + 0.42 + 0.40 + 0.126)


def test_model_carries_the_datasheet_limits() -> None:
    sim = Simulator()
    m = sim.model
    np.testing.assert_allclose(m.jnt_range[:7, 1], JOINT_RANGE)
    np.testing.assert_allclose(m.actuator_ctrlrange[:7, 1], JOINT_TORQUE)
    assert m.opt.timestep == pytest.approx(0.001)
    assert np.degrees(JOINT_SPEED).round().tolist() == [85, 85, 100, 75, 130, 135, 135]
    mass = float(np.sum(m.body_mass[1:]))
    assert 20.0 < mass < 35.0  # the iiwa 14 weighs about 30 kg


def test_position_mode_tracks_the_eight_with_the_pen_on_the_plate(
    eight10: tuple[np.ndarray, np.ndarray],
) -> None:
    sim = Simulator()
    t, y = eight10
    ref = sim.execute(t, y, "eight")
    err, drawing = [], []
    while not sim.finished:
        sim.step(2)
        if ref.s > ref.approach_s:
            err.append(np.linalg.norm(sim.tcp_position() - sim.reference_point()[0]))
            drawing.append(sim.pen_drawing())
    result = sim.finished.pop()
    assert result.status == "completed"
    assert np.sqrt(np.mean(np.square(err))) < 0.5e-3
    assert np.mean(drawing) >= 0.99
    assert 0.5 < sim.pen_force() < 10.0 or sim.pen_drawing()
    # the recording is what the robot did, at 500 Hz, on the trajectory's clock
    assert result.executed.t[-1] == pytest.approx(t[-1], abs=0.01)
    assert 1.0 / np.median(np.diff(result.executed.t)) >= 500 - 1
    assert not result.executed.impedance.any()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("far", "outside the reachable workspace"),
        ("below", "outside the reachable workspace"),
        ("nan", "NaN"),
        ("fast", "would move at"),
        ("short", "too short"),
        ("backwards", "time does not increase"),
    ],
)
def test_trajectories_beyond_limits_are_rejected_with_the_reason(
    eight10: tuple[np.ndarray, np.ndarray], change: str, message: str
) -> None:
    sim = Simulator()
    t, y = eight10[0].copy(), eight10[1].copy()
    speed = 1.0
    if change == "far":
        y[500] = [1.5, 0.0, 0.1]
    elif change == "below":
        y[:, 2] -= 0.5
    elif change == "nan":
        y[10, 1] = np.nan
    elif change == "fast":
        speed = 3.0
    elif change == "short":
        t, y = t[:20] * 0.001, y[:20]
    elif change == "backwards":
        t[100] = t[99]
    with pytest.raises(TrajectoryRejected, match=message):
        sim.execute(t, y, "bad", speed)
    assert sim.reference is None  # nothing reached the actuators


@pytest.mark.parametrize("height", [0.15, 0.10], ids=["in the air", "pen on the plate"])
def test_mode_switches_are_bumpless(height: float) -> None:
    sim = Simulator(start_tcp=np.array([0.55, 0.0, height]))
    sim.step(500)
    modes = [Mode.IMPEDANCE, Mode.POSITION]
    if height > 0.12:  # free-drive cannot hold a drawing force: the spring lifts the arm
        modes += [Mode.FREEDRIVE, Mode.POSITION]
    x0 = sim.tcp_position()
    for mode in modes:
        tau_steps, xs = [], []
        prev = sim.last_tau.copy()
        sim.set_mode(mode)
        for _ in range(300):
            sim.step(1)
            tau_steps.append(np.abs(sim.last_tau - prev).max())
            prev = sim.last_tau.copy()
            xs.append(sim.tcp_position())
        assert max(tau_steps) < 1.0, mode  # N·m per millisecond: no jump
        assert np.linalg.norm(np.array(xs) - x0, axis=1).max() < 1e-3, mode
        if height < 0.12:
            assert sim.pen_drawing(), mode  # impedance mode keeps the drawing force
        x0 = sim.tcp_position()


def test_operator_pushes_the_arm_in_impedance_mode_but_not_in_position_mode() -> None:
    moved = {}
    for mode in (Mode.IMPEDANCE, Mode.POSITION):
        sim = Simulator(start_tcp=np.array([0.55, 0.0, 0.1]))
        sim.set_mode(mode)
        x0 = sim.tcp_position()
        goal = x0 + np.array([0.0, 0.02, 0.0])
        hand = SimulatedOperator(lambda _t, g=goal: g, 0.0, 10.0, OperatorConfig(seed=3))
        sim.wrench_sources.append(hand.wrench)
        sim.step(3000)
        moved[mode] = (sim.tcp_position() - x0)[1]
        assert np.linalg.norm(sim.last_wrench[0]) <= 40.0 + 1e-9
    assert moved[Mode.IMPEDANCE] > 0.9 * 0.02  # the operator gets the pen where it wants
    assert abs(moved[Mode.POSITION]) < 0.5e-3  # position mode resists


def test_operator_is_delayed_smooth_and_reproducible() -> None:
    goal = np.array([0.0, 0.05, 0.0])
    a = SimulatedOperator(lambda t: goal if t > 1.0 else np.zeros(3), 0.0, 5.0)
    b = SimulatedOperator(lambda t: goal if t > 1.0 else np.zeros(3), 0.0, 5.0)
    zero = np.zeros(3)
    down = np.array([0.0, 0.0, -1.0])
    forces = [a.wrench(t, zero, zero, down, zero)[0] for t in np.arange(0.0, 2.0, 0.001)]
    again = [b.wrench(t, zero, zero, down, zero)[0] for t in np.arange(0.0, 2.0, 0.001)]
    np.testing.assert_array_equal(forces, again)
    f = np.array(forces)
    # the intention changes at 1.0 s; the push follows 150 ms later
    assert np.abs(f[1100:1140, 1]).max() < 1.0
    assert f[1200, 1] > 20.0
    # smooth onset from zero, never above 40 N
    assert np.linalg.norm(f[0]) == 0.0
    assert np.linalg.norm(f, axis=1).max() <= 40.0 + 1e-9


def test_stop_holds_within_100_ms(eight10: tuple[np.ndarray, np.ndarray]) -> None:
    sim = Simulator()
    ref = sim.execute(*eight10, "eight")
    sim.step(round((ref.approach_s + 2.0) / sim.dt))
    assert np.linalg.norm(sim.tcp_twist()[:3]) > 0.05
    assert sim.stop()
    sim.step(100)
    assert np.linalg.norm(sim.tcp_twist()[:3]) < 1e-3
    assert sim.finished[-1].status == "stopped"
    x = sim.tcp_position()
    sim.step(500)
    assert np.linalg.norm(sim.tcp_position() - x) < 1e-4  # holding
    assert not sim.stop()  # nothing left to stop


def test_teaching_in_free_drive_and_a_correction_run(
    eight10: tuple[np.ndarray, np.ndarray],
) -> None:
    t, y = eight10
    sim = Simulator()
    demo = teach(sim, t, y, OperatorConfig(seed=1))
    assert demo.t[-1] == pytest.approx(t[-1], abs=0.01)
    # the hand took the pen along the eight (with a person's lag)
    gap = np.linalg.norm(demo.y[:, None, ::5] - y[None, ::50, ::5], axis=2).min(axis=1)
    assert np.sqrt(np.mean(gap**2)) < 0.01
    spec = EightSpec(duration_s=10.0)
    _, intended = eight_correction(spec, CorrectionSpec())

    def wanted(s: float) -> np.ndarray:
        return np.array([np.interp(s, intended.t, intended.y[:, j]) for j in range(3)])

    run = correct(sim, t, y, wanted, (5.2, 8.2))
    d2 = run.d2
    assert d2.impedance.any()
    # the slowed segment makes D2 longer than the trajectory
    assert d2.t[-1] > t[-1] + 1.0
    assert np.median(run.reach) > 0.9


def test_the_plate_pose_is_configurable() -> None:
    from services.robot_sim.model import ModelSpec, PlateSpec

    tilted = PlateSpec(centre_m=(0.5, 0.1), surface_m=0.12, tilt_rad=(0.0, 0.2))
    sim = Simulator(spec=ModelSpec(plate=tilted), start_tcp=np.array([0.5, 0.1, 0.2]))
    body = sim.model.body("plate")
    np.testing.assert_allclose(body.pos, [0.5, 0.1, 0.12])
    # the plate's normal is tilted by 0.2 rad about y
    normal = sim.data.geom_xmat[sim.plate_geom].reshape(3, 3)[:, 2]
    assert np.degrees(np.arccos(normal[2])) == pytest.approx(np.degrees(0.2), abs=1e-6)
    with pytest.raises(ValueError, match="tilt"):
        PlateSpec(tilt_rad=(1.0, 0.0))


def test_the_state_snapshot_is_the_simulator_s_state(
    eight10: tuple[np.ndarray, np.ndarray],
) -> None:
    sim = Simulator()
    ref = sim.execute(*eight10, "eight")
    sim.step(round((ref.approach_s + 1.0) / sim.dt))
    snap = sim.state_snapshot()
    np.testing.assert_array_equal(snap["q"], sim.data.qpos[:7])
    np.testing.assert_array_equal(snap["tau"], sim.last_tau)
    np.testing.assert_array_equal(snap["ee_position"], sim.tcp_position())
    np.testing.assert_allclose(snap["ee_velocity"], sim.tcp_twist()[:3])
    quat = np.asarray(snap["ee_orientation"])
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, quat)
    np.testing.assert_allclose(R, sim.data.site_xmat[sim.tcp_site], atol=1e-12)
    assert snap["execution_id"] == "eight" and 0.0 < float(snap["progress"]) < 1.0  # type: ignore[arg-type]
    assert snap["pen_force"] == sim.pen_force() and snap["sim_time_s"] == sim.time
    assert all(isinstance(v, float) for v in snap["q"])  # type: ignore[attr-defined]


def test_the_published_state_fields_decode_strictly_as_the_message(
    eight10: tuple[np.ndarray, np.ndarray],
) -> None:
    """robot-sim sends its state as fields, not as a built model: the bytes must be the
    message (every field, in its order, strictly valid) with the simulator's values."""
    import pydantic_core

    from lap_common.bus.messages import RobotMode, RobotState, decode, encode
    from services.robot_sim.service import state_fields

    sim = Simulator()
    sim.execute(*eight10, "eight")
    sim.step(1500)
    fields = state_fields(sim, 7, 1.5)
    assert list(fields) == list(RobotState.model_fields)
    data = pydantic_core.to_json(fields)
    state = decode(RobotState, data)  # strict: raises on any wrong type or missing field
    assert state.seq == 7 and state.stamp_s == 1.5 and state.mode == RobotMode.POSITION
    assert state.q == tuple(sim.data.qpos[:7]) and state.execution_id == "eight"
    assert encode(state) == data  # the same bytes the model would have sent
