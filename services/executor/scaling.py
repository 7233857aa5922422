"""Time scaling of a Cartesian path within the joint limits (pure functions over arrays).

The path is the skill's trajectory ``y(s)`` sampled at its own times ``s`` (the
demonstration's timing). Through the IK it becomes a joint path ``q(s)``; a new
timing ``s(t)`` gives joint velocities ``q' ṡ`` and accelerations ``q' s̈ + q'' ṡ²``
(``'`` = d/ds). Limits: ``|q̇_j| <= margin · V_j`` and ``|q̈_j| <= margin · A_j``.

- ``uniform``: ``s = k t``, the largest ``k`` with ``k |q'| <= V`` and
  ``k² |q''| <= A`` everywhere (closed form).
- ``optimal``: time-optimal path parameterisation on a grid of ``s``
  (the classical forward-backward integration of ``x = ṡ²``: each step accelerates
  as hard as the acceleration limits allow, bounded by the velocity limit curve and
  by the backward pass so that the path can always be decelerated). It is never slower
  than the uniform scaling, and checked afterwards by finite differences; a small
  safety factor is applied if the discretisation overshoots.

The limits are the robot layer's (:mod:`lap_common.robot.iiwa14`): the datasheet speeds
and the project's chosen accelerations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import PchipInterpolator

from lap_common.robot import kinematics
from lap_common.robot.iiwa14 import JOINT_ACCEL, JOINT_SPEED

FloatArray = NDArray[np.float64]


Method = Literal["optimal", "uniform"]


@dataclass(frozen=True)
class Scaling:
    """A time law ``s(t)`` for a path and its figures.

    s : (n,) path parameter (original times), t : (n,) new times (t[0] = 0);
    speedup = s[-1] / t[-1]; binding = the limit that binds, e.g. ``'A4 velocity'``;
    peak_velocity / peak_acceleration = the largest |q̇|/V and |q̈|/A (not margin-scaled);
    within_limits = both peaks <= margin (+0.5 %).
    """

    s: FloatArray
    t: FloatArray
    method: Method
    margin: float
    speedup: float
    binding: str
    peak_velocity: float
    peak_acceleration: float
    within_limits: bool

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])

    def resample(self, y: FloatArray, s_y: FloatArray, rate_hz: float = 500.0) -> FloatArray:
        """The path ``y`` (m, (k, 3), sampled at ``s_y``) on a uniform grid of the new time."""
        n = max(2, int(np.ceil(self.duration_s * rate_hz)) + 1)
        tt = np.linspace(0.0, self.duration_s, n)
        ss = np.clip(PchipInterpolator(self.t, self.s)(tt), s_y[0], s_y[-1])
        return np.column_stack([np.interp(ss, s_y, y[:, j]) for j in range(y.shape[1])])


def joint_path(
    y: FloatArray,
    seed: FloatArray,
    ik: Callable[[FloatArray, FloatArray, int], FloatArray] | None = None,
    iterations: int = 20,
) -> FloatArray:
    """Joint angles (n, 7) rad along the Cartesian path ``y`` (n, 3) m from ``seed`` (7,).

    By default the robot layer's vectorised path IK
    (:func:`lap_common.robot.kinematics.joint_path`: the configuration nearest the
    home posture at every sample, the same joint path the robot's check finds). A robot
    with an IK of its own passes it as ``ik(target, seed, iterations)``: the first point
    is solved fully, the others one after the other, warm-started with ``iterations``.
    """
    if ik is None:
        return kinematics.joint_path(y, seed)
    q = np.empty((y.shape[0], seed.shape[0]))
    prev = ik(y[0], np.asarray(seed, dtype=float), 300)
    q[0] = prev
    for i in range(1, y.shape[0]):
        prev = ik(y[i], prev, iterations)
        q[i] = prev
    return q


def derivatives(s: FloatArray, q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """q' and q'' over the path parameter (second-order finite differences)."""
    q1 = np.gradient(q, s, axis=0, edge_order=2)
    q2 = np.gradient(q1, s, axis=0, edge_order=2)
    return q1, q2


def measure(
    t: FloatArray, q: FloatArray, vmax: FloatArray, amax: FloatArray
) -> tuple[float, float, int, int]:
    """Peak |q̇|/V and |q̈|/A of the timed joint path, and the joints where they occur."""
    qd = np.gradient(q, t, axis=0, edge_order=2)
    qdd = np.gradient(qd, t, axis=0, edge_order=2)
    rv = np.abs(qd) / vmax
    ra = np.abs(qdd) / amax
    return (
        float(rv.max()),
        float(ra.max()),
        int(rv.max(axis=0).argmax()),
        int(ra.max(axis=0).argmax()),
    )


def uniform_factor(
    q1: FloatArray, q2: FloatArray, vmax: FloatArray, amax: FloatArray
) -> tuple[float, str]:
    """The largest uniform speed-up and the limit that binds."""
    with np.errstate(divide="ignore"):
        kv = np.where(np.abs(q1) > 0, vmax / np.abs(q1), np.inf).min(axis=0)
        ka = np.sqrt(np.where(np.abs(q2) > 0, amax / np.abs(q2), np.inf)).min(axis=0)
    jv, ja = int(kv.argmin()), int(ka.argmin())
    if kv[jv] <= ka[ja]:
        return float(kv[jv]), f"A{jv + 1} velocity"
    return float(ka[ja]), f"A{ja + 1} acceleration"


def _sdd_bounds(q1: FloatArray, q2: FloatArray, x: float, amax: FloatArray) -> tuple[float, float]:
    """Bounds on s̈ at one grid point for ṡ² = x (from |q' s̈ + q'' x| <= A)."""
    lo, hi = -np.inf, np.inf
    for j in range(q1.shape[0]):
        a, b = q1[j], q2[j] * x
        if abs(a) < 1e-12:
            continue
        u, v = (-amax[j] - b) / a, (amax[j] - b) / a
        if u > v:
            u, v = v, u
        lo, hi = max(lo, u), min(hi, v)
    return lo, hi


def optimal_times(
    s: FloatArray, q1: FloatArray, q2: FloatArray, vmax: FloatArray, amax: FloatArray
) -> FloatArray:
    """Time-optimal times (n,) along the grid ``s`` within V and A (forward-backward)."""
    n = s.size
    with np.errstate(divide="ignore", invalid="ignore"):
        xv = np.where(np.abs(q1) > 1e-12, (vmax / np.abs(q1)) ** 2, np.inf).min(axis=1)
        xa = np.where(np.abs(q2) > 1e-12, amax / np.abs(q2), np.inf).min(axis=1)
    xmax = np.minimum(xv, xa)  # |q'' x| <= A is needed whatever s̈ is (conservative)
    xmax = np.minimum(xmax, 1e12)
    ds = np.diff(s)
    x = xmax.copy()
    x[0] = 0.0
    x[-1] = 0.0
    # backward pass: the largest x from which the rest can still decelerate
    for i in range(n - 2, -1, -1):
        lo, _ = _sdd_bounds(q1[i + 1], q2[i + 1], x[i + 1], amax)
        reach = x[i + 1] - 2.0 * ds[i] * min(lo, 0.0)
        x[i] = min(x[i], reach)
    # forward pass: accelerate as hard as allowed
    for i in range(n - 1):
        _, hi = _sdd_bounds(q1[i], q2[i], x[i], amax)
        reach = x[i] + 2.0 * ds[i] * max(hi, 0.0)
        x[i + 1] = min(x[i + 1], reach)
    v = np.sqrt(np.maximum(x, 0.0))
    dt = 2.0 * ds / np.maximum(v[:-1] + v[1:], 1e-12)
    return np.concatenate([[0.0], np.cumsum(dt)])


def time_scale(
    s: FloatArray,
    q: FloatArray,
    *,
    margin: float = 0.8,
    method: Method = "optimal",
    speed: float | None = None,
    vmax: FloatArray = JOINT_SPEED,
    amax: FloatArray = JOINT_ACCEL,
) -> Scaling:
    """The fastest timing of the joint path ``q`` (n, 7) at ``s`` (n,) within margin·limits.

    ``speed`` asks for a uniform speed-up instead (capped at the fastest uniform one).
    """
    if not 0.0 < margin <= 1.0:
        raise ValueError(f"margin must be in (0, 1], got {margin}")
    s = np.asarray(s, dtype=float) - float(s[0])
    q1, q2 = derivatives(s, q)
    V, A = margin * vmax, margin * amax
    k, binding = uniform_factor(q1, q2, V, A)
    if speed is not None or method == "uniform":
        chosen = k if speed is None else min(speed, k)
        if speed is not None and chosen < speed:
            binding = f"{binding} (asked {speed:g}x, capped)"
        elif speed is not None:
            binding = "requested speed"
        t = s / chosen
        used: Method = "uniform"
    else:
        used = "optimal"
        factor = 1.0
        for _ in range(5):
            t = optimal_times(s, q1, q2, factor * V, factor * A)
            pv, pa, _, _ = measure(t, q, vmax, amax)
            over = max(pv / margin, pa / margin)
            if over <= 1.005:
                break
            factor /= over * 1.01
        if t[-1] > s[-1] / k:  # never slower than the uniform scaling
            t = s / k
            used = "uniform"
    pv, pa, jv, ja = measure(t, q, vmax, amax)
    if used == "optimal":
        binding = f"A{jv + 1} velocity" if pv >= pa else f"A{ja + 1} acceleration"
    return Scaling(
        s=s,
        t=t,
        method=used,
        margin=margin,
        speedup=float(s[-1] / t[-1]),
        binding=binding,
        peak_velocity=pv,
        peak_acceleration=pa,
        within_limits=bool(pv <= margin * 1.005 and pa <= margin * 1.005),
    )
