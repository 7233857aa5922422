r"""Unit quaternions and the rotation-vector chart the pose DMP lives in (numpy only).

Conventions
-----------
Quaternions are **scalar last**, ``(x, y, z, w)``, as scipy and ROS write
them and as the trajectory files store them (columns ``qx,qy,qz,qw``). A
quaternion ``q`` rotates vectors from the tool frame into the world frame.
``q`` and ``-q`` are the same rotation; a sampled path is made
*sign-continuous* (each sample in the hemisphere of the one before) so that
it is one smooth curve in R⁴.

Chart
-----
An orientation path is represented relative to a reference (the goal):

.. math::

    r(t) = \operatorname{Log}(q(t) \otimes \bar q_g) \in \mathbb{R}^3 ,
    \qquad q(t) = \operatorname{Exp}(r(t)) \otimes q_g ,

the rotation vector (axis times angle, rad) of the rotation that takes the
goal to ``q`` in the world frame (Koutras & Doulgeri, "A correct formulation
for the orientation dynamic movement primitives for robot control in the
Cartesian space", CoRL 2019 / PMLR 100, 2020). The world-frame angular
velocity is ``omega = J_l(r) r'`` with the left Jacobian of SO(3). The chart
is smooth and one-to-one for rotations less than a half turn from the goal;
:func:`to_chart` unwraps continuously beyond that, so a path that passes a
half turn from its goal still maps to a continuous ``r``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: A quaternion whose norm is further than this from 1 is refused, not normalised.
UNIT_TOLERANCE = 1e-3
#: Below this norm a quaternion is "zero" (no rotation at all can be read from it).
ZERO_NORM = 1e-6
_SMALL = 1e-8


def quat_multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product ``a ⊗ b`` of quaternions (..., 4), scalar last."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conjugate(q: FloatArray) -> FloatArray:
    """Conjugate (the inverse of a unit quaternion), (..., 4)."""
    out = np.array(q, dtype=np.float64, copy=True)
    out[..., :3] *= -1.0
    return out


def sign_continuous(q: FloatArray) -> FloatArray:
    """Flip samples of ``q`` (n, 4) so that each is in the hemisphere of the one before.

    The first sample keeps its sign. Data that jumps between ``q`` and ``-q``
    (as sensors and solvers report) becomes one continuous curve.
    """
    q = np.array(q, dtype=np.float64, copy=True)
    if q.shape[0] < 2:
        return q
    dots = np.einsum("ij,ij->i", q[1:], q[:-1])
    flips = np.concatenate([[False], dots < 0.0])
    sign = np.where(np.logical_xor.accumulate(flips), -1.0, 1.0)
    out: FloatArray = q * sign[:, None]
    return out


def quat_log(q: FloatArray) -> FloatArray:
    """Rotation vector (axis · angle, rad) of unit quaternions (n, 4) → (n, 3).

    The angle is ``2 atan2(|v|, w)``, in [0, 2π): a quaternion with ``w < 0``
    gives an angle beyond π (the same rotation as a shorter one about the
    opposite axis); :func:`to_chart` relies on this to unwrap continuously.
    """
    v = q[..., :3]
    w = q[..., 3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    # angle / s → 2 / w as s → 0 (series: 2/w (1 - s²/(3 w²)))
    small = s < _SMALL
    factor = np.where(small, 2.0 / np.where(small, w, 1.0), angle / np.where(small, 1.0, s))
    out: FloatArray = v * factor[..., None]
    return out


def quat_exp(r: FloatArray) -> FloatArray:
    """Unit quaternions (n, 4) of rotation vectors ``r`` (n, 3), rad."""
    angle = np.linalg.norm(r, axis=-1)
    half = 0.5 * angle
    small = angle < _SMALL
    # sin(θ/2)/θ → 1/2 - θ²/48
    k = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    out: FloatArray = np.concatenate([r * k[..., None], np.cos(half)[..., None]], axis=-1)
    return out


def _wrap_continuous(r: FloatArray) -> FloatArray:
    """Rotation vectors (n, 3) made continuous: r and r - 2π r/|r| are one rotation."""
    if r.shape[0] < 2:
        return r
    out = r.copy()
    for k in range(1, out.shape[0]):  # only where a jump is found (rare): see to_chart
        prev, cur = out[k - 1], out[k]
        norm = float(np.linalg.norm(cur))
        if norm < _SMALL:
            continue
        alt = cur - 2.0 * np.pi * cur / norm
        if np.linalg.norm(alt - prev) < np.linalg.norm(cur - prev):
            out[k] = alt
    return out


def to_chart(q: FloatArray, q_ref: FloatArray) -> FloatArray:
    """Chart coordinates ``r = Log(q ⊗ q̄_ref)`` (n, 3), rad, of orientations ``q`` (n, 4).

    ``q`` needs not be sign-continuous; ``q_ref`` (4,) is a unit quaternion.
    The result is continuous along the path (see the module docstring): each
    sample is the shortest rotation from ``q_ref``, except where a path passes
    a half turn from it; there the earlier samples are unwrapped (angle beyond
    π) so that the path stays continuous back from its last sample.
    """
    rel = quat_multiply(np.asarray(q, dtype=np.float64), quat_conjugate(q_ref)[None, :])
    # Shortest rotation per sample (w >= 0), then undo the choice where it
    # breaks continuity: only happens for rotations near a half turn.
    rel = rel * np.where(rel[:, 3:4] < 0.0, -1.0, 1.0)
    r = quat_log(rel)
    if r.shape[0] > 1:
        step = np.linalg.norm(np.diff(r, axis=0), axis=1)
        if (step > np.pi).any():
            # anchored at the end: the chart's origin is the goal, where r is 0
            r = _wrap_continuous(r[::-1])[::-1].copy()
    return r


def from_chart(r: FloatArray, q_ref: FloatArray) -> FloatArray:
    """Orientations ``Exp(r) ⊗ q_ref`` (n, 4), scalar last, sign-continuous."""
    q = quat_multiply(quat_exp(np.asarray(r, dtype=np.float64)), np.asarray(q_ref)[None, :])
    return sign_continuous(q)


def left_jacobian(r: FloatArray) -> FloatArray:
    """Left Jacobian of SO(3) at rotation vectors ``r`` (n, 3) → (n, 3, 3).

    ``omega = J_l(r) r'`` is the world-frame angular velocity of ``Exp(r) R_ref``.
    """
    theta = np.linalg.norm(r, axis=1)
    small = theta < 1e-4
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (th - np.sin(th)) / th**3)
    K = skew(r)
    eye = np.broadcast_to(np.eye(3), K.shape)
    out: FloatArray = eye + a[:, None, None] * K + b[:, None, None] * (K @ K)
    return out


def skew(v: FloatArray) -> FloatArray:
    """Cross-product matrices of vectors (n, 3) → (n, 3, 3)."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def angular_velocity(r: FloatArray, r_dot: FloatArray) -> FloatArray:
    """World-frame angular velocity (n, 3), rad/s, from chart ``r`` (n, 3) and ``r_dot`` (n, 3)."""
    # J_l(r) v = v + a (r x v) + b (r x (r x v)), without forming the (n, 3, 3) matrices
    theta = np.linalg.norm(r, axis=1)
    small = theta < 1e-4
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)[:, None]
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (th - np.sin(th)) / th**3)[:, None]
    rxv = np.cross(r, r_dot)
    out: FloatArray = r_dot + a * rxv + b * np.cross(r, rxv)
    return out


