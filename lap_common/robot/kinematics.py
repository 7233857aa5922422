"""Kinematics of the iiwa 14 with the project's pen holder, in pure numpy (no simulator).

The chain is the datasheet's (:mod:`lap_common.robot.iiwa14`): seven revolute joints on
straight links, then the flange and the holder; the TCP is the marker's nominal tip,
:data:`~lap_common.robot.iiwa14.HOLDER_LENGTH_M` beyond the flange along the tool axis.
robot-sim's MuJoCo model is built from the same figures; this module reproduces its
``tcp`` site and ``mj_jacSite`` to rounding (tested against MuJoCo).

Everything is batched over samples: ``q`` is (n, 7) rad, positions (n, 3) m, rotations
(n, 3, 3) (the TCP frame's axes as columns, world frame), Jacobians (n, 6, 7) with the
linear rows first (m/rad), then the angular ones (rad/rad), in the world frame.
(Internally the samples run along the last axis, so that every operation is one
contiguous pass over them.)

Inverse kinematics puts the tool in a full pose: the position and an orientation (by
default the tool pointing down, :data:`TOOL_DOWN`; a full-pose path gives one per
sample, unit quaternions scalar last ``(x, y, z, w)`` as in
:mod:`lap_common.core.rotation`), and resolves the arm's one redundant degree of
freedom (the elbow's swivel) toward ``posture`` (default
:data:`~lap_common.robot.iiwa14.HOME_POSTURE`):

- :func:`inverse_kinematics`, one target: damped least squares with a null-space pull
  toward the posture, clamped inside the ranges (robot-sim's IK, e.g. for its start pose).
- :func:`joint_path`, a whole path at once: at every sample the configuration nearest
  the posture among those reaching it (on the seed's branch), so that the joint path is
  a function of the TCP path alone, whatever its sampling or timing: the executor plans
  on the joint path the robot's check finds. Sequential on a coarse subset of the
  samples (that keeps the branch), then Gauss-Newton iterations over many samples at
  once, seeded by interpolation between solutions already found.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from lap_common.core.rotation import quat_to_matrix
from lap_common.robot.iiwa14 import (
    AXES,
    FLANGE_OFFSET,
    HOLDER_LENGTH_M,
    HOME_POSTURE,
    JOINT_OFFSETS,
    JOINT_RANGE,
    TOOL_DOWN,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: The IKs keep the joints this far inside their ranges, rad.
IK_RANGE_MARGIN_RAD = 0.01
#: Damping λ² of the single-target IK's step J^T (J J^T + λ² I)^-1 e.
IK_DAMPING = 1e-3
#: Damping of the single-target IK's null-space projector.
NULL_DAMPING = 1e-4
#: Fraction of the way to the posture the single-target IK moves per iteration.
NULL_GAIN = 0.05
#: The single-target IK stops when the pose error (m and rad together) is below this.
IK_TOLERANCE = 1e-7
#: The path IK solves one after the other samples this far apart along the path, m ...
COARSE_STEP_M = 0.05
#: ... at most this many (a very long or jagged path: farther apart).
MAX_COARSE = 1000
#: Then, batched, samples this many times closer (seeded from the coarse solutions);
#: then all the others (seeded from those).
REFINE = 10
#: Largest joint step of one Gauss-Newton iteration of the path IK, rad (far from the
#: solution the linearisation is poor; smaller steps converge).
MAX_STEP_RAD = 0.25
#: Regularisation of the path IK's Gauss-Newton step (keeps J J^T invertible); small
#: enough that it leaves a pose error of nanometres.
PATH_DAMPING = 1e-10
#: A sample of the path has converged when its last step is below this, rad (the
#: iterations converge tenfold per step near the solution: an error of 1e-7 rad).
PATH_TOLERANCE_RAD = 1e-6
#: ... and at a coarse sample (polished again with the finer ones), rad.
COARSE_TOLERANCE_RAD = 1e-4
#: Path length a radian of the tool's rotation counts for when the path IK spaces its
#: samples (a pose path that only turns the tool still gets coarse samples), m/rad.
ROTATION_LENGTH_M = 0.1
#: Iterations of the path IK at most, per sample.
PATH_ITERATIONS = 30
#: The batched iterations run over this many samples at a time (the arrays stay in the
#: processor's cache: several times faster than over 10 000 at once).
CHUNK = 1024

_Z_AXIS = [bool(a[2] != 0) for a in AXES]  # the joint turns about its link's z (else y)
_SIGN = [float(a[2] if a[2] != 0 else a[1]) for a in AXES]
_I6 = np.eye(6)
_I7 = np.eye(7)


# ------------------------------------------------------------------ forward kinematics


def _chain(qt: FloatArray, holder_length_m: float) -> tuple[FloatArray, ...]:
    """Samples last: ``qt`` (7, n) rad → TCP (3, n), its frame's axes X, Y, Z (3, n)
    each, the joint origins (7, 3, n) and the joints' world axes (7, 3, n)."""
    n = qt.shape[1]
    c, s = np.cos(qt), np.sin(qt)
    X = np.zeros((3, n))
    Y = np.zeros((3, n))
    Z = np.zeros((3, n))
    X[0] = Y[1] = Z[2] = 1.0
    p = np.zeros((3, n))
    origins = np.empty((7, 3, n))
    axes = np.empty((7, 3, n))
    for i in range(7):
        p += JOINT_OFFSETS[i] * Z  # the joint sits on the previous link's axis
        origins[i] = p
        ci = c[i]
        si = s[i] if _SIGN[i] > 0 else -s[i]  # about -y by q is about y by -q
        if _Z_AXIS[i]:
            axes[i] = _SIGN[i] * Z
            X, Y = ci * X + si * Y, ci * Y - si * X  # R @ Rz(q)
        else:
            axes[i] = _SIGN[i] * Y
            X, Z = ci * X - si * Z, si * X + ci * Z  # R @ Ry(q)
    x = p + (FLANGE_OFFSET + holder_length_m) * Z
    return x, X, Y, Z, origins, axes


