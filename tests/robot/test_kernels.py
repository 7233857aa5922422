"""robot-sim's compiled control arithmetic against the same formulas written in numpy."""

from __future__ import annotations

import numba.core.caching
import numpy as np
import pytest

from lap_common.robot.iiwa14 import JOINT_RANGE, JOINT_SPEED, TOOL_DOWN
from lap_common.robot.kinematics import orientation_error
from services.robot_sim import kernels as k


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _exp(e: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(e))
    return np.eye(3) if angle == 0 else _rot(e, angle)


def test_the_rotation_error_is_the_robot_layer_s() -> None:
    rng = np.random.default_rng(3)
    out = np.zeros(3)
    for _ in range(200):
        R = _rot(rng.normal(size=3), rng.uniform(0, np.pi))
        R_ref = _rot(rng.normal(size=3), rng.uniform(0, np.pi))
        k.rotation_error(R_ref, R.ravel(), out)
        np.testing.assert_allclose(out, orientation_error(R[None], R_ref)[0], atol=1e-9)
        np.testing.assert_allclose(_exp(out) @ R, R_ref, atol=1e-9)  # it takes R to R_ref
    k.rotation_error(TOOL_DOWN, TOOL_DOWN.ravel(), out)
    assert np.abs(out).max() == 0.0


@pytest.mark.parametrize("axis", [(0, 0, 1), (1, 0, 0), (0, 1, 0), (1, 2, -3), (-1, 1, 0.5)])
def test_a_half_turn_gives_its_axis_times_pi(axis: tuple[float, float, float]) -> None:
    a = np.array(axis, dtype=float) / np.linalg.norm(axis)
    R_ref = _rot(a, np.pi)
    out = np.zeros(3)
    k.rotation_error(R_ref, np.eye(3).ravel(), out)
    assert np.linalg.norm(out) == pytest.approx(np.pi)
    assert abs(abs(float(out @ a)) - np.pi) < 1e-9  # ±axis: both are the same half turn
    np.testing.assert_allclose(_exp(out), R_ref, atol=1e-9)


def _coefficients(dt: float = 1e-3) -> np.ndarray:
    C = np.zeros((5, k.ROWS))
    C[k.C_INT, [k.Q, k.QM]] = dt, -dt
    C[k.C_ACC, [k.DDQ, k.Q, k.QM, k.INT, k.DQ, k.DQM]] = 1.0, 900.0, -900.0, 2e4, 60.0, -60.0
    C[k.C_NEXT, [k.Q, k.DQN]] = 1.0, dt
    C[k.C_FF, [k.DDQ, k.DQN, k.DQ]] = 0.8, 0.2 / dt, -0.2 / dt
    C[k.C_NULL, [k.POSTURE, k.Q]] = 2.0, -2.0
    return C


def _ik_numpy(J, x_cmd, R_cmd, x_ref, v_ref, S, C, gain, limit, joint_range, damping, R_ref, w_ref):  # type: ignore[no-untyped-def]
    """The differential IK step as the formulas read (numpy, allocating)."""
    S = S.copy()
    e = orientation_error(R_cmd[None], R_ref)[0]
    v = np.concatenate([v_ref + gain * (x_ref - x_cmd), w_ref + gain * e])
    n = C[k.C_NULL] @ S
    y = np.linalg.solve(J @ J.T + damping * np.eye(6), v - J @ n)
    dq = J.T @ y + n
    dq /= max(1.0, float(np.max(np.abs(dq) / limit)))
    S[k.DQN] = dq
    qn = C[k.C_NEXT] @ S
    over = np.abs(qn) > joint_range
    S[k.DQN, over] = 0.0
    qn = np.clip(qn, -joint_range, joint_range)
    ff = C[k.C_FF] @ S
    S[k.DDQ], S[k.DQ], S[k.Q] = ff, S[k.DQN], qn
    return S


