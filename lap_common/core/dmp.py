r"""Cartesian position Dynamical Movement Primitives, learned from one demonstration.

Formulation
-----------
Normalised time ``u = t / tau`` runs from 0 to 1 over the movement (``tau`` is
its duration); ``'`` is ``d/du``. The canonical system ``tau xdot = -alpha_x x``
gives the phase ``x = exp(-alpha_x u)``. The transformation system is the
paper's spring-damper, pulled toward a *moving* attractor ``p`` instead of the
fixed goal (Kulvicius et al., 2012, the paper's ref. [11]):

.. math::

    \tau^2 \ddot y = \alpha_z(\beta_z(p - y) - \tau(\dot y - \dot p)) + \tau^2\ddot p + f(x),
    \qquad p(u) = y_0 + (g - y_0)\,\beta(u),

with ``beta`` the minimum-jerk ramp ``10u^3 - 15u^4 + 6u^5``. In the deviation
``e = y - p`` this is the linear, time-invariant system

.. math::

    e'' + \alpha_z e' + \alpha_z\beta_z e = f, \qquad e(0) = e'(0) = 0.

Why this form:

* no division by ``g - y0``: closed curves (start = goal, like the eight)
  learn like any other;
* a new goal moves the attractor along a minimum-jerk ramp, so the rollout
  reaches the new goal exactly at ``tau`` with zero velocity and acceleration
  and no jump at the start; the shape (``e``) is kept;
* temporal scaling is exact: ``tau`` only rescales time;
* the rollout is exact, never a loop of Euler steps. The system is linear,
  so the forcing term is split: a part written as ``L[e]`` for a known
  smooth displacement ``e`` that starts and ends at rest (a position-space
  B-spline fit, the smooth splice's corrections) has exactly ``e`` as its
  response; the rest (an LWR forcing term, the hard splice) is integrated
  exactly for a piecewise-linear input with a first-order-hold
  discretisation and a recursive filter (``scipy.signal.lfilter``, C) on at
  least ``MIN_INTEGRATION_STEPS`` steps.

The forcing term vanishes beyond ``u = 1`` (phase below ``exp(-alpha_x)``),
which is the role of the paper's gating term: the system then rests at the
goal.

Full pose
---------
A demonstration with orientation is learned as one DMP over six
coordinates, the position and the orientation's rotation vector relative to
the goal orientation, ``r = Log(q ⊗ q̄_g)`` (:mod:`.rotation`; Koutras &
Doulgeri 2020). Why this formulation rather than Ude et al.'s (2014)
quaternion DMP: in these coordinates the orientation part is the same
linear system as the position part, so everything above holds for it
unchanged: one canonical system for the whole pose, the exact rollout, exact
temporal scaling, a new goal pose (a new chart origin, the attractor then
runs from the new start to 0), and every segment edit of an adaptation; the
goal is reached at rest and the quaternion is unit by construction
(``Exp``). Koutras & Doulgeri show that Ude's formulation does not converge
to the goal for every initial orientation, and that this one does. The chart
covers rotations up to a half turn from the goal without a singularity.
"""

from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from lap_common.core.approximators import BSplineLS, FittedFunction, FunctionApproximator, Target
from lap_common.core.rotation import angular_velocity, from_chart, to_chart
from lap_common.core.trajectory import Trajectory, resample_uniform

FloatArray = NDArray[np.float64]

#: A rollout integrates on at least this many steps over the movement.
MIN_INTEGRATION_STEPS = 4000


@dataclass(frozen=True)
class DMPParams:
    """Gains of the DMP (dimensionless, in normalised time).

    alpha_z : spring-damper gain, > 0 (default 25, as in most DMP work)
    beta_z : stiffness ratio, > 0 (default alpha_z / 4: critically damped)
    alpha_x : canonical-system decay, > 0 (phase at the end exp(-alpha_x))
    """

    alpha_z: float = 25.0
    beta_z: float = 6.25
    alpha_x: float = 4.0

    def __post_init__(self) -> None:
        for name in ("alpha_z", "beta_z", "alpha_x"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"DMPParams.{name} must be a finite number > 0, got {value!r}")

    @property
    def stiffness(self) -> float:
        return self.alpha_z * self.beta_z