def geodesic_deg(a: FloatArray, b: FloatArray) -> FloatArray:
    """Angle of the rotation between orientations ``a`` and ``b`` (n, 4), degrees, in [0, 180].

    From the relative quaternion with ``atan2``: exact near 0 (an arccos of
    the dot product would lose half the digits there).
    """
    rel = quat_multiply(quat_conjugate(a), b)
    out: FloatArray = np.degrees(
        2.0 * np.arctan2(np.linalg.norm(rel[..., :3], axis=-1), np.abs(rel[..., 3]))
    )
    return out


def quat_to_matrix(q: FloatArray) -> FloatArray:
    """Rotation matrices (n, 3, 3) of unit quaternions (n, 4), scalar last."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    out = np.empty((*x.shape, 3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrix_to_quat(R: FloatArray) -> FloatArray:
    """Unit quaternions (n, 4), scalar last, ``w >= 0``, of rotation matrices (n, 3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Shepperd: pick the largest of 4w², 4x², 4y², 4z² for accuracy.
    cand = np.stack(
        [1 + 2 * m[:, 0, 0] - tr, 1 + 2 * m[:, 1, 1] - tr, 1 + 2 * m[:, 2, 2] - tr, 1 + tr], axis=1
    )
    k = np.argmax(cand, axis=1)
    q = np.empty((m.shape[0], 4))
    s = np.sqrt(np.maximum(cand[np.arange(m.shape[0]), k], 1e-300)) * 2.0  # 4 * component
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s01, s02, s12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    for idx, cols in (
        (0, (s / 4, s01 / s, s02 / s, d21 / s)),
        (1, (s01 / s, s / 4, s12 / s, d02 / s)),
        (2, (s02 / s, s12 / s, s / 4, d10 / s)),
        (3, (d21 / s, d02 / s, d10 / s, s / 4)),
    ):
        sel = k == idx
        q[sel] = np.stack([c[sel] for c in cols], axis=1)
    q *= np.where(q[:, 3:4] < 0.0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(*R.shape[:-2], 4)


def nlerp_resample(t_new: FloatArray, t: FloatArray, q: FloatArray) -> FloatArray:
    """Orientations at times ``t_new`` (m,) from samples ``q`` (n, 4) at ``t`` (n,).

    Normalised linear interpolation of the sign-continuous samples: within
    1e-6 rad of slerp for the sample spacings of a recorded motion (rotation
    steps below a degree), and vectorised.
    """
    qc = sign_continuous(q)
    out = np.column_stack([np.interp(t_new, t, qc[:, j]) for j in range(4)])
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out
