"""No trajectory beyond the workspace or the limits reaches the actuators (in process).

robot-sim checks every execute and operator-script path before any motion (workspace,
the approach to the first point, joint ranges, joint speeds on the samples themselves),
the controller clamps what it commands whatever it is given, and the executor's plans
stay below what the robot accepts. Plus the learning store's archive checks.
"""

from __future__ import annotations

import base64
import math
import time
from pathlib import Path

import numpy as np
import pytest

from lap_common.core.examples import EightSpec, eight_demo
from lap_common.core.trajectory import Trajectory
from lap_common.tools.reliability import fuzz
from services.executor import scaling
from services.executor.service import ROBOT_SPEED_FRACTION, plan
from services.robot_sim.model import JOINT_RANGE, JOINT_SPEED
from services.robot_sim.sim import (
    MAX_EXECUTION_S,
    ControlConfig,
    Reference,
    Simulator,
    TrajectoryRejected,
)


@pytest.fixture(scope="module")
def sim() -> Simulator:
    return Simulator()


def _eight(duration_s: float = 10.0, rate_hz: float = 100.0) -> Trajectory:
    return eight_demo(EightSpec(duration_s=duration_s, rate_hz=rate_hz))


def _arrays(doc: dict[str, dict[str, object]]) -> tuple[np.ndarray, np.ndarray]:
    def dec(a: dict[str, object]) -> np.ndarray:
        raw = base64.b64decode(str(a["data"]))
        return np.frombuffer(raw, "<f8").reshape([int(v) for v in a["shape"]])  # type: ignore[attr-defined]

    return dec(doc["t"]), dec(doc["y"])


def test_the_eight_passes(sim: Simulator) -> None:
    demo = _eight()
    t, _ = sim.check_trajectory(demo.t, demo.y)
    assert t[-1] == pytest.approx(10.0)


@pytest.mark.parametrize(
    ("what", "change", "reason"),
    [
        ("a point 5 m away", lambda y: y.__setitem__(30, [5.0, 0.0, 0.1]), "workspace"),
        ("below the table", lambda y: y.__setitem__(slice(None), y - [0, 0, 0.5]), "workspace"),
        ("at the shoulder", lambda y: y.__setitem__(40, [0.0, 0.0, 0.2]), "workspace"),
    ],
)
def test_points_outside_the_workspace_are_refused(
    sim: Simulator, what: str, change: object, reason: str
) -> None:
    demo = _eight()
    y = demo.y.copy()
    change(y)  # type: ignore[operator]
    with pytest.raises(TrajectoryRejected, match=reason):
        sim.check_trajectory(demo.t, y)


def test_a_path_through_the_base_and_an_approach_through_it_are_refused(sim: Simulator) -> None:
    with pytest.raises(TrajectoryRejected, match=r"point .* outside the reachable workspace"):
        sim.check_trajectory(*_arrays(fuzz._through_base()))
    # every point behind the robot is reachable, but the straight approach from the plate
    # to the first one passes through the base column
    t = np.linspace(0.0, 5.0, 251)
    y = np.column_stack([np.full_like(t, -0.5), np.zeros_like(t), np.full_like(t, 0.15)])
    with pytest.raises(TrajectoryRejected, match=r"approach .* passes outside"):
        sim.check_trajectory(t, y)
    sim.check_trajectory(t, y, approach=False)  # as a path of its own, it is fine


def test_too_fast_too_long_and_a_hidden_wiggle_are_refused(sim: Simulator) -> None:
    demo = _eight()
    with pytest.raises(TrajectoryRejected, match="would move at"):
        sim.check_trajectory(demo.t, demo.y, speed_scale=4.0)
    with pytest.raises(TrajectoryRejected, match="too long"):
        sim.check_trajectory(demo.t, demo.y, speed_scale=10.0 / (MAX_EXECUTION_S + 60.0))
    # a 2 cm zig-zag at 100 Hz on a slow line: its samples every 20 ms look still; the
    # samples' own speeds are 20 m/s
    with pytest.raises(TrajectoryRejected, match="would move at"):
        sim.check_trajectory(*_arrays(fuzz._wiggle()))


def test_execute_checks_what_it_was_not_given_checked(sim: Simulator) -> None:
    """A request handler checks (seconds of IK) and execute() reuses it: the 1 kHz stepping
    thread never runs the IK for a checked trajectory; unchecked ones are checked there."""
    from services.robot_sim import sim as sim_module

    demo = _eight()
    calls = 0
    real = sim_module.check_path

    def counting(*args: object, **kwargs: object) -> object:
        nonlocal calls
        calls += 1
        return real(*args, **kwargs)  # type: ignore[arg-type]

    sim_module.check_path = counting  # type: ignore[assignment]
    try:
        t, y = sim.check_trajectory(demo.t, demo.y)
        assert calls == 1
        t0 = time.perf_counter()
        sim.execute(t, y, "checked")
        assert calls == 1 and time.perf_counter() - t0 < 0.05
        sim.execute(demo.t.copy(), demo.y.copy(), "unchecked")
        assert calls == 2
        bad = demo.y.copy()
        bad[10] = [5.0, 0.0, 0.1]
        with pytest.raises(TrajectoryRejected, match="workspace"):
            sim.execute(demo.t, bad, "far")
    finally:
        sim_module.check_path = real
        sim.reset()