@pytest.mark.parametrize("case", ["free", "speed-limited", "at-the-range"])
def test_the_ik_step_is_the_damped_least_squares_formula(case: str) -> None:
    rng = np.random.default_rng({"free": 1, "speed-limited": 2, "at-the-range": 5}[case])
    J = rng.normal(size=(6, 7)) * 0.5
    S = rng.normal(size=(k.ROWS, 7)) * 0.3
    R_cmd = _rot(rng.normal(size=3), 0.2) @ TOOL_DOWN
    x_cmd, x_ref, v_ref = rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.1, np.zeros(3)
    gain, joint_range, limit = 20.0, JOINT_RANGE - 0.05, JOINT_SPEED * 0.9
    if case == "speed-limited":
        v_ref = np.array([30.0, 0.0, 0.0])  # far faster than the joints can go
    if case == "at-the-range":
        S[k.Q, 3] = joint_range[3]  # moving on would cross the margin
        v_ref = J[:3, 3] * 50.0 * np.sign(joint_range[3])
    C = _coefficients()
    # a full-pose reference: tilted from the tool down, turning
    R_ref, w_ref = _rot(rng.normal(size=3), 0.3) @ TOOL_DOWN, rng.normal(size=3) * 0.2
    want = _ik_numpy(J, x_cmd, R_cmd, x_ref, v_ref, S, C, gain, limit, joint_range, 1e-4,
                     R_ref, w_ref)  # fmt: skip
    got = S.copy()
    k.ik_step(np.hstack([J, np.zeros((6, 1))]), x_cmd, R_cmd.ravel(), R_ref, x_ref, v_ref,
              w_ref, got, C, gain, 1.0 / limit, joint_range, 1e-4)  # fmt: skip
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    assert (np.abs(got[k.DQ]) <= limit * (1 + 1e-12)).all()
    assert (np.abs(got[k.Q]) <= joint_range).all()
    if case == "speed-limited":
        assert np.max(np.abs(got[k.DQ]) / limit) == pytest.approx(1.0)
    if case == "at-the-range":
        assert got[k.DQ, 3] == 0.0 and abs(got[k.Q, 3]) == joint_range[3]


@pytest.mark.parametrize("integrate", [True, False])
def test_the_computed_torque_acceleration_is_the_pid_formula(integrate: bool) -> None:
    rng = np.random.default_rng(4)
    S = rng.normal(size=(k.ROWS, 7)) * 0.01
    q, dq = rng.normal(size=7) * 0.01, rng.normal(size=7) * 0.1
    C = _coefficients()
    want_S = S.copy()
    want_S[k.QM], want_S[k.DQM] = q, dq
    if integrate:
        want_S[k.INT] = np.clip(want_S[k.INT] + C[k.C_INT] @ want_S, -0.01, 0.01)
    acc = np.zeros(8)
    k.position_acc(S, q, dq, C, integrate, 0.01, acc)
    np.testing.assert_allclose(S, want_S, atol=1e-15)
    np.testing.assert_allclose(acc[:7], C[k.C_ACC] @ want_S, atol=1e-12)
    assert acc[7] == 0.0  # the marker's slide is not actuated


def test_without_a_writable_cache_the_kernels_are_still_compiled(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A read-only install with no home to cache in: compiled at start, not an error."""
    monkeypatch.setattr(numba.core.caching.CacheImpl, "_locator_classes", [])

    def twice(x: float) -> float:
        return 2.0 * x

    with pytest.raises(RuntimeError, match="no locator"):
        numba.njit(cache=True)(twice)  # what the fallback is for
    assert k.compiled(twice)(2.5) == 5.0


def test_slerp_into_is_the_quaternion_exponential_and_product() -> None:
    from lap_common.core.rotation import quat_exp, quat_multiply, quat_to_matrix

    rng = np.random.default_rng(7)
    q0 = rng.normal(size=4)
    q0 /= np.linalg.norm(q0)
    omega = rng.normal(size=3)
    R, w = np.empty((3, 3)), np.empty(3)
    for tau in (0.0, 1e-10, 0.01, 0.7):
        k.slerp_into(q0, omega, tau, 0.5, R, w)
        want = quat_to_matrix(quat_multiply(quat_exp(omega * tau), q0))
        np.testing.assert_allclose(R, want, atol=1e-12)
        np.testing.assert_allclose(w, 0.5 * omega, atol=0)