def phase(u: FloatArray, params: DMPParams) -> FloatArray:
    """Canonical-system phase ``x = exp(-alpha_x u)``, shape like ``u``."""
    out: FloatArray = np.exp(-params.alpha_x * u)
    return out


def min_jerk(u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Minimum-jerk ramp ``beta(u)`` and its first two derivatives; constant outside [0, 1]."""
    s = np.clip(u, 0.0, 1.0)
    inside = (u > 0.0) & (u < 1.0)
    b = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
    b1 = np.where(inside, 30.0 * s * s * (1.0 - s) ** 2, 0.0)
    b2 = np.where(inside, 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s), 0.0)
    return b, b1, b2


def attractor(
    u: FloatArray, y0: FloatArray, goal: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Moving attractor ``p(u)`` and ``p'``, ``p''`` (d/du), each of shape (n, d)."""
    b, b1, b2 = min_jerk(u)
    amp = goal - y0
    return y0 + b[:, None] * amp, b1[:, None] * amp, b2[:, None] * amp


def dmp_operator(e: FloatArray, e1: FloatArray, e2: FloatArray, params: DMPParams) -> FloatArray:
    """Forcing term that makes ``e`` a solution: ``e'' + alpha_z e' + alpha_z beta_z e``."""
    out: FloatArray = e2 + params.alpha_z * e1 + params.stiffness * e
    return out


@functools.lru_cache(maxsize=64)
def _filters(
    du: float, alpha_z: float, stiffness: float
) -> tuple[tuple[FloatArray, FloatArray], tuple[FloatArray, FloatArray]]:
    """Exact discrete filters (numerators for outputs e and e', denominator).

    Returns (zoh, foh): zero-order hold is exact for a constant input, first-
    order hold for a piecewise-linear one.
    """
    import scipy.signal  # 0.8 s to import: only integrated rollouts need it

    a = np.array([[0.0, 1.0], [-stiffness, -alpha_z]])
    b = np.array([[0.0], [1.0]])
    c = np.eye(2)
    d = np.zeros((2, 1))
    out = []
    for method in ("zoh", "foh"):
        ad, bd, cd, dd, _ = scipy.signal.cont2discrete((a, b, c, d), du, method=method)
        num, den = scipy.signal.ss2tf(ad, bd, cd, dd)
        out.append((np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)))
    return out[0], out[1]


def integrate(f: FloatArray, du: float, params: DMPParams) -> tuple[FloatArray, FloatArray]:
    """Solve ``e'' + alpha_z e' + alpha_z beta_z e = f`` from rest on a uniform grid.

    Parameters
    ----------
    f : array, shape (n, d)
        Forcing term at ``u_k = k du``, taken as piecewise linear in between.
    du : float
        Grid step in normalised time.

    Returns
    -------
    e, e1 : arrays, shape (n, d)
        The exact solution and its derivative d/du at the grid points.
    """
    import scipy.signal  # imported here: see _filters

    (num_z, den_z), (num_f, den_f) = _filters(float(du), params.alpha_z, params.stiffness)
    f0 = f[:1]
    step = np.broadcast_to(f0, f.shape)
    rest = f - f0  # starts at zero, so lfilter's implicit zero history is exact
    e = scipy.signal.lfilter(num_z[0], den_z, step, axis=0)
    e += scipy.signal.lfilter(num_f[0], den_f, rest, axis=0)
    e1 = scipy.signal.lfilter(num_z[1], den_z, step, axis=0)
    e1 += scipy.signal.lfilter(num_f[1], den_f, rest, axis=0)
    return np.asarray(e), np.asarray(e1)