def test_the_controller_clamps_what_reaches_the_actuators() -> None:
    """Defence in depth: a reference forced past every check (far away, instantly) still
    gives joint commands within the ranges and the speed margin, and finite torques."""
    sim = Simulator()
    t = np.array([0.0, 0.01, 0.02])
    y = np.array([[0.55, 0.0, 0.13], [1.5, 0.8, -0.4], [-0.5, -0.9, 1.2]])
    sim.reference = Reference(t, y, "forced")  # never checked
    limit = JOINT_SPEED * sim.control.velocity_margin
    hi = JOINT_RANGE - sim.control.range_margin_rad
    worst_v = worst_q = 0.0
    for _ in range(1500):
        sim.step()
        worst_v = max(worst_v, float(np.max(np.abs(sim.dq_cmd) / limit)))
        worst_q = max(worst_q, float(np.max(np.abs(sim.q_cmd) / hi)))
        assert np.isfinite(sim.last_tau).all()
    assert worst_v <= 1.0 + 1e-9
    assert worst_q <= 1.0 + 1e-9


def test_absurd_impedance_gains_are_refused() -> None:
    with pytest.raises(ValueError, match="rot_stiffness"):
        ControlConfig(rot_stiffness_nm_rad=1e308)
    with pytest.raises(ValueError, match="stiffness_n_m"):
        ControlConfig(stiffness_n_m=0.0)


def test_production_plans_stay_below_what_the_robot_accepts(sim: Simulator) -> None:
    """Whatever margin is asked (up to 1), the executor's T passes the robot's check, its
    joints stay below the robot's speed fraction of the datasheet."""
    demo = _eight(20.0)
    seed = sim.data.qpos[:7].copy()
    for margin in (0.8, 1.0):
        p = plan("eight", 1, demo, None, seed, margin=margin)  # the executor's own IK
        assert p.scaling.within_limits
        sim.check_trajectory(p.trajectory.t, p.trajectory.y)  # accepted
        q = scaling.joint_path(p.trajectory.y, seed)
        qd = np.abs(np.gradient(q, p.trajectory.t, axis=0)) / JOINT_SPEED
        assert qd.max() <= min(margin, ROBOT_SPEED_FRACTION) * 1.02, margin


def test_production_cannot_speed_up_what_its_samples_hide(sim: Simulator) -> None:
    """A skill with a fast wiggle between the planner's samples: T is made of the checked
    samples only, so the robot accepts it; the raw path is refused."""
    t, y = _arrays(fuzz._wiggle())
    path = Trajectory(t.copy(), y.copy())
    with pytest.raises(TrajectoryRejected, match="would move at"):
        sim.check_trajectory(path.t, path.y)
    p = plan("wiggle", 1, path, None, sim.data.qpos[:7].copy(), margin=1.0)
    assert p.scaling.within_limits
    sim.check_trajectory(p.trajectory.t, p.trajectory.y)


def test_archives_that_import_must_refuse(tmp_path: Path) -> None:
    """Zip bombs are refused unread, broken indexes with an error (not a crash)."""
    from services.learning.store import SkillStore, StoreError

    store = SkillStore(tmp_path / "skills")
    for what, archive in fuzz._archives():
        t0 = time.perf_counter()
        with pytest.raises(StoreError, match="archive"):
            store.import_(archive, "x")
        assert time.perf_counter() - t0 < 2.0, what
    assert store.names() == []
    assert [p.name for p in (tmp_path / "skills").iterdir()] == []


def test_learning_refuses_paths_the_robot_could_not_have_made() -> None:
    from services.learning import logic

    demo = _eight()
    logic.check_path(demo, "demonstration")
    far = Trajectory(demo.t, demo.y + np.array([5.0, 0.0, 0.0]))
    with pytest.raises(logic.LearningError, match="not metres"):
        logic.check_path(far, "demonstration")
    with pytest.raises(logic.LearningError, match="3-D"):
        logic.check_path(Trajectory(demo.t, demo.y[:, :2]), "correction")
    short = Trajectory(demo.t * (0.05 / demo.t[-1]), demo.y)
    with pytest.raises(logic.LearningError, match="too short"):
        logic.check_path(short, "correction")


def test_forged_robot_states_are_implausible() -> None:
    from lap_common.bus import messages as m
    from services.learning import logic

    good = fuzz._state()
    assert logic.implausible_state(good) is None
    beyond = fuzz._state(q=(JOINT_RANGE[0] + 0.2, *good.q[1:]))
    assert "A1" in (logic.implausible_state(beyond) or "")
    far = fuzz._state(ee_position=(50.0, 0.0, 0.1))
    assert "workspace" in (logic.implausible_state(far) or "")
    with pytest.raises(ValueError, match="unit quaternion"):
        m.RobotState.model_validate_json(
            m.encode(good).replace(b"[0.0,0.0,1.0,0.0]", b"[0.0,0.0,0.0,0.0]")
        )
    assert math.isclose(sum(c * c for c in good.ee_orientation), 1.0)
