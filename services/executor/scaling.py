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
  safety factor is applied if the discretisation overshoots, and where that does not
  bring it within the limits (a path that nearly stops somewhere) the uniform law is
  used.

A requested ``speed`` is the speed-up over the path's own timing (duration
``s_end / speed``). It is never lowered silently: ``uniform`` divides every time by it;
``optimal`` caps the time-optimal profile's ṡ at the level that gives exactly that
duration (within the limits wherever the uncapped profile is); a speed beyond the
fastest the law allows raises :class:`SpeedOutOfReachError` naming the binding limit.

The limits are the robot layer's (:mod:`lap_common.robot.iiwa14`): the datasheet speeds
and the project's chosen accelerations.
"""

from __future__ import annotations

import math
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
    speedup = s[-1] / t[-1]; max_speedup = the fastest the limits allow with this law;
    binding = the limit that binds, e.g. ``'A4 velocity'`` (``'requested speed (...)'``
    when a speed was asked);
    peak_velocity / peak_acceleration = the largest |q̇|/V and |q̈|/A (not margin-scaled);
    within_limits = both peaks <= margin (+0.5 %).
    """

    s: FloatArray
    t: FloatArray
    method: Method
    margin: float
    speedup: float
    max_speedup: float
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
    orientation: FloatArray | None = None,
) -> FloatArray:
    """Joint angles (n, 7) rad along the Cartesian path ``y`` (n, 3) m from ``seed`` (7,).

    By default the robot layer's vectorised path IK
    (:func:`lap_common.robot.kinematics.joint_path`: the configuration nearest the
    home posture at every sample, the same joint path the robot's check finds). A robot
    with an IK of its own passes it as ``ik(target, seed, iterations)``: the first point
    is solved fully, the others one after the other, warm-started with ``iterations``.
    ``orientation`` (n, 4) unit quaternions (x, y, z, w): a full-pose path (the robot
    layer's IK only; default the tool pointing down).
    """
    if ik is None:
        return kinematics.joint_path(y, seed, orientation=orientation)
    if orientation is not None:
        raise ValueError("a full-pose path needs the robot layer's IK (ik=None)")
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


def optimal_speeds(
    s: FloatArray, q1: FloatArray, q2: FloatArray, vmax: FloatArray, amax: FloatArray
) -> FloatArray:
    """Time-optimal path speeds ṡ (n,) along the grid ``s`` within V and A, rest to rest
    (forward-backward integration of x = ṡ²)."""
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
    v: FloatArray = np.sqrt(np.maximum(x, 0.0))
    return v


def times_of(s: FloatArray, v: FloatArray) -> FloatArray:
    """Times (n,) of the grid ``s`` (n,) passed at path speeds ``v`` (n,) (trapezoidal in
    1/ṡ, exact for a piecewise constant s̈)."""
    dt = 2.0 * np.diff(s) / np.maximum(v[:-1] + v[1:], 1e-12)
    return np.concatenate([[0.0], np.cumsum(dt)])


def optimal_times(
    s: FloatArray, q1: FloatArray, q2: FloatArray, vmax: FloatArray, amax: FloatArray
) -> FloatArray:
    """Time-optimal times (n,) along the grid ``s`` within V and A (forward-backward)."""
    return times_of(s, optimal_speeds(s, q1, q2, vmax, amax))


def capped_speeds(s: FloatArray, v: FloatArray, duration_s: float) -> FloatArray:
    """The speeds ``min(v, c)`` whose duration is ``duration_s`` (>= that of ``v``).

    Capping a time-optimal profile keeps it within the limits (where the cap holds, s̈ = 0
    and |q̈| = |q''| ṡ² <= |q''| x_max <= A; elsewhere it is the optimal profile), and the
    duration falls continuously and monotonically as c grows, so c is found by bisection.
    """
    if times_of(s, v)[-1] >= duration_s:
        return v
    lo, hi = 0.0, float(v.max())
    for _ in range(100):
        c = 0.5 * (lo + hi)
        if times_of(s, np.minimum(v, c))[-1] > duration_s:
            lo = c
        else:
            hi = c
    return np.minimum(v, hi)


