"""Position mode's per-step arithmetic, compiled (Numba): the 1 kHz loop's hot path.

The control laws of :mod:`services.robot_sim.control` run 1000 times per simulated
second. Written as numpy calls on 6- and 7-vectors, every call costs about half a
microsecond of interpreter and dispatch overhead, whatever the size of the arrays; the
differential IK and the computed-torque law are some thirty such calls, which left the
simulator at about 30 µs per step, most of it overhead. Compiled, each is one call
(a few microseconds), and the MuJoCo routines around them (kinematics, Jacobian, mass
matrix products) stay MuJoCo's own.

Both are pure functions over the arrays they are given (outputs written in place, as
the loop allocates nothing). They are compiled at their first call and cached beside
this file or in the user's cache (``$NUMBA_CACHE_DIR`` overrides both); where neither
can be written (a read-only install, a user without a home) they are compiled at each
start instead, about two seconds.

Rows of the joint state ``S`` (8, 7): see :data:`ROWS`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit

log = logging.getLogger(__name__)

#: rows of the position mode's joint state S (8, 7): commanded q (rad), dq (rad/s),
#: ddq (rad/s²), the error integral (rad·s), measured q, measured dq, the new commanded
#: dq of this step, the posture the redundant joint is pulled to (rad)
Q, DQ, DDQ, INT, QM, DQM, DQN, POSTURE = range(8)
ROWS = 8
#: rows of the coefficient matrix C (5, 8): each a linear combination of S's rows
C_INT, C_ACC, C_NEXT, C_FF, C_NULL = range(5)


def compiled(fn: Callable[..., Any]) -> Any:
    """``fn`` compiled in nopython mode, its machine code cached on disk where a cache
    directory can be written (numba raises at decoration when none can)."""
    # error_model "numpy": a division by zero gives inf/NaN like numpy's and MuJoCo's
    # arithmetic (the simulator then stops on MuJoCo's instability warning), not an
    # exception inside the control law
    try:
        return njit(cache=True, error_model="numpy")(fn)
    except RuntimeError as exc:  # "cannot cache function ...: no locator available"
        log.info("compiling %s at each start: %s", fn.__name__, exc)
        return njit(error_model="numpy")(fn)


@compiled
def _combine(c: np.ndarray, S: np.ndarray, out: np.ndarray) -> None:
    """out (7,) = c (8,) @ S (8, 7)."""
    for j in range(7):
        acc = 0.0
        for i in range(S.shape[0]):
            acc += c[i] * S[i, j]
        out[j] = acc


@compiled
def rotation_error(R_ref: np.ndarray, xmat: np.ndarray, out: np.ndarray) -> None:
    """The rotation (3,) rad that takes ``xmat`` (9,) (row-major) to ``R_ref`` (3, 3), as
    axis times angle, into ``out``: the one of :func:`services.robot_sim.control.
    orientation_error` (a half turn included: its axis from ``(E + I) / 2 = a a^T``)."""
    E = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            r = 3 * j  # E = R_ref R^T: row j of R is xmat[3j : 3j + 3]
            E[i, j] = R_ref[i, 0] * xmat[r] + R_ref[i, 1] * xmat[r + 1] + R_ref[i, 2] * xmat[r + 2]
    vx, vy, vz = 0.5 * (E[2, 1] - E[1, 2]), 0.5 * (E[0, 2] - E[2, 0]), 0.5 * (E[1, 0] - E[0, 1])
    cos = min(1.0, max(-1.0, 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)))
    sin = math.sqrt(vx * vx + vy * vy + vz * vz)
    if sin >= 1e-9:
        k = math.atan2(sin, cos) / sin
        out[0], out[1], out[2] = vx * k, vy * k, vz * k
    elif cos > 0:  # no rotation
        out[0], out[1], out[2] = vx, vy, vz
    else:  # half a turn about a: E = 2 a a^T - I
        i = 0
        for m in range(1, 3):
            if E[m, m] > E[i, i]:
                i = m
        d = math.sqrt(max(0.5 * (E[i, i] + 1.0), 1e-300))
        for m in range(3):
            a = (0.25 * (E[m, i] + E[i, m]) + (0.5 if m == i else 0.0)) / d
            out[m] = a * math.pi


@compiled
def slerp_into(
    q0: np.ndarray, omega: np.ndarray, tau: float, rate: float, R: np.ndarray, w: np.ndarray
) -> None:
    """The orientation ``Exp(omega tau) ⊗ q0`` as a rotation matrix into ``R`` (3, 3), and
    the angular velocity ``omega rate`` into ``w`` (3,): a slerp segment of a reference.

    q0 (4,) a unit quaternion, scalar last (x, y, z, w); omega (3,) rad/s the segment's
    world-frame angular velocity; tau s into the segment; rate the reference's ds/dt.
    """
    rx, ry, rz = omega[0] * tau, omega[1] * tau, omega[2] * tau
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    k = 0.5 - angle * angle / 48.0 if angle < 1e-8 else math.sin(0.5 * angle) / angle
    ex, ey, ez, ew = rx * k, ry * k, rz * k, math.cos(0.5 * angle)
    bx, by, bz, bw = q0[0], q0[1], q0[2], q0[3]
    x = ew * bx + ex * bw + ey * bz - ez * by
    y = ew * by - ex * bz + ey * bw + ez * bx
    z = ew * bz + ex * by - ey * bx + ez * bw
    qw = ew * bw - ex * bx - ey * by - ez * bz
    n = 1.0 / math.sqrt(x * x + y * y + z * z + qw * qw)
    x, y, z, qw = x * n, y * n, z * n, qw * n
    R[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[0, 1] = 2.0 * (x * y - z * qw)
    R[0, 2] = 2.0 * (x * z + y * qw)
    R[1, 0] = 2.0 * (x * y + z * qw)
    R[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[1, 2] = 2.0 * (y * z - x * qw)
    R[2, 0] = 2.0 * (x * z - y * qw)
    R[2, 1] = 2.0 * (y * z + x * qw)
    R[2, 2] = 1.0 - 2.0 * (x * x + y * y)
    for i in range(3):
        w[i] = omega[i] * rate


@compiled
def ik_step(
    J: np.ndarray,
    x_cmd: np.ndarray,
    xmat_cmd: np.ndarray,
    R_ref: np.ndarray,
    x_ref: np.ndarray,
    v_ref: np.ndarray,
    w_ref: np.ndarray,
    S: np.ndarray,
    C: np.ndarray,
    gain: float,
    inv_speed_limit: np.ndarray,
    joint_range: np.ndarray,
    damping: float,
) -> None:
    """One step of differential IK on the commanded joints, into ``S`` (8, 7).

    ``dq = n + J^T (J J^T + λ² I)^-1 (v - J n)`` with the Cartesian velocity
    ``v = [v_ref + gain (x_ref - x_cmd); w_ref + gain e_rot]`` and the posture pull
    ``n = C[C_NULL] @ S``; then the speeds scaled down together (the direction kept) so
    that ``|dq| <= 1 / inv_speed_limit``, the next command ``C[C_NEXT] @ S`` with a joint
    at its range (``|q| <= joint_range``) stopped there, and the feedforward
    acceleration ``C[C_FF] @ S``. Writes S's rows DQN, DDQ, DQ and Q.

    J (6, nv >= 7) the commanded joints' TCP Jacobian (linear rows first; its first seven
    columns are the arm's); x_cmd (3,) m their TCP, xmat_cmd (9,) its orientation
    (row-major); R_ref (3, 3) the wanted orientation (e_rot: :func:`rotation_error`); x_ref
    (3,) m, v_ref (3,) m/s, w_ref (3,) rad/s the reference (its angular velocity: the
    feedforward of a turning tool); C (5, 8) coefficients (see :data:`C_INT`);
    gain 1/s; inv_speed_limit (7,) s/rad; joint_range (7,) rad; damping λ² (m/s)².
    """
    e_rot = np.empty(3)
    rotation_error(R_ref, xmat_cmd, e_rot)
    v = np.empty(6)
    for i in range(3):
        v[i] = v_ref[i] + gain * (x_ref[i] - x_cmd[i])
        v[3 + i] = w_ref[i] + gain * e_rot[i]
    n = np.empty(7)
    _combine(C[C_NULL], S, n)
    # r = v - J n;  A = J J^T + λ² I
    r = np.empty(6)
    A = np.empty((6, 6))
    for i in range(6):
        acc = 0.0
        for j in range(7):
            acc += J[i, j] * n[j]
        r[i] = v[i] - acc
        for k in range(i + 1):
            acc = 0.0
            for j in range(7):
                acc += J[i, j] * J[k, j]
            A[i, k] = acc
        A[i, i] += damping
    # Cholesky A = L L^T (in the lower triangle), then L L^T y = r
    for i in range(6):
        for k in range(i + 1):
            acc = A[i, k]
            for m in range(k):
                acc -= A[i, m] * A[k, m]
            if i == k:
                A[i, i] = math.sqrt(acc)
            else:
                A[i, k] = acc / A[k, k]
    y = np.empty(6)
    for i in range(6):
        acc = r[i]
        for m in range(i):
            acc -= A[i, m] * y[m]
        y[i] = acc / A[i, i]
    for i in range(5, -1, -1):
        acc = y[i]
        for m in range(i + 1, 6):
            acc -= A[m, i] * y[m]
        y[i] = acc / A[i, i]
    # dq = J^T y + n, scaled to the speed limits
    scale = 0.0
    for j in range(7):
        acc = n[j]
        for i in range(6):
            acc += J[i, j] * y[i]
        S[DQN, j] = acc
        s = abs(acc) * inv_speed_limit[j]
        if s > scale:
            scale = s
    if scale > 1.0:
        for j in range(7):
            S[DQN, j] /= scale
    qn = np.empty(7)
    _combine(C[C_NEXT], S, qn)
    for j in range(7):
        if abs(qn[j]) > joint_range[j]:  # a joint at its range margin stops there
            S[DQN, j] = 0.0
            qn[j] = min(max(qn[j], -joint_range[j]), joint_range[j])
    ff = np.empty(7)
    _combine(C[C_FF], S, ff)
    for j in range(7):
        S[DDQ, j] = ff[j]
        S[DQ, j] = S[DQN, j]
        S[Q, j] = qn[j]


@compiled
def position_acc(
    S: np.ndarray,
    q: np.ndarray,
    dq: np.ndarray,
    C: np.ndarray,
    integrate: bool,
    integral_limit: float,
    acc: np.ndarray,
) -> None:
    """The computed-torque law's joint acceleration, into ``acc`` (first 7 of its nv).

    ``acc = ddq_cmd + Kp (q_cmd - q) + Ki ∫e + Kd (dq_cmd - dq)`` as ``C[C_ACC] @ S``
    after the measured joints q (7,) rad, dq (7,) rad/s went into S's rows QM, DQM;
    ``integrate``: the error integral grows by ``C[C_INT] @ S`` first, clamped to
    ±``integral_limit`` rad·s (anti-windup).
    """
    for j in range(7):
        S[QM, j] = q[j]
        S[DQM, j] = dq[j]
    if integrate:
        inc = np.empty(7)
        _combine(C[C_INT], S, inc)
        for j in range(7):
            v = S[INT, j] + inc[j]
            S[INT, j] = min(max(v, -integral_limit), integral_limit)
    out = np.empty(7)
    _combine(C[C_ACC], S, out)
    for j in range(7):
        acc[j] = out[j]


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, on throw-away arrays: at the
    simulator's construction, not in its first control step (1.5 s uncached)."""
    S, C = np.zeros((ROWS, 7)), np.zeros((5, ROWS))
    J, out3, acc = np.eye(6, 8), np.zeros(3), np.zeros(8)
    eye, x = np.eye(3), np.zeros(3)
    rotation_error(eye, eye.ravel(), out3)
    ik_step(J, x, eye.ravel(), eye, x, x, x, S, C, 1.0, np.ones(7), np.ones(7), 1e-4)
    slerp_into(np.array([0.0, 1.0, 0.0, 0.0]), x, 0.0, 1.0, np.empty((3, 3)), out3)
    position_acc(S, np.zeros(7), np.zeros(7), C, True, 0.01, acc)
