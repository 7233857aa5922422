"""The robot layer's kinematics (pure numpy) against robot-sim's MuJoCo model.

The forward kinematics and the Jacobian must be MuJoCo's (``tcp`` site, ``mj_jacSite``)
to rounding; the single-target IK must give what robot-sim's MuJoCo-based IK gave (the
algorithm written out here over MuJoCo); the path IK must reach every sample with the
tool down, resolve the redundancy the same way whatever the sampling, and keep the
branch it starts on.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from lap_common.core.examples import EightSpec, eight_demo
from lap_common.robot import kinematics as kin
from lap_common.robot.iiwa14 import HOME_POSTURE, JOINT_RANGE, TOOL_DOWN
from services.robot_sim.model import ModelSpec, PenSpec, mjcf


class _Mujoco:
    """robot-sim's model: the TCP site's pose and Jacobian."""

    def __init__(self, holder_length_m: float | None = None) -> None:
        spec = ModelSpec() if holder_length_m is None else ModelSpec(pen=PenSpec(holder_length_m))
        self.model = mujoco.MjModel.from_xml_string(mjcf(spec))
        self.data = mujoco.MjData(self.model)
        self.site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "tcp")

    def pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self.data.qpos[:7] = q
        self.data.qpos[7] = 0.0
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        jacp = np.zeros((3, self.model.nv))
        jacr = np.zeros((3, self.model.nv))
        mujoco.mj_jacSite(self.model, self.data, jacp, jacr, self.site)
        return (
            self.data.site_xpos[self.site].copy(),
            self.data.site_xmat[self.site].reshape(3, 3).copy(),
            np.vstack([jacp[:, :7], jacr[:, :7]]),
        )

    def old_ik(self, target: np.ndarray, seed: np.ndarray, iterations: int = 300) -> np.ndarray:
        """robot-sim's IK before the robot layer had one (its algorithm over MuJoCo)."""
        q = seed.copy()
        for _ in range(iterations):
            x, R, J = self.pose(q)
            err = np.concatenate([target - x, _old_orientation_error(R, TOOL_DOWN)])
            if np.linalg.norm(err) < 1e-7:
                break
            step = J.T @ np.linalg.solve(J @ J.T + 1e-3 * np.eye(6), err)
            null = np.eye(7) - J.T @ np.linalg.inv(J @ J.T + 1e-4 * np.eye(6)) @ J
            q = q + step + 0.05 * null @ (HOME_POSTURE - q)
            q = np.clip(q, -JOINT_RANGE + 0.01, JOINT_RANGE - 0.01)
        return q


def _old_orientation_error(R: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    E = R_ref @ R.T
    vee = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    cos = max(-1.0, min(1.0, 0.5 * (np.trace(E) - 1.0)))
    sin = float(np.linalg.norm(vee))
    if sin < 1e-9:
        if cos > 0:
            return vee
        w, v = np.linalg.eigh(0.5 * (E + E.T))
        out: np.ndarray = v[:, int(np.argmax(w))] * np.pi
        return out
    return vee * (np.arctan2(sin, cos) / sin)


@pytest.fixture(scope="module")
def mj() -> _Mujoco:
    return _Mujoco()


@pytest.fixture(scope="module")
def eight() -> np.ndarray:
    return eight_demo(EightSpec(duration_s=20.0, rate_hz=500.0)).y


@pytest.mark.parametrize("holder_length_m", [None, 0.2])
def test_pose_and_jacobian_are_mujocos(holder_length_m: float | None) -> None:
    mj = _Mujoco(holder_length_m)
    rng = np.random.default_rng(1)
    q = rng.uniform(-JOINT_RANGE, JOINT_RANGE, size=(200, 7))
    h = kin.HOLDER_LENGTH_M if holder_length_m is None else holder_length_m
    x, R, J = kin.kinematics(q, h)
    x2, R2 = kin.forward_kinematics(q, h)
    assert x.shape == (200, 3) and R.shape == (200, 3, 3) and J.shape == (200, 6, 7)
    np.testing.assert_array_equal(x, x2)
    np.testing.assert_array_equal(R, R2)
    np.testing.assert_array_equal(J, kin.jacobian(q, h))
    for k in range(q.shape[0]):
        xm, Rm, Jm = mj.pose(q[k])
        np.testing.assert_allclose(x[k], xm, rtol=0, atol=1e-9)
        np.testing.assert_allclose(R[k], Rm, rtol=0, atol=1e-9)
        np.testing.assert_allclose(J[k], Jm, rtol=0, atol=1e-9)


def test_the_straight_arm_adds_up_the_datasheet_offsets() -> None:
    x, R = kin.forward_kinematics(np.zeros((1, 7)), holder_length_m=0.0)
    np.testing.assert_allclose(x[0], [0.0, 0.0, 0.36 + 0.42 + 0.40 + 0.126], atol=1e-12)
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-12)