def _jacobian_t(x: FloatArray, origins: FloatArray, axes: FloatArray) -> FloatArray:
    """(6, 7, n): column i is [a_i × (x - o_i); a_i] (samples last)."""
    r = x[None] - origins
    J = np.empty((6, 7, x.shape[1]))
    J[0] = axes[:, 1] * r[:, 2] - axes[:, 2] * r[:, 1]
    J[1] = axes[:, 2] * r[:, 0] - axes[:, 0] * r[:, 2]
    J[2] = axes[:, 0] * r[:, 1] - axes[:, 1] * r[:, 0]
    J[3:] = axes.transpose(1, 0, 2)
    return J


def _joints_t(q: FloatArray) -> FloatArray:
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != 7:
        raise ValueError(f"expected joint angles of shape (n, 7), got {q.shape}")
    return np.ascontiguousarray(q.T)


def _rotation(X: FloatArray, Y: FloatArray, Z: FloatArray) -> FloatArray:
    R = np.empty((X.shape[1], 3, 3))
    R[..., 0], R[..., 1], R[..., 2] = X.T, Y.T, Z.T
    return R


def forward_kinematics(
    q: FloatArray, holder_length_m: float = HOLDER_LENGTH_M
) -> tuple[FloatArray, FloatArray]:
    """TCP pose of joint angles ``q``.

    Parameters
    ----------
    q : array, shape (n, 7)
        Joint angles, rad.
    holder_length_m : float
        Flange → TCP along the tool axis, m (0: the flange).

    Returns
    -------
    x : array, shape (n, 3)
        TCP position in the base frame, m.
    R : array, shape (n, 3, 3)
        TCP orientation: its frame's axes as columns.
    """
    x, X, Y, Z, _, _ = _chain(_joints_t(q), holder_length_m)
    return np.ascontiguousarray(x.T), _rotation(X, Y, Z)


