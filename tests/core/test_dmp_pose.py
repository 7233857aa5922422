"""Full-pose skills: quaternions, the pose DMP, the SO(3) splice and ref_t alignment."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lap_common.core.adaptation import AdaptationError, adapt
from lap_common.core.dmp import learn, min_jerk
from lap_common.core.examples import (
    CorrectionSpec,
    EightSpec,
    TiltSpec,
    eight_correction,
    eight_demo,
    random_rest_to_rest,
)
from lap_common.core.rotation import (
    from_chart,
    geodesic_deg,
    matrix_to_quat,
    quat_exp,
    quat_log,
    quat_multiply,
    quat_to_matrix,
    sign_continuous,
    to_chart,
)
from lap_common.core.serialize import dmp_from_arrays, dmp_to_arrays
from lap_common.core.trajectory import (
    Trajectory,
    TrajectoryError,
    read_trajectory,
    write_trajectory,
)

SPEC = EightSpec(duration_s=8.0, rate_hz=500.0)
TILT = TiltSpec()


def random_pose(seed: int, duration_s: float = 3.0, rate_hz: float = 400.0) -> Trajectory:
    """A random rest-to-rest pose: positions and a rotation vector path up to ~100°."""
    rng = np.random.default_rng(seed)
    pos = random_rest_to_rest(rng, duration_s=duration_s, rate_hz=rate_hz)
    rot = random_rest_to_rest(rng, duration_s=duration_s, rate_hz=rate_hz, amplitude_m=1.2)
    r = rot.y - rot.y[0] + rng.uniform(-0.5, 0.5, 3)
    q = quat_multiply(quat_exp(r), np.array([0.0, 1.0, 0.0, 0.0])[None, :])
    return Trajectory.from_arrays(pos.t, pos.y, orientation=q)


# ------------------------------------------------------------ quaternions


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3), st.integers(0, 2**16))
def test_exp_log_and_the_chart_are_inverse(r: list[float], seed: int) -> None:
    rv = np.array([r])
    q = quat_exp(rv)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    assert np.allclose(quat_log(q), rv, atol=1e-12)
    q_ref = quat_exp(np.random.default_rng(seed).uniform(-2, 2, (1, 3)))[0]
    back = from_chart(to_chart(q, q_ref), q_ref)
    assert geodesic_deg(back, q)[0] < 1e-9


def test_matrices_and_quaternions_agree() -> None:
    q = quat_exp(np.random.default_rng(1).uniform(-3, 3, (200, 3)))
    R = quat_to_matrix(q)
    assert np.allclose(R @ np.transpose(R, (0, 2, 1)), np.eye(3), atol=1e-12)
    assert geodesic_deg(matrix_to_quat(R), q).max() < 1e-6


def test_sign_continuity_undoes_hemisphere_flips() -> None:
    q = eight_demo(SPEC, TILT).orientation
    assert q is not None
    flipped = q.copy()
    flipped[::7] *= -1.0
    fixed = sign_continuous(flipped)
    assert np.allclose(fixed, q, atol=0.0) or np.allclose(fixed, -q, atol=0.0)


def test_geodesic_angle_is_exact_near_zero() -> None:
    q = quat_exp(np.array([[0.3, -0.2, 0.1]]))
    tiny = quat_multiply(quat_exp(np.array([[1e-10, 0.0, 0.0]])), q)
    assert np.radians(geodesic_deg(q, tiny)[0]) == pytest.approx(1e-10, rel=1e-5)


# ------------------------------------------------------------ the pose DMP


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 2**16))
def test_pose_dmp_keeps_unit_norm_reproduces_and_reaches_the_goal_at_rest(seed: int) -> None:
    demo = random_pose(seed)
    dmp = learn(demo)
    roll = dmp.rollout()
    assert roll.orientation is not None and roll.omega is not None
    assert np.abs(np.linalg.norm(roll.orientation, axis=1) - 1.0).max() < 1e-12
    assert geodesic_deg(roll.orientation, demo.orientation).max() < 0.5
    assert np.linalg.norm(roll.position - demo.y, axis=1).max() < 1e-3
    assert geodesic_deg(roll.orientation[-1:], demo.orientation[-1:])[0] < 1e-9
    assert np.abs(roll.omega[-1]).max() < 1e-9
    assert np.abs(roll.velocity[-1]).max() < 1e-9


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**16), st.floats(0.3, 3.0))
def test_temporal_scaling_of_a_pose_is_exact(seed: int, factor: float) -> None:
    dmp = learn(random_pose(seed))
    base = dmp.rollout(n=301)
    scaled = dmp.rollout(duration_s=dmp.duration_s * factor, n=301)
    assert scaled.orientation is not None and base.orientation is not None
    assert geodesic_deg(scaled.orientation, base.orientation).max() < 1e-9
    assert np.allclose(scaled.position, base.position, atol=1e-12)
    assert base.omega is not None and scaled.omega is not None
    assert np.allclose(scaled.omega * factor, base.omega, atol=1e-9)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**16))
def test_sign_flips_in_the_data_are_harmless(seed: int) -> None:
    demo = random_pose(seed)
    assert demo.orientation is not None
    rng = np.random.default_rng(seed)
    q = demo.orientation * np.where(rng.random(demo.n) < 0.3, -1.0, 1.0)[:, None]
    flipped = Trajectory.from_arrays(demo.t, demo.y, orientation=q)
    a, b = learn(demo).rollout(), learn(flipped).rollout()
    assert a.orientation is not None and b.orientation is not None
    assert geodesic_deg(a.orientation, b.orientation).max() < 1e-9


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**16), st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3))
def test_a_new_goal_pose_is_reached_at_rest_without_a_jump_at_the_start(
    seed: int, turn: list[float]
) -> None:
    demo = random_pose(seed)
    dmp = learn(demo)
    assert dmp.orientation_goal is not None
    new_goal = quat_multiply(quat_exp(np.array([turn])), dmp.orientation_goal[None, :])[0]
    new_pos = dmp.goal[:3] + 0.05
    roll = dmp.rollout(goal=new_pos, goal_orientation=new_goal)
    assert roll.orientation is not None and roll.omega is not None
    assert geodesic_deg(roll.orientation[-1:], new_goal[None, :])[0] < 1e-9
    assert np.allclose(roll.position[-1], new_pos, atol=1e-12)
    assert geodesic_deg(roll.orientation[:1], demo.orientation[:1])[0] < 1e-9  # same start
    assert np.abs(roll.omega[[0, -1]]).max() < 1e-9


def test_a_pose_dmp_round_trips_through_its_arrays() -> None:
    d1 = eight_demo(SPEC, TILT)
    d2, _ = eight_correction(SPEC, CorrectionSpec(), TILT)
    l2 = adapt(learn(d1), d2).after
    back = dmp_from_arrays(dmp_to_arrays(l2))
    a, b = l2.rollout(), back.rollout()
    assert a.orientation is not None and b.orientation is not None
    assert np.array_equal(a.orientation, b.orientation)
    assert np.array_equal(a.y, b.y)


# ------------------------------------------------------------ the SO(3) splice


@pytest.fixture(scope="module")
def tilt_adaptations() -> dict[str, object]:
    d1 = eight_demo(SPEC, TILT)
    d2, intended = eight_correction(SPEC, CorrectionSpec(), TILT)
    l1 = learn(d1)
    return {s: adapt(l1, d2, splice=s) for s in ("smooth", "hard")} | {"intended": intended}


def test_smooth_splice_leaves_orientation_outside_unchanged_and_follows_the_correction(
    tilt_adaptations: dict[str, object],
) -> None:
    res = tilt_adaptations["smooth"]
    intended = tilt_adaptations["intended"]
    roll1, roll2 = res.before_rollout, res.after_rollout  # type: ignore[attr-defined]
    seg = res.segment  # type: ignore[attr-defined]
    outside = np.ones(roll1.t.size, dtype=bool)
    outside[seg.i0 : seg.i1 + 1] = False
    drift = np.radians(geodesic_deg(roll2.orientation[outside], roll1.orientation[outside]))
    assert drift.max() < 1e-9
    m = res.metrics.orientation  # type: ignore[attr-defined]
    assert m.before_segment.rms > 10.0  # the wrong tilt: about 20° at its worst
    assert m.after_segment.rms < 0.1
    assert geodesic_deg(roll2.orientation, intended.orientation).max() < 0.2  # type: ignore[attr-defined]


def test_smooth_splice_is_c2_in_orientation_at_the_cuts(
    tilt_adaptations: dict[str, object],
) -> None:
    res = tilt_adaptations["smooth"]
    roll2 = res.after_rollout  # type: ignore[attr-defined]
    seg = res.segment  # type: ignore[attr-defined]
    dt = float(roll2.t[1] - roll2.t[0])
    # a jump at a cut would be a step; smooth signals change by about derivative * dt
    alpha = roll2.omega_dot
    jerk = np.abs(np.diff(alpha, axis=0)).max() / dt
    for cut in (seg.i0, seg.i1 + 1):
        assert np.abs(roll2.omega[cut] - roll2.omega[cut - 1]).max() < np.abs(alpha).max() * dt * 2
        assert np.abs(alpha[cut] - alpha[cut - 1]).max() < jerk * dt * 2


def test_hard_splice_applies_to_orientation_as_the_baseline(
    tilt_adaptations: dict[str, object],
) -> None:
    m = tilt_adaptations["hard"].metrics.orientation  # type: ignore[attr-defined]
    assert m.after_segment.rms < m.before_segment.rms / 3  # it learns the correction ...
    assert m.drift_outside.max > 1e-3  # ... and, as published, drifts outside the segment


# ------------------------------------------------------------ ref_t


def test_ref_t_aligns_a_correction_whose_speed_varies_exactly() -> None:
    d1 = eight_demo(SPEC, TILT)
    corr = CorrectionSpec(speed_wobble=0.6)
    l1 = learn(d1)
    results = {}
    for with_ref in (True, False):
        d2, intended = eight_correction(SPEC, corr, TILT, ref_t=with_ref)
        res = adapt(l1, d2)
        roll = res.after_rollout
        results[with_ref] = (
            np.linalg.norm(roll.position - intended.y, axis=1).max() * 1000.0,
            geodesic_deg(roll.orientation, intended.orientation).max(),
        )
    (mm_ref, deg_ref), (mm_dtw, deg_dtw) = results[True], results[False]
    assert mm_ref < 0.5 and deg_ref < 0.2  # the robot's clock: the correction as intended
    assert mm_dtw > 5 * mm_ref and deg_dtw > 5 * deg_ref  # a constant-speed retiming is not


def test_ref_t_that_never_advances_is_refused() -> None:
    d1 = eight_demo(SPEC)
    d2, _ = eight_correction(SPEC)
    stuck = Trajectory(d2.t, d2.y, d2.impedance, ref_t=np.zeros(d2.n))
    with pytest.raises(AdaptationError, match="ref_t does not advance"):
        adapt(learn(d1), stuck)


# ------------------------------------------------------------ mixed inputs, files


def test_orientation_on_one_side_only_is_refused() -> None:
    d1p, d1 = eight_demo(SPEC, TILT), eight_demo(SPEC)
    d2p, _ = eight_correction(SPEC, CorrectionSpec(), TILT)
    d2, _ = eight_correction(SPEC)
    with pytest.raises(AdaptationError, match="the correction has none"):
        adapt(learn(d1p), d2)
    with pytest.raises(AdaptationError, match="the learned trajectory has none"):
        adapt(learn(d1), d2p)


def test_position_only_skills_are_unchanged_by_pose_support() -> None:
    d1 = eight_demo(SPEC)
    dmp = learn(d1)
    roll = dmp.rollout()
    assert not dmp.is_pose and roll.orientation is None and dmp.dims == 3
    assert roll.position is roll.y


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_pose_files_round_trip(tmp_path: Path, suffix: str) -> None:
    d2, _ = eight_correction(SPEC, CorrectionSpec(), TILT, ref_t=True)
    path = tmp_path / f"D2{suffix}"
    write_trajectory(path, d2)
    back = read_trajectory(path)
    assert back.orientation is not None and back.ref_t is not None and back.impedance is not None
    assert geodesic_deg(back.orientation, d2.orientation).max() < 1e-6  # type: ignore[arg-type]
    assert np.allclose(back.ref_t, d2.ref_t, atol=1e-8)  # type: ignore[arg-type]
    assert np.array_equal(back.impedance, d2.impedance)  # type: ignore[arg-type]
    if suffix == ".csv":
        assert path.read_text().splitlines()[0] == "t,x,y,z,qx,qy,qz,qw,impedance,ref_t"


def test_an_npz_with_an_unknown_array_is_refused(tmp_path: Path) -> None:
    d1 = eight_demo(SPEC)
    path = tmp_path / "D1.npz"
    np.savez(path, t=d1.t, y=d1.y, quat=np.zeros((d1.n, 4)))
    with pytest.raises(TrajectoryError, match="unknown array 'quat'"):
        read_trajectory(path)


def test_a_turn_beyond_a_half_turn_from_the_goal_stays_continuous() -> None:
    # about z from 0 to 200°: the start is more than a half turn from the goal
    t = np.linspace(0.0, 2.0, 801)
    angle = np.radians(200.0) * min_jerk(t / 2.0)[0]
    q = quat_exp(np.column_stack([np.zeros(t.size), np.zeros(t.size), angle]))
    demo = Trajectory.from_arrays(t, np.zeros((t.size, 3)) + 0.5, orientation=q)
    dmp = learn(demo)
    assert np.degrees(np.linalg.norm(dmp.y0[3:])) == pytest.approx(200.0, abs=1e-6)
    roll = dmp.rollout()
    assert roll.orientation is not None
    assert geodesic_deg(roll.orientation, demo.orientation).max() < 0.2  # type: ignore[arg-type]


def test_angular_velocity_is_the_left_jacobian_and_matches_finite_differences() -> None:
    from lap_common.core.rotation import angular_velocity, left_jacobian

    rng = np.random.default_rng(3)
    r, v = rng.uniform(-2, 2, (50, 3)), rng.uniform(-1, 1, (50, 3))
    r[0] = 1e-6  # the series branch
    np.testing.assert_allclose(
        angular_velocity(r, v), np.einsum("nij,nj->ni", left_jacobian(r), v), atol=1e-12
    )
    # omega of q(t) = Exp(r + t v): (q(h) q(-h)^-1) ≈ Exp(2 h omega)
    h = 1e-6
    qp, qm = quat_exp(r + h * v), quat_exp(r - h * v)
    from lap_common.core.rotation import quat_conjugate

    fd = quat_log(quat_multiply(qp, quat_conjugate(qm))) / (2 * h)
    np.testing.assert_allclose(angular_velocity(r, v), fd, atol=1e-6)