def test_orientation_error_is_the_rotation_vector() -> None:
    def rot(axis: np.ndarray, angle: float) -> np.ndarray:
        k = axis / np.linalg.norm(axis)
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        out: np.ndarray = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)
        return out

    rng = np.random.default_rng(2)
    axes = rng.normal(size=(20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0.0, 3.0, size=20)
    # R_ref = rot(a, θ) R: the error taking R to R_ref is θ a
    R = np.stack([rot(rng.normal(size=3), 1.0) for _ in range(20)])
    R_ref = np.stack([rot(a, t) @ r for a, t, r in zip(axes, angles, R, strict=True)])
    for k in range(20):
        err = kin.orientation_error(R[k : k + 1], R_ref[k])
        np.testing.assert_allclose(err[0], angles[k] * axes[k], atol=1e-9)
        np.testing.assert_allclose(err[0], _old_orientation_error(R[k], R_ref[k]), atol=1e-12)
    assert np.abs(kin.orientation_error(np.eye(3)[None], np.eye(3))).max() == 0.0
    half = kin.orientation_error(np.eye(3)[None], rot(np.array([0.0, 0.0, 1.0]), np.pi))
    np.testing.assert_allclose(np.abs(half[0]), [0.0, 0.0, np.pi], atol=1e-9)
    with pytest.raises(ValueError, match=r"\(n, 3, 3\)"):
        kin.orientation_error(np.eye(3))


def test_the_ik_gives_what_robot_sims_mujoco_ik_gave(mj: _Mujoco, eight: np.ndarray) -> None:
    start = mj.old_ik(np.array([0.55, 0.0, 0.132]), HOME_POSTURE.copy())
    np.testing.assert_allclose(
        kin.inverse_kinematics(np.array([0.55, 0.0, 0.132]), HOME_POSTURE), start, atol=1e-6
    )
    for target in eight[::1000]:
        old = mj.old_ik(target, start)
        new = kin.inverse_kinematics(target, start)
        np.testing.assert_allclose(new, old, rtol=0, atol=1e-6)
        # (300 iterations of the posture pull leave micrometres: the old IK's too)
        assert np.linalg.norm(kin.forward_kinematics(new[None])[0][0] - target) < 1e-4
    # warm-started along the path, as the old check ran it
    q_old = q_new = start
    for target in eight[::200]:
        q_old = mj.old_ik(target, q_old, 20)
        q_new = kin.inverse_kinematics(target, q_new, 20)
        np.testing.assert_allclose(q_new, q_old, rtol=0, atol=1e-6)


def _null_direction(J: np.ndarray) -> np.ndarray:
    """Unit vectors (n, 7) spanning the kernel of each 6x7 Jacobian."""
    _, _, vt = np.linalg.svd(J)
    out: np.ndarray = vt[:, -1, :]
    return out


def test_the_path_ik_reaches_every_sample_nearest_the_posture(eight: np.ndarray) -> None:
    seed = kin.inverse_kinematics(eight[0], HOME_POSTURE)
    q = kin.joint_path(eight, seed)
    assert q.shape == (eight.shape[0], 7)
    x, R, J = kin.kinematics(q)
    assert np.linalg.norm(x - eight, axis=1).max() < 1e-6
    assert np.linalg.norm(kin.orientation_error(R), axis=1).max() < 1e-6
    # nearest the posture: what is left of (posture - q) is normal to the self-motion
    along = np.einsum("ni,ni->n", _null_direction(J), HOME_POSTURE - q)
    assert np.abs(along).max() < 1e-5
    assert np.abs(HOME_POSTURE - q).max() > 0.1  # (not trivially: the posture is far)
    # continuous: no joint moves more between 2 ms samples than a smooth eight needs
    assert np.abs(np.diff(q, axis=0)).max() < 2e-3
    assert (np.abs(q) <= JOINT_RANGE - kin.IK_RANGE_MARGIN_RAD + 1e-12).all()


def test_the_path_ik_is_a_function_of_the_path_not_its_sampling(eight: np.ndarray) -> None:
    seed = kin.inverse_kinematics(eight[0], HOME_POSTURE)
    q = kin.joint_path(eight, seed)
    np.testing.assert_allclose(kin.joint_path(eight[::5], seed), q[::5], rtol=0, atol=1e-5)
    np.testing.assert_allclose(kin.joint_path(eight[::97], seed), q[::97], rtol=0, atol=1e-5)
    # and the seed only picks the branch: any seed near it gives the same path
    np.testing.assert_allclose(kin.joint_path(eight, HOME_POSTURE), q, rtol=0, atol=1e-5)


def test_the_path_ik_follows_the_branch_it_starts_on() -> None:
    """Around the base from 0 to 160 degrees: A1 follows continuously (never jumps to the
    other side), and from a seed on the flipped branch (leaning back) the path stays there."""
    a = np.linspace(0.0, np.radians(160.0), 4001)
    y = np.column_stack([0.55 * np.cos(a), 0.55 * np.sin(a), np.full_like(a, 0.15)])
    q = kin.joint_path(y, HOME_POSTURE)
    assert np.linalg.norm(kin.forward_kinematics(q)[0] - y, axis=1).max() < 1e-6
    np.testing.assert_allclose(q[:, 0], a, atol=0.05)  # A1 turns with the arc
    assert np.abs(np.diff(q, axis=0)).max() < 5e-3
    behind = np.array([-0.5, 0.0, 0.15])
    flipped = kin.inverse_kinematics(behind, kin.inverse_kinematics(y[0], HOME_POSTURE))
    assert np.linalg.norm(kin.forward_kinematics(flipped[None])[0][0] - behind) < 1e-4
    line = np.linspace(behind, behind + np.array([0.0, 0.1, 0.0]), 500)
    q_line = kin.joint_path(line, flipped)
    assert np.linalg.norm(kin.forward_kinematics(q_line)[0] - line, axis=1).max() < 1e-6
    assert np.sign(q_line[:, 3]).tolist() == [np.sign(flipped[3])] * 500


def test_a_still_path_and_a_single_sample() -> None:
    y = np.tile([0.55, 0.0, 0.13], (50, 1))
    q = kin.joint_path(y, HOME_POSTURE)
    assert np.abs(q - q[0]).max() < 1e-9
    one = kin.joint_path(y[:1], HOME_POSTURE)
    np.testing.assert_allclose(one[0], q[0], atol=1e-9)


def test_bad_input_is_refused_with_what_was_expected() -> None:
    with pytest.raises(ValueError, match=r"\(n, 7\)"):
        kin.forward_kinematics(np.zeros(7))
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        kin.joint_path(np.zeros((4, 2)), HOME_POSTURE)
    with pytest.raises(ValueError, match=r"seed of shape \(7,\)"):
        kin.joint_path(np.zeros((4, 3)), np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        kin.joint_path(np.full((4, 3), np.nan), HOME_POSTURE)