def kinematics(
    q: FloatArray, holder_length_m: float = HOLDER_LENGTH_M
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """TCP position, rotation and geometric Jacobian of joint angles ``q``.

    Parameters
    ----------
    q : array, shape (n, 7)
        Joint angles, rad.
    holder_length_m : float
        Flange → TCP along the tool axis, m.

    Returns
    -------
    x : array, shape (n, 3)
        TCP position, m.
    R : array, shape (n, 3, 3)
        TCP orientation (axes as columns).
    J : array, shape (n, 6, 7)
        Maps joint velocities (rad/s) to the TCP's linear (rows 0-2, m/s) and angular
        (rows 3-5, rad/s) velocity in the world frame: column ``i`` is
        ``[a_i × (x - o_i); a_i]`` for joint ``i``'s axis ``a_i`` through ``o_i``
        (MuJoCo's ``mj_jacSite`` of the ``tcp`` site).
    """
    x, X, Y, Z, origins, axes = _chain(_joints_t(q), holder_length_m)
    J = _jacobian_t(x, origins, axes).transpose(2, 0, 1)
    return np.ascontiguousarray(x.T), _rotation(X, Y, Z), np.ascontiguousarray(J)


def jacobian(q: FloatArray, holder_length_m: float = HOLDER_LENGTH_M) -> FloatArray:
    """Geometric Jacobian (n, 6, 7) of the TCP at ``q`` (n, 7) rad; see :func:`kinematics`."""
    return kinematics(q, holder_length_m)[2]


# ------------------------------------------------------------------- orientation error


def _orientation_error_t(E: FloatArray) -> FloatArray:
    """Rotation vectors (3, n) of the rotations ``E`` (3, 3, n) (samples last)."""
    vee = 0.5 * np.stack([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    cos = np.clip(0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0), -1.0, 1.0)
    sin = np.sqrt(vee[0] * vee[0] + vee[1] * vee[1] + vee[2] * vee[2])
    small = sin < 1e-9
    scale = np.ones_like(sin)
    np.divide(np.arctan2(sin, cos), sin, out=scale, where=~small)
    out: FloatArray = vee * scale
    for k in np.flatnonzero(small & (cos <= 0)):  # half a turn: the axis is E's eigenvector
        Ek = E[:, :, k]
        w, v = np.linalg.eigh(0.5 * (Ek + Ek.T))
        out[:, k] = v[:, int(np.argmax(w))] * math.pi
    return out


def orientation_error(R: FloatArray, R_ref: FloatArray = TOOL_DOWN) -> FloatArray:
    """Rotation vectors taking ``R`` to ``R_ref`` (axis times angle, world frame).

    Parameters
    ----------
    R : array, shape (n, 3, 3)
        Orientations (axes as columns).
    R_ref : array, shape (3, 3) or (n, 3, 3)
        The orientation wanted (default: the tool pointing down), or one per sample.

    Returns
    -------
    array, shape (n, 3)
        rad. For a half turn (axis ambiguous) the axis of ``R_ref R^T``'s eigenvalue 1.
    """
    R = np.asarray(R, dtype=float)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"expected rotations of shape (n, 3, 3), got {R.shape}")
    R_ref = np.asarray(R_ref, dtype=float)
    if R_ref.ndim == 3:
        E = np.einsum("nak,nbk->abn", R_ref, R)  # R_ref R^T per sample
    else:
        E = np.einsum("ak,nbk->abn", R_ref, R)
    return np.ascontiguousarray(_orientation_error_t(E).T)


def _tool_down_error_t(
    X: FloatArray, Y: FloatArray, Z: FloatArray, Rt: FloatArray | None = None
) -> FloatArray:
    """(3, n) orientation error of the TCP frames (X, Y, Z) to :data:`TOOL_DOWN`, or to
    the orientations ``Rt`` (3, 3, n) (samples last) of a full-pose path."""
    if Rt is None:
        E = np.einsum("ak,kbn->abn", TOOL_DOWN, np.stack([X, Y, Z]))
    else:
        E = np.einsum("akn,kbn->abn", Rt, np.stack([X, Y, Z]))
    return _orientation_error_t(E)


def orientation_matrices(orientation: FloatArray, n: int) -> FloatArray:
    """Rotation matrices (n, 3, 3) of a path's orientations (n, 4), unit quaternions
    scalar last (x, y, z, w); normalised here. Raises ValueError on a bad shape, a
    non-finite value or a quaternion of (nearly) zero norm."""
    quat = np.asarray(orientation, dtype=float)
    if quat.shape != (n, 4):
        raise ValueError(
            f"expected orientations of shape ({n}, 4) (qx, qy, qz, qw), got {quat.shape}"
        )
    if not np.isfinite(quat).all():
        raise ValueError("NaN or infinite value in the orientations")
    norm = np.linalg.norm(quat, axis=1)
    if (norm < 1e-6).any():
        raise ValueError(f"orientation {int(np.argmax(norm < 1e-6))} is not a unit quaternion")
    return quat_to_matrix(quat / norm[:, None])


# ------------------------------------------------------------------- inverse kinematics


_TOOL_DOWN_ROWS = [[float(v) for v in row] for row in TOOL_DOWN]


def _error_and_jacobian(
    q: FloatArray, goal: FloatArray, holder_length_m: float, R_ref: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """One configuration in Python floats (a tenth of the time of numpy calls on arrays
    of 3): the pose error (6,) to ``goal`` with the tool down (or in the orientation
    ``R_ref`` (3, 3)) and the Jacobian (6, 7)."""
    px, py, pz = 0.0, 0.0, 0.0
    X, Y, Z = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]
    origins: list[tuple[float, float, float]] = []
    axes: list[tuple[float, float, float]] = []
    for i, qi in enumerate(q.tolist()):
        off = float(JOINT_OFFSETS[i])
        px, py, pz = px + off * Z[0], py + off * Z[1], pz + off * Z[2]
        origins.append((px, py, pz))
        c, sn = math.cos(qi), _SIGN[i] * math.sin(qi)
        if _Z_AXIS[i]:
            axes.append((_SIGN[i] * Z[0], _SIGN[i] * Z[1], _SIGN[i] * Z[2]))
            X, Y = (
                [c * a + sn * b for a, b in zip(X, Y, strict=True)],
                [c * b - sn * a for a, b in zip(X, Y, strict=True)],
            )
        else:
            axes.append((_SIGN[i] * Y[0], _SIGN[i] * Y[1], _SIGN[i] * Y[2]))
            X, Z = (
                [c * a - sn * b for a, b in zip(X, Z, strict=True)],
                [sn * a + c * b for a, b in zip(X, Z, strict=True)],
            )
    reach = FLANGE_OFFSET + holder_length_m
    x = (px + reach * Z[0], py + reach * Z[1], pz + reach * Z[2])
    J = np.empty((6, 7))
    for i, ((ox, oy, oz), (ax, ay, az)) in enumerate(zip(origins, axes, strict=True)):
        rx, ry, rz = x[0] - ox, x[1] - oy, x[2] - oz
        J[:, i] = (ay * rz - az * ry, az * rx - ax * rz, ax * ry - ay * rx, ax, ay, az)
    cols = (X, Y, Z)
    T = _TOOL_DOWN_ROWS if R_ref is None else [[float(v) for v in row] for row in R_ref]
    E = [[sum(T[a][k] * cols[k][b] for k in range(3)) for b in range(3)] for a in range(3)]
    vee = (
        0.5 * (E[2][1] - E[1][2]),
        0.5 * (E[0][2] - E[2][0]),
        0.5 * (E[1][0] - E[0][1]),
    )
    err = np.empty(6)
    err[:3] = (goal[0] - x[0], goal[1] - x[1], goal[2] - x[2])
    sin = math.sqrt(vee[0] ** 2 + vee[1] ** 2 + vee[2] ** 2)
    cos = max(-1.0, min(1.0, 0.5 * (E[0][0] + E[1][1] + E[2][2] - 1.0)))
    if sin >= 1e-9:
        scale = math.atan2(sin, cos) / sin
        err[3:] = (vee[0] * scale, vee[1] * scale, vee[2] * scale)
    elif cos > 0:
        err[3:] = vee
    else:  # half a turn
        err[3:] = _orientation_error_t(np.array(E)[:, :, None])[:, 0]
    return err, J


def inverse_kinematics(
    target: FloatArray,
    seed: FloatArray,
    iterations: int = 300,
    *,
    posture: FloatArray = HOME_POSTURE,
    holder_length_m: float = HOLDER_LENGTH_M,
    R_ref: FloatArray | None = None,
) -> FloatArray:
    """Joint angles putting the TCP at ``target`` with the tool pointing down (or in the
    orientation ``R_ref``).

    Damped least squares from ``seed``: each iteration steps
    ``J^T (J J^T + λ² I)^-1 e`` on the pose error ``e`` (λ² = :data:`IK_DAMPING`: bounded
    near singularities) plus :data:`NULL_GAIN` of the way toward ``posture`` in the
    null space of ``J`` (the elbow's swivel, which does not move the TCP), clamped
    :data:`IK_RANGE_MARGIN_RAD` inside the joint ranges; it stops when the pose error is
    below :data:`IK_TOLERANCE` or after ``iterations``.

    Parameters
    ----------
    target : array, shape (3,)
        TCP position, m.
    seed : array, shape (7,)
        Joint angles to start from, rad (the result stays on their branch).
    iterations : int
        At most this many iterations.
    posture : array, shape (7,)
        Where the redundant joint is pulled, rad.
    holder_length_m : float
        Flange → TCP, m.
    R_ref : array, shape (3, 3), optional
        The tool's orientation (axes as columns); default :data:`TOOL_DOWN`.

    Returns
    -------
    array, shape (7,)
        Joint angles, rad. Not checked: compare their forward kinematics with ``target``.
    """
    goal = np.asarray(target, dtype=float).reshape(3)
    q = np.array(seed, dtype=float).reshape(7)
    posture = np.asarray(posture, dtype=float)
    hi = JOINT_RANGE - IK_RANGE_MARGIN_RAD
    for _ in range(iterations):
        err, J = _error_and_jacobian(q, goal, holder_length_m, R_ref)
        if np.linalg.norm(err) < IK_TOLERANCE:
            break
        JJt = J @ J.T
        step = J.T @ np.linalg.solve(JJt + IK_DAMPING * _I6, err)
        null = _I7 - J.T @ np.linalg.inv(JJt + NULL_DAMPING * _I6) @ J
        q = np.clip(q + step + NULL_GAIN * (null @ (posture - q)), -hi, hi)
    return q


def _cholesky_solve_t(A: FloatArray, b: FloatArray) -> FloatArray:
    """Solve ``A w = b`` for symmetric positive (semi-)definite ``A`` (6, 6, n), ``b``
    (6, n), samples last: Cholesky written out over the samples (one pass per entry,
    much faster than a batched LAPACK call on 6x6 systems). Pivots are kept >= the
    diagonal regularisation (a rank-deficient J gives large but finite steps)."""
    m = A.shape[0]
    L: list[list[FloatArray]] = [[] for _ in range(m)]
    for i in range(m):
        for j in range(i + 1):
            acc = A[i, j].copy()
            for k in range(j):
                acc -= L[i][k] * L[j][k]
            if i == j:
                L[i].append(np.sqrt(np.maximum(acc, PATH_DAMPING)))
            else:
                L[i].append(acc / L[j][j])
    z: list[FloatArray] = []
    for i in range(m):
        acc = b[i].copy()
        for k in range(i):
            acc -= L[i][k] * z[k]
        z.append(acc / L[i][i])
    w: list[FloatArray] = [np.empty(0)] * m
    for i in reversed(range(m)):
        acc = z[i].copy()
        for k in range(i + 1, m):
            acc -= L[k][i] * w[k]
        w[i] = acc / L[i][i]
    return np.stack(w)


def _least_distance_step(J: FloatArray, e: FloatArray, d: FloatArray) -> FloatArray:
    """The step (7, m) ``d + J^T (J J^T)^-1 (e - J d)``: of all steps that remove the
    linearised pose error ``e`` (6, m), the one ending nearest ``d`` (7, m) away. ``J``
    (6, 7, m); samples last."""
    rhs = e - np.einsum("ajn,jn->an", J, d)
    A = np.einsum("ajn,bjn->abn", J, J)
    A += PATH_DAMPING * _I6[:, :, None]
    if J.shape[2] >= 16:
        w = _cholesky_solve_t(A, rhs)
    else:  # a few samples: LAPACK's call overhead is the smaller
        w = np.linalg.solve(A.transpose(2, 0, 1), rhs.T[..., None])[..., 0].T
    out: FloatArray = d + np.einsum("ajn,an->jn", J, w)
    return out


def _nearest_step(
    qt: FloatArray,
    yt: FloatArray,
    posture: FloatArray,
    holder_length_m: float,
    Rt: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """One Gauss-Newton step toward the configuration nearest ``posture`` that puts the
    TCP at ``yt`` with the tool down: the least-distance solution of the linearised
    constraint (:func:`_least_distance_step` with ``d = posture - q``). Its fixed points
    have ``e = 0`` and ``posture - q`` normal to the self-motion. A joint the step would
    take out of its range is held at the bound and the others solve without it (so a
    target reachable with that joint at its bound is still reached).

    Samples last: ``qt`` (7, m) rad, ``yt`` (3, m) m, ``Rt`` (3, 3, m) the orientations
    (None: the tool down). Returns the new ``qt`` (the step
    limited to :data:`MAX_STEP_RAD`, clamped inside the ranges) and each sample's step
    size (m,), rad.
    """
    x, X, Y, Z, origins, axes = _chain(qt, holder_length_m)
    J = _jacobian_t(x, origins, axes)
    e = np.concatenate([yt - x, _tool_down_error_t(X, Y, Z, Rt)])
    d = posture[:, None] - qt
    step = _least_distance_step(J, e, d)
    hi = (JOINT_RANGE - IK_RANGE_MARGIN_RAD)[:, None]
    out = np.abs(qt + step) > hi
    hit = np.flatnonzero(out.any(axis=0))
    if hit.size:
        held = out[:, hit]
        free = ~held
        to_bound = (np.clip(qt[:, hit] + step[:, hit], -hi, hi) - qt[:, hit]) * held
        Jh = J[:, :, hit]
        eh = e[:, hit] - np.einsum("ajn,jn->an", Jh, to_bound)  # what the others must do
        step[:, hit] = _least_distance_step(Jh * free[None], eh, d[:, hit] * free) * free
        step[:, hit] += to_bound
    size = np.abs(step).max(axis=0)
    step *= MAX_STEP_RAD / np.maximum(size, MAX_STEP_RAD)
    q_new = np.clip(qt + step, -hi, hi)
    return q_new, np.abs(q_new - qt).max(axis=0)


def _nearest_one(
    q: FloatArray,
    goal: FloatArray,
    posture: FloatArray,
    holder_length_m: float,
    iterations: int,
    tolerance_rad: float,
    R_ref: FloatArray | None = None,
) -> FloatArray:
    """:func:`_nearest_step` iterated for one sample ``q`` (7,) to ``goal`` (3,) (in the
    orientation ``R_ref``, default the tool down), with the kinematics in Python floats
    (the sequential part of :func:`joint_path`)."""
    hi = JOINT_RANGE - IK_RANGE_MARGIN_RAD
    for _ in range(iterations):
        e, J = _error_and_jacobian(q, goal, holder_length_m, R_ref)
        d = posture - q
        step = d + J.T @ np.linalg.solve(J @ J.T + PATH_DAMPING * _I6, e - J @ d)
        out = np.abs(q + step) > hi
        if out.any():  # hold those joints at the bound, the others solve without them
            free = ~out
            to_bound = (np.clip(q + step, -hi, hi) - q) * out
            Jf, df = J * free, d * free
            rhs = e - J @ to_bound - Jf @ df
            step = (df + Jf.T @ np.linalg.solve(Jf @ Jf.T + PATH_DAMPING * _I6, rhs)) * free
            step += to_bound
        size = float(np.abs(step).max())
        if size > MAX_STEP_RAD:
            step *= MAX_STEP_RAD / size
        q_new = np.clip(q + step, -hi, hi)
        moved = float(np.abs(q_new - q).max())
        q = q_new
        if moved <= tolerance_rad:
            break
    return q


def _nearest(
    qt: FloatArray,
    yt: FloatArray,
    posture: FloatArray,
    holder_length_m: float,
    iterations: int = PATH_ITERATIONS,
    tolerance_rad: float = PATH_TOLERANCE_RAD,
    Rt: FloatArray | None = None,
) -> FloatArray:
    """Iterate :func:`_nearest_step` on seeds ``qt`` (7, m) for targets ``yt`` (3, m)
    (orientations ``Rt`` (3, 3, m), None: the tool down) until each one's step is below
    ``tolerance_rad`` (or ``iterations`` ran)."""
    qt = qt.copy()
    for start in range(0, qt.shape[1], CHUNK):
        active = np.arange(start, min(start + CHUNK, qt.shape[1]))
        for _ in range(iterations):
            R_active = None if Rt is None else Rt[:, :, active]
            q_new, size = _nearest_step(
                qt[:, active], yt[:, active], posture, holder_length_m, R_active
            )
            qt[:, active] = q_new
            active = active[size > tolerance_rad]
            if active.size == 0:
                break
    return qt


def _marks(arc: FloatArray, step: float) -> IntArray:
    """Indices of the samples where the path length ``arc`` (n,) passes a multiple of
    ``step``, with the first and the last sample: increasing, with increasing ``arc``
    (but for the last, which may repeat the one before on a path that ends still)."""
    marks = np.floor(arc / step)
    idx = np.flatnonzero(np.diff(marks) > 0) + 1
    out: IntArray = np.unique(np.concatenate([[0], idx, [arc.size - 1]]))
    return out


def _interpolate(at: FloatArray, knots: FloatArray, values: FloatArray) -> FloatArray:
    """Cubic Hermite interpolation (finite-difference slopes) of ``values`` (7, k) at the
    strictly increasing ``knots`` (k,), evaluated at ``at`` (m,): (7, m). Linear with
    two knots."""
    k = knots.size
    if k < 3:
        return np.stack([np.interp(at, knots, v) for v in values])
    h = np.diff(knots)
    delta = np.diff(values, axis=1) / h
    slope = np.empty_like(values)
    slope[:, 1:-1] = (delta[:, :-1] * h[1:] + delta[:, 1:] * h[:-1]) / (h[:-1] + h[1:])
    slope[:, 0], slope[:, -1] = delta[:, 0], delta[:, -1]
    i = np.clip(np.searchsorted(knots, at, side="right") - 1, 0, k - 2)
    hi = h[i]
    t = (at - knots[i]) / hi
    t2, t3 = t * t, t * t * t
    return (
        (2 * t3 - 3 * t2 + 1) * values[:, i]
        + (t3 - 2 * t2 + t) * hi * slope[:, i]
        + (-2 * t3 + 3 * t2) * values[:, i + 1]
        + (t3 - t2) * hi * slope[:, i + 1]
    )


def joint_path(
    y: FloatArray,
    seed: FloatArray,
    *,
    posture: FloatArray = HOME_POSTURE,
    holder_length_m: float = HOLDER_LENGTH_M,
    orientation: FloatArray | None = None,
) -> FloatArray:
    """Joint angles along a TCP path with the tool pointing down (or along a full-pose
    path: ``orientation`` per sample), all samples at once.

    At every sample, the configuration nearest ``posture`` (Euclidean, in joint space)
    among those putting the TCP there with the tool down, on the branch reached from
    ``seed``: a function of the position alone, so that any sampling or timing of the
    same path gives the same joint path (the speeds the executor plans are those the
    robot's check finds).

    How: the first sample from ``seed`` (if that does not reach it, from
    :func:`inverse_kinematics` from ``seed``, else from ``posture``); then the samples
    every :data:`COARSE_STEP_M` of path length one after the other, each from the last
    two (continuity: the branch is kept); then Gauss-Newton iterations
    (:func:`_nearest_step`) over all samples :data:`REFINE` times closer together at
    once, then over all the others, each seeded by cubic interpolation (in path length)
    between the solutions around it.

    Parameters
    ----------
    y : array, shape (n, 3)
        TCP positions, m.
    seed : array, shape (7,)
        Joint angles near the first sample's solution, rad (e.g. the robot's joints).
    posture : array, shape (7,)
        The posture the redundancy is resolved toward, rad.
    holder_length_m : float
        Flange → TCP, m.
    orientation : array, shape (n, 4), optional
        The tool's orientation at each sample: unit quaternions, scalar last
        (x, y, z, w). Default: the tool pointing down throughout. Samples are spaced
        for the sequential pass by path length plus :data:`ROTATION_LENGTH_M` per
        radian the tool turns.

    Returns
    -------
    array, shape (n, 7)
        Joint angles, rad, clamped :data:`IK_RANGE_MARGIN_RAD` inside the ranges. Where a
        sample cannot be reached their forward kinematics miss it: check them.
    """
    y = np.asarray(y, dtype=float)
    if y.ndim != 2 or y.shape[1] != 3 or y.shape[0] < 1:
        raise ValueError(f"expected TCP positions of shape (n, 3), got {y.shape}")
    seed = np.asarray(seed, dtype=float)
    if seed.shape != (7,):
        raise ValueError(f"expected a seed of shape (7,), got {seed.shape}")
    if not (np.isfinite(y).all() and np.isfinite(seed).all()):
        raise ValueError("NaN or infinite value in the path or the seed")
    posture = np.asarray(posture, dtype=float)
    n = y.shape[0]
    R = None if orientation is None else orientation_matrices(orientation, n)
    Rt = None if R is None else np.ascontiguousarray(R.transpose(1, 2, 0))
    yt = np.ascontiguousarray(y.T)
    qt = np.empty((7, n))
    done = np.zeros(n, dtype=bool)

    def solve(
        idx: IntArray,
        seeds: FloatArray,
        iterations: int = PATH_ITERATIONS,
        tolerance_rad: float = PATH_TOLERANCE_RAD,
    ) -> None:
        R_idx = None if Rt is None else Rt[:, :, idx]
        qt[:, idx] = _nearest(
            seeds, yt[:, idx], posture, holder_length_m, iterations, tolerance_rad, R_idx
        )
        done[idx] = True

    def solve_one(i: int, seed_q: FloatArray, iterations: int, tolerance_rad: float) -> bool:
        """Solve sample ``i`` from ``seed_q``; False if it misses the sample."""
        R_i = None if R is None else R[i]
        q = _nearest_one(seed_q, y[i], posture, holder_length_m, iterations, tolerance_rad, R_i)
        qt[:, i] = q
        done[i] = True
        x, Rq = forward_kinematics(q[None], holder_length_m)
        if R_i is not None and float(np.linalg.norm(orientation_error(Rq, R_i))) > 1e-3:
            return False
        return bool(np.linalg.norm(x[0] - y[i]) <= 1e-4)

    reached = solve_one(0, seed, 100, PATH_TOLERANCE_RAD)
    for start in (seed, posture):
        if reached:
            break
        # far from the seed (Gauss-Newton's steps pulled toward the posture fail there):
        # the robust IK first, from the seed, else (e.g. after free-drive) the posture
        q0 = inverse_kinematics(
            y[0],
            start,
            posture=posture,
            holder_length_m=holder_length_m,
            R_ref=None if R is None else R[0],
        )
        reached = solve_one(0, q0, 100, PATH_TOLERANCE_RAD)
    steps = np.linalg.norm(np.diff(y, axis=0), axis=1)
    if R is not None:  # the angle turned between samples: acos((tr(R_i^T R_i+1) - 1) / 2)
        tr = np.einsum("nab,nab->n", R[:-1], R[1:])
        steps = steps + ROTATION_LENGTH_M * np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    step = max(COARSE_STEP_M, float(arc[-1]) / MAX_COARSE)
    coarse = _marks(arc, step)
    for k in range(1, coarse.size):
        i, prev = int(coarse[k]), int(coarse[k - 1])
        # predicted from the last two (the path is smooth at this scale), then corrected
        guess = 2.0 * qt[:, prev] - qt[:, int(coarse[k - 2])] if k > 1 else qt[:, prev]
        if not solve_one(i, guess, PATH_ITERATIONS, COARSE_TOLERANCE_RAD):
            solve_one(i, qt[:, prev].copy(), PATH_ITERATIONS, COARSE_TOLERANCE_RAD)
    for spacing in (step / REFINE, 0.0):
        # the finer level includes the coarse samples (polished from where they are)
        todo = _marks(arc, spacing) if spacing > 0.0 else np.flatnonzero(~done)
        if todo.size == 0:
            continue
        known = np.flatnonzero(done)
        knots, first = np.unique(arc[known], return_index=True)  # a still path repeats arc
        solve(todo, _interpolate(arc[todo], knots, qt[:, known[first]]))
    return np.ascontiguousarray(qt.T)