def forcing_target(
    u: FloatArray,
    y: FloatArray,
    y0: FloatArray,
    goal: FloatArray,
    params: DMPParams,
    *,
    window: int = 0,
) -> FloatArray:
    """Forcing term that reproduces ``y`` (shape (n, d), m) sampled at uniform ``u``.

    ``u`` (n,) may be a part of the movement (a segment of it, as the hard
    splice passes). Derivatives are taken with a cubic Savitzky-Golay filter
    over ``window`` samples (odd; 0 picks about 1 % of the *movement's*
    duration, i.e. ``0.01 / du`` samples, at least 7): the classic recipe for
    an LWR fit, which needs the twice-differentiated trajectory. The default
    is a time scale of the movement, not a fraction of the samples given: on a
    short segment 1 % of its samples would be a few samples, and the second
    derivative of 0.1 mm of sensor noise over 7 samples at 250 Hz is ±150
    (1/u²), a hundred times the forcing term of a 10 mm correction.
    Returns (n, d), 1/u² (the forcing term in normalised time).
    """
    import scipy.signal  # imported here: see _filters

    n = y.shape[0]
    du = float(u[1] - u[0])
    if window <= 0:
        # the samples the whole movement has on this grid, // 100: for a whole
        # movement this is n // 100
        window = max(7, (round(1.0 / du) + 1) // 100)
    window = min(window | 1, n - 1 if n % 2 == 0 else n)
    p, _p1, _p2 = attractor(u, y0, goal)
    e = y - p
    e1 = scipy.signal.savgol_filter(e, window, 3, deriv=1, delta=du, axis=0, mode="interp")
    e2 = scipy.signal.savgol_filter(e, window, 3, deriv=2, delta=du, axis=0, mode="interp")
    return dmp_operator(e, e1, e2, params)


# ------------------------------------------------------------ forcing term


@dataclass
class ForcingParts:
    """A forcing term split by how its response is known, on a grid ``u`` (n,).

    ``known`` = (e, e', e''), each (n, d): a displacement whose forcing term
    ``dmp_operator(e, e', e'')`` is part of the total and which, starting and
    ending at rest, *is* the exact response to that part. ``residual`` (n, d):
    the rest of the forcing term, whose response must be integrated.
    """

    known: tuple[FloatArray, FloatArray, FloatArray]
    residual: FloatArray | None = None

    def known_forcing(self, params: DMPParams) -> FloatArray:
        return dmp_operator(*self.known, params)

    def total(self, params: DMPParams) -> FloatArray:
        f = self.known_forcing(params)
        if self.residual is not None:
            f += self.residual
        return f


class SegmentEdit(Protocol):
    """An adaptation applied to the forcing term on ``[u_start, u_end]``."""

    @property
    def u_start(self) -> float: ...
    @property
    def u_end(self) -> float: ...

    def apply(self, u: FloatArray, parts: ForcingParts, params: DMPParams) -> None:
        """Edit ``parts`` (evaluated at ``u``, shape (n,)) in place."""
        ...


def _copy_parts(parts: ForcingParts) -> ForcingParts:
    known = (parts.known[0].copy(), parts.known[1].copy(), parts.known[2].copy())
    return ForcingParts(known, None if parts.residual is None else parts.residual.copy())


class _PartsMemo:
    """The last few grids a forcing term was evaluated on and its parts there, before the
    zeroing beyond ``u = 1`` (a cache, not part of the term's value: never compared,
    copied in and out so that no caller can change it)."""

    SIZE = 3

    def __init__(self) -> None:
        self._entries: dict[tuple[int, int, DMPParams], tuple[FloatArray, ForcingParts]] = {}

    @staticmethod
    def key(u: FloatArray, params: DMPParams) -> tuple[int, int, DMPParams]:
        return (u.shape[0], hash(u.tobytes()), params)

    def get(self, u: FloatArray, key: tuple[int, int, DMPParams]) -> ForcingParts | None:
        hit = self._entries.get(key)
        if hit is None or not np.array_equal(hit[0], u):  # (a hash is no proof)
            return None
        return _copy_parts(hit[1])

    def take(self, u: FloatArray, key: tuple[int, int, DMPParams]) -> ForcingParts | None:
        """Like :meth:`get`, but the entry leaves the memo (a child takes its parent's)."""
        entries = dict(self._entries)
        hit = entries.pop(key, None)
        if hit is None or not np.array_equal(hit[0], u):
            return None
        self._entries = entries
        return hit[1]

    def put(self, u: FloatArray, key: tuple[int, int, DMPParams], parts: ForcingParts) -> None:
        entries = dict(self._entries)  # replaced whole: a reader in another thread never
        entries.pop(key, None)  # sees it half changed
        entries[key] = (u.copy(), _copy_parts(parts))
        while len(entries) > self.SIZE:
            entries.pop(next(iter(entries)))
        self._entries = entries


@dataclass(frozen=True)
class ForcingTerm:
    """A learned forcing term: a fitted base function and the edits of adaptations.

    A position-target base ``e`` contributes ``dmp_operator(e, e', e'')`` with
    known response ``e``; a forcing-target base (LWR) is a residual.

    Evaluating it applies every edit since L1 in turn, so its cost grows with the number
    of adaptations. A term made by :meth:`with_edit` takes over its parent's parts on the
    same grid (``u`` and ``params`` equal) when the parent was evaluated there and is still
    alive, applying only its own last edit: the same operations in the same order, so the
    same numbers to the last bit, and an adaptation's cost stays flat as corrections
    accumulate (``lap bench core``). The parent gives its entry up (one skill's lineage
    holds one set of evaluated parts, not one per version: a 60 s skill at 1 kHz is ~5 MB
    a grid); evaluated again (an undo, an older version produced), it evaluates every edit
    once more.
    """

    base: FittedFunction
    target: Target
    n_basis: int
    edits: tuple[SegmentEdit, ...] = ()
    _memo: _PartsMemo = field(default_factory=_PartsMemo, compare=False, repr=False)
    _parent: weakref.ReferenceType[ForcingTerm] | None = field(
        default=None, compare=False, repr=False
    )

    def parts(self, u: FloatArray, params: DMPParams) -> ForcingParts:
        """The forcing term at ``u`` (shape (n,)), split; zero beyond ``u = 1``."""
        u = np.asarray(u, dtype=np.float64)
        key = _PartsMemo.key(u, params)
        parts = self._memo.get(u, key)
        if parts is None:
            parent = self._parent() if self._parent is not None else None
            parts = parent._memo.take(u, key) if parent is not None else None
            if parts is not None:  # the parent's parts: all edits but this term's last
                edits = self.edits[-1:]
            else:
                parts, edits = self._base_parts(u), self.edits
            for edit in edits:
                edit.apply(u, parts, params)
            self._memo.put(u, key, parts)
        after = (u < 0.0) | (u > 1.0)
        if after.any():
            for a in (*parts.known, parts.residual):
                if a is not None:
                    a[after] = 0.0
        return parts

    def _base_parts(self, u: FloatArray) -> ForcingParts:
        if self.target == "position":
            e, e1, e2 = self.base.derivatives(u, 3)
            return ForcingParts((e, e1, e2))
        residual = self.base(u)
        zero = np.zeros_like(residual)
        return ForcingParts((zero, zero.copy(), zero.copy()), residual)

    def __call__(self, u: FloatArray, params: DMPParams) -> FloatArray:
        """Forcing term at ``u`` (shape (n,)) → (n, d); zero beyond ``u = 1``."""
        return self.parts(u, params).total(params)

    def with_edit(self, edit: SegmentEdit) -> ForcingTerm:
        return ForcingTerm(self.base, self.target, self.n_basis, (*self.edits, edit),
                           _parent=weakref.ref(self))  # fmt: skip


@dataclass(frozen=True)
class Rollout:
    """A DMP rollout on a uniform time grid.

    t : (n,) s; u : (n,) normalised time; x : (n,) phase;
    y : (n, d) the DMP's coordinates (m; for a pose DMP the last three are the
    orientation's chart, rad); yd : (n, d) /s; ydd : (n, d) /s²; f : (n, d)
    forcing term. For a pose DMP also orientation (n, 4) unit quaternions
    (x, y, z, w), omega (n, 3) world-frame angular velocity, rad/s, and
    omega_dot (n, 3) its derivative, rad/s² (central differences of omega).
    """

    t: FloatArray
    u: FloatArray
    x: FloatArray
    y: FloatArray
    yd: FloatArray
    ydd: FloatArray
    f: FloatArray
    orientation: FloatArray | None = None
    omega: FloatArray | None = None
    omega_dot: FloatArray | None = None

    @property
    def position(self) -> FloatArray:
        """Positions (n, 3) m of a pose rollout; all of ``y`` otherwise."""
        return self.y if self.orientation is None else self.y[:, :-3]

    @property
    def velocity(self) -> FloatArray:
        """Linear velocity (n, 3) m/s (see :attr:`position`)."""
        return self.yd if self.orientation is None else self.yd[:, :-3]

    @property
    def acceleration(self) -> FloatArray:
        """Linear acceleration (n, 3) m/s² (see :attr:`position`)."""
        return self.ydd if self.orientation is None else self.ydd[:, :-3]

    def as_trajectory(self) -> Trajectory:
        return Trajectory(self.t, self.position, orientation=self.orientation)


@dataclass(frozen=True)
class DMP:
    """A learned movement primitive.

    y0, goal : (d,) m; duration_s : tau, s; dt_s : sampling interval of the
    demonstration, the default rollout step, s. orientation_goal : (4,) unit
    quaternion (x, y, z, w) for a pose DMP, whose last three coordinates are
    then the orientation's chart relative to it (rad; the goal's is 0), or None.
    """

    y0: FloatArray
    goal: FloatArray
    duration_s: float
    dt_s: float
    forcing: ForcingTerm
    params: DMPParams = field(default_factory=DMPParams)
    orientation_goal: FloatArray | None = None

    @property
    def dims(self) -> int:
        """Position dimensions (3 for a pose DMP, whose state has 3 more)."""
        return int(self.y0.shape[0]) - (3 if self.is_pose else 0)

    @property
    def is_pose(self) -> bool:
        return self.orientation_goal is not None

    def to_coordinates(self, traj: Trajectory) -> FloatArray:
        """A trajectory in this DMP's coordinates, (n, d): positions, then the chart (pose)."""
        if self.orientation_goal is None:
            return traj.y
        if traj.orientation is None:
            raise ValueError("a pose DMP needs a trajectory with orientation")
        return np.hstack([traj.y, to_chart(traj.orientation, self.orientation_goal)])

    def forcing_term(self, u: FloatArray) -> FloatArray:
        """Forcing term over normalised time ``u`` (phase ``exp(-alpha_x u)``), (n, d)."""
        return self.forcing(u, self.params)

    def with_edit(self, edit: SegmentEdit) -> DMP:
        """The same primitive with one more adaptation of its forcing term."""
        return DMP(
            self.y0,
            self.goal,
            self.duration_s,
            self.dt_s,
            self.forcing.with_edit(edit),
            self.params,
            self.orientation_goal,
        )

    def rollout(
        self,
        *,
        duration_s: float | None = None,
        dt_s: float | None = None,
        goal: FloatArray | None = None,
        goal_orientation: FloatArray | None = None,
        n: int | None = None,
    ) -> Rollout:
        """Integrate the DMP exactly on a uniform grid.

        duration_s : execution time (default: the demonstration's); a shorter
            one runs faster (temporal scaling), the path is unchanged.
        dt_s / n : grid step or sample count (default: the demonstration's step).
        goal : new goal position, (d,) m (default: the demonstration's); for a
            pose DMP its 3 positions or all 6 coordinates.
        goal_orientation : (4,) new goal orientation of a pose DMP, unit
            quaternion (x, y, z, w): the start is re-expressed in the chart of
            the new goal, the shape is kept.
        """
        tau = self.duration_s if duration_s is None else float(duration_s)
        if not (np.isfinite(tau) and tau > 0):
            raise ValueError(f"duration_s must be a finite number > 0, got {duration_s!r}")
        if n is None:
            step = self.dt_s if dt_s is None else float(dt_s)
            if not (np.isfinite(step) and 0 < step <= tau):
                raise ValueError(f"dt_s must be in (0, duration_s], got {dt_s!r}")
            n = round(tau / step) + 1
        if n < 2:
            raise ValueError(f"a rollout needs at least 2 samples, got n={n}")
        g = self.goal if goal is None else np.asarray(goal, dtype=np.float64)
        if self.is_pose and g.shape == (self.dims,):
            g = np.concatenate([g, self.goal[self.dims :]])
        if g.shape != self.goal.shape or not np.isfinite(g).all():
            raise ValueError(f"goal must be {self.dims} finite numbers, got {goal!r}")
        y0, q_goal = self.y0, self.orientation_goal
        if goal_orientation is not None:
            if q_goal is None:
                raise ValueError("goal_orientation given, but this DMP has no orientation")
            qg = np.asarray(goal_orientation, dtype=np.float64)
            if qg.shape != (4,) or not np.isfinite(qg).all() or abs(np.linalg.norm(qg) - 1) > 1e-3:
                raise ValueError(
                    f"goal_orientation must be a unit quaternion, got {goal_orientation!r}"
                )
            qg = qg / np.linalg.norm(qg)
            q_start = from_chart(self.y0[None, -3:], q_goal)
            y0 = np.concatenate([self.y0[:-3], to_chart(q_start, qg)[0]])
            q_goal = qg
        t = np.linspace(0.0, tau, n)
        u = t / tau
        parts = self.forcing.parts(u, self.params)
        e, e1, e2 = parts.known
        f = parts.total(self.params)
        if parts.residual is not None:
            # Exact for a piecewise-linear input; on a coarse output grid
            # integrate on a finer one so that this holds to numerical
            # precision for a smooth input, and keep every k-th sample.
            k = -(-MIN_INTEGRATION_STEPS // (n - 1))
            if k > 1:
                u_fine = np.linspace(0.0, u[-1], (n - 1) * k + 1)
                r = self.forcing.parts(u_fine, self.params).residual
                assert r is not None
                r_e, r_e1 = (a[::k] for a in integrate(r, float(u_fine[1]), self.params))
            else:
                r_e, r_e1 = integrate(parts.residual, float(u[1]), self.params)
            e = e + r_e
            e1 = e1 + r_e1
            e2 = f - self.params.alpha_z * e1 - self.params.stiffness * e
        p, p1, p2 = attractor(u, y0, g)
        y, yd, ydd = p + e, (p1 + e1) / tau, (p2 + e2) / tau**2
        quat = omega = omega_dot = None
        if q_goal is not None:
            quat = from_chart(y[:, -3:], q_goal)
            omega = angular_velocity(y[:, -3:], yd[:, -3:])
            omega_dot = np.gradient(omega, t, axis=0)
        return Rollout(
            t=t,
            u=u,
            x=phase(u, self.params),
            y=y,
            yd=yd,
            ydd=ydd,
            f=f,
            orientation=quat,
            omega=omega,
            omega_dot=omega_dot,
        )


def learn(
    demo: Trajectory,
    approximator: FunctionApproximator | None = None,
    params: DMPParams | None = None,
) -> DMP:
    """Learn a DMP from one demonstration (any rate, any length; resampled to uniform).

    ``approximator`` defaults to :class:`BSplineLS` with 100 basis functions.
    A demonstration with orientation gives a pose DMP (see the module docstring),
    whose orientation goal is the demonstration's last orientation.
    """
    approx: FunctionApproximator = approximator or BSplineLS()
    params = params or DMPParams()
    demo = resample_uniform(demo)
    tau = demo.duration_s
    u = demo.t / tau
    q_goal = None if demo.orientation is None else demo.orientation[-1].copy()
    y = demo.y
    if demo.orientation is not None and q_goal is not None:
        y = np.hstack([demo.y, to_chart(demo.orientation, q_goal)])
    y0, goal = y[0].copy(), y[-1].copy()
    if q_goal is not None:
        goal[-3:] = 0.0  # exactly: the chart's origin is the goal orientation
    if approx.target == "position":
        p, _, _ = attractor(u, y0, goal)
        base = approx.fit(u, y - p, alpha_x=params.alpha_x, clamp=True)
    else:
        f = forcing_target(u, y, y0, goal, params)
        base = approx.fit(u, f, alpha_x=params.alpha_x)
    forcing = ForcingTerm(base, approx.target, approx.n_basis)
    return DMP(y0, goal, tau, tau / (demo.n - 1), forcing, params, q_goal)