def _capped(
    s: FloatArray,
    q: FloatArray,
    q1: FloatArray,
    q2: FloatArray,
    v: FloatArray,
    speed: float,
    k: float,
    factor: float,
    margin: float,
    V: FloatArray,
    A: FloatArray,
    vmax: FloatArray,
    amax: FloatArray,
) -> FloatArray:
    """Times of the optimal profile ``v`` capped to last ``s[-1] / speed``, checked by finite
    differences like the optimal one: where a cap's corner lies next to a steep stretch
    (the stop at the end) the discrete check can overshoot a little; the profile is then
    tightened (at most 5 times), else the uniform law at ``speed`` when it allows it."""
    duration = float(s[-1] / speed)
    t = times_of(s, capped_speeds(s, v, duration))
    for _ in range(5):
        pv, pa, _, _ = measure(t, q, vmax, amax)
        over = max(pv / margin, pa / margin)
        if over <= 1.005:
            return t
        factor /= over * 1.01
        v = optimal_speeds(s, q1, q2, factor * V, factor * A)
        if times_of(s, v)[-1] > duration:
            break
        t = times_of(s, capped_speeds(s, v, duration))
    return s / speed if speed <= k else t


class SpeedOutOfReachError(ValueError):
    """A requested speed-up the limits do not allow (names the binding limit)."""

    def __init__(self, asked: float, fastest: float, binding: str, method: Method, margin: float):
        super().__init__(
            f"speed {asked:g}x cannot be reached within {margin:g} of the limits ({method} "
            f"scaling): the fastest is {fastest:.2f}x, {binding} binds"
        )
        self.asked = asked
        self.fastest = fastest
        self.binding = binding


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
    """A timing of the joint path ``q`` (n, 7) at ``s`` (n, path time, s) within margin·limits.

    ``speed`` None: the fastest with the law ``method``. Else the speed-up asked over the
    path's own timing (duration ``(s[-1] - s[0]) / speed``): ``uniform``: ``s = speed·t``;
    ``optimal``: the time-optimal profile with ṡ capped so that the duration is exactly
    that. Raises :class:`SpeedOutOfReachError` when the law cannot reach ``speed`` within the
    limits (a requested speed is never silently lowered).
    """
    if not 0.0 < margin <= 1.0:
        raise ValueError(f"margin must be in (0, 1], got {margin}")
    if speed is not None and not (math.isfinite(speed) and speed > 0.0):
        raise ValueError(f"speed must be a positive speed-up, got {speed}")
    s = np.asarray(s, dtype=float) - float(s[0])
    q1, q2 = derivatives(s, q)
    V, A = margin * vmax, margin * amax
    k, binding = uniform_factor(q1, q2, V, A)
    if method == "uniform":
        used: Method = "uniform"
        fastest, fastest_binding = k, binding
        t = s / (k if speed is None else speed)
    else:
        used = "optimal"
        factor = 1.0
        for _ in range(5):
            v = optimal_speeds(s, q1, q2, factor * V, factor * A)
            t = times_of(s, v)
            pv, pa, _, _ = measure(t, q, vmax, amax)
            over = max(pv / margin, pa / margin)
            if over <= 1.005:
                break
            factor /= over * 1.01
        # never slower than the uniform scaling, and never outside the limits: a path that
        # nearly stops (a stretch where it moves by 1e-12 rad per sample, where ṡ may be
        # anything) can leave the time-optimal profile over the finite-difference check
        # however it is tightened (the stretch's ṡ is bounded by no limit that scales);
        # the uniform law is within the limits by construction
        if t[-1] > s[-1] / k or over > 1.005:
            t = s / k
            used = "uniform"
        fastest = float(s[-1] / t[-1])
        pv, pa, jv, ja = measure(t, q, vmax, amax)
        if used == "optimal":
            fastest_binding = f"A{jv + 1} velocity" if pv >= pa else f"A{ja + 1} acceleration"
        else:
            fastest_binding = binding
        if speed is not None and speed <= fastest * (1.0 + 1e-9):
            t = s / speed if used == "uniform" else _capped(s, q, q1, q2, v, speed, k, factor,
                                                            margin, V, A, vmax, amax)  # fmt: skip
    if speed is not None and speed > fastest * (1.0 + 1e-9):
        raise SpeedOutOfReachError(speed, fastest, fastest_binding, method, margin)
    pv, pa, _, _ = measure(t, q, vmax, amax)
    return Scaling(
        s=s,
        t=t,
        method=used,
        margin=margin,
        speedup=float(s[-1] / t[-1]),
        max_speedup=fastest,
        binding=fastest_binding
        if speed is None
        else f"requested speed ({fastest_binding} allows {fastest:.2f}x)",
        peak_velocity=pv,
        peak_acceleration=pa,
        within_limits=bool(pv <= margin * 1.005 and pa <= margin * 1.005),
    )
