"""What the arm is asked to follow: the TCP reference, its approach, stop and hand-over.

A motion is a TCP pose path over path time ``s``: the position ``y(s)`` interpolated
linearly between samples, the orientation ``q(s)`` (unit quaternions scalar last, ``(x,
y, z, w)``; the tool pointing down for a position-only path) on the sphere: between
two samples the tool turns about one fixed axis at a constant rate (slerp), the
world-frame angular velocity ``omega_i = Log(q_{i+1} q_i^-1) / (t_{i+1} - t_i)``, which is
also the reference's angular velocity (times the rate). The reference advances ``s`` at a
*rate* (1: the path's own timing) that follows its target with a first-order lag, so
speed changes (impedance mode's slower reference) are smooth. A stop ramps the rate to
0 at ``1 / stop_time_s`` per second: the reference decelerates to a hold within
``stop_time_s`` from full speed, whatever the path's shape, and the arm follows it.

The approach from where the tool is to the path's first point is planned when the
motion *starts* (a minimum-jerk line at most 5 cm/s, turning the tool on the same
profile from its orientation to the path's first at most 0.5 rad/s, then a dwell for
the marker to settle), never from where the tool was when the request arrived: in between the arm
may have moved. The line is checked then, by the robot layer's
:func:`lap_common.robot.checks.check_approach`. A motion that takes over from a running
one (a hand-over) first brings the running one to rest exactly like a stop, then plans
its approach from there.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from lap_common.core.dmp import min_jerk
from lap_common.core.rotation import quat_exp, quat_log, quat_multiply, quat_to_matrix
from lap_common.robot.checks import APPROACH_GAP_M
from services.robot_sim import kernels

#: The tool pointing down as a unit quaternion, scalar last (x, y, z, w): a half turn
#: about the base's y axis (:data:`lap_common.robot.iiwa14.TOOL_DOWN`).
TOOL_DOWN_Q = np.array([0.0, 1.0, 0.0, 0.0])

#: After approaching a trajectory's first point the robot waits this long, s.
APPROACH_DWELL_S = 0.3
#: The approach goes at most this fast on average, m/s ...
APPROACH_SPEED_M_S = 0.05
#: ... and takes at least this long, s; ...
APPROACH_MIN_S = 0.5
#: ... and turns the tool at most this fast on average, rad/s ...
APPROACH_TURN_RAD_S = 0.5
#: ... when it is turned by more than this from the path's first orientation, rad.
APPROACH_GAP_RAD = 1e-3


@dataclass
class Reference:
    """A TCP path being executed: pose as a function of path time ``s``.

    t (n,) s from 0, y (n, 3) m, orientation (n, 4) unit quaternions (x, y, z, w) or None
    (the tool pointing down throughout); ``approach_s``: path time before which the robot
    is still approaching the first point; ``rate``: ds/dt; ``message``: why it ended
    early; ``clock_scale``: the path time ``s - approach_s`` times this is the time on
    the requested trajectory's own clock (its speed scale: its times were divided by it).
    """

    t: np.ndarray
    y: np.ndarray
    execution_id: str
    speed_scale: float = 1.0
    approach_s: float = 0.0
    s: float = 0.0
    rate: float = 1.0
    stopping: bool = False
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    message: str = ""
    orientation: np.ndarray | None = None
    clock_scale: float = 1.0

    def __post_init__(self) -> None:
        self._prepare()
        #: the path without its approach (t, y), for re-planning the approach at start
        self.path: tuple[np.ndarray, np.ndarray] = (self.t, self.y)
        #: ... and its orientations (None: the tool down)
        self.path_orientation: np.ndarray | None = self.orientation

    def _prepare(self) -> None:
        t = np.asarray(self.t, dtype=float)
        y = np.asarray(self.y, dtype=float)
        self.t, self.y = t, y
        self._tl: list[float] = t.tolist()
        dt = np.diff(t)
        self._slope = np.diff(y, axis=0) / dt[:, None]  # (n - 1, 3) m/s
        self._duration = float(self._tl[-1])
        self._last = t.size - 2
        self._i = 0
        if self.orientation is None:
            quat = np.repeat(TOOL_DOWN_Q[None], t.size, axis=0)
        else:
            quat = np.asarray(self.orientation, dtype=float)
            quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        self._quat = np.ascontiguousarray(quat)
        # per segment: the world-frame angular velocity of the slerp, rad/s
        rel = quat_multiply(quat[1:], quat[:-1] * np.array([-1.0, -1.0, -1.0, 1.0]))
        rel *= np.where(rel[:, 3:4] < 0.0, -1.0, 1.0)  # the short way round
        self._omega = np.ascontiguousarray(quat_log(rel) / dt[:, None])  # (n - 1, 3)
        #: the tool turns somewhere on the path (else its orientation is the first's)
        turning = np.flatnonzero(np.any(self._omega != 0.0, axis=1))
        self.turns = bool(turning.size)
        # from this segment on the tool turns no more (a position path after its approach)
        self._still_from = int(turning[-1]) + 1 if turning.size else 0
        self._R_still = quat_to_matrix(quat[self._still_from])
        self._w_still = np.zeros(3)

    def replan(
        self,
        t: np.ndarray,
        y: np.ndarray,
        approach_s: float,
        orientation: np.ndarray | None = None,
    ) -> None:
        """New samples (an approach planned from elsewhere); ``s`` starts again at 0."""
        self.t, self.y, self.approach_s, self.s = t, y, approach_s, 0.0
        self.orientation = orientation
        self._prepare()

    @property
    def ref_t(self) -> float:
        """The time on the requested trajectory's own clock (before its speed scale) that
        the reference is at now, s: 0 during the approach."""
        s = self.s - self.approach_s
        return s * self.clock_scale if s > 0.0 else 0.0

    @property
    def duration_s(self) -> float:
        return self._duration

    @property
    def done(self) -> bool:
        return self.s >= self._duration

    @property
    def halted(self) -> bool:
        """Stopped and at rest."""
        return self.stopping and self.rate <= 0.0

    @property
    def progress(self) -> float:
        span = self._duration - self.approach_s
        if span <= 0:
            return 1.0
        return min(max((self.s - self.approach_s) / span, 0.0), 1.0)  # (np.clip: 20x slower)

    def _segment(self, s: float) -> int:
        """i with t[i] <= s < t[i+1] (clipped to the first and last segment). ``s`` mostly
        grows by a step: a cursor walks forward, a bisection serves a jump back."""
        tl, i = self._tl, self._i
        if tl[i] > s:
            i = min(max(bisect.bisect_right(tl, s) - 1, 0), self._last)
        while i < self._last and tl[i + 1] <= s:
            i += 1
        self._i = i
        return i

    def position_at(self, s: float) -> np.ndarray:
        """The path's position (3,) m at path time ``s`` (clipped to the path)."""
        s = min(max(s, 0.0), self._duration)
        i = self._segment(s)
        out: np.ndarray = self.y[i] + self._slope[i] * (s - self._tl[i])
        return out

    def orientation_at(self, s: float) -> np.ndarray:
        """The path's orientation (4,) at path time ``s`` (clipped): a unit quaternion,
        scalar last (x, y, z, w)."""
        s = min(max(s, 0.0), self._duration)
        i = self._segment(s)
        turn = quat_exp(self._omega[i] * (s - self._tl[i]))
        out: np.ndarray = quat_multiply(turn, self._quat[i])
        out /= float(np.linalg.norm(out))
        return out

    def point(self) -> tuple[np.ndarray, np.ndarray]:
        """Reference position (3,) m and velocity (3,) m/s now (new arrays)."""
        pos, vel = np.empty(3), np.empty(3)
        self.point_into(pos, vel)
        return pos, vel

    def pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Reference position (3,) m, velocity (3,) m/s, orientation (3, 3) (axes as
        columns) and angular velocity (3,) rad/s now (new arrays)."""
        pos, vel, R, w = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty(3)
        R_now, w_now = self.pose_into(pos, vel, R, w)
        return pos, vel, R_now.copy(), w_now.copy()

    def point_into(self, pos: np.ndarray, vel: np.ndarray) -> None:
        """:meth:`point` into the buffers ``pos``, ``vel`` (3,): the 1 kHz path."""
        s = self.s if self.s < self._duration else self._duration
        i = self._segment(s)
        slope = self._slope[i]
        np.multiply(slope, s - self._tl[i], out=pos)
        pos += self.y[i]
        if s >= self._duration:
            vel[:] = 0.0
        else:
            np.multiply(slope, self.rate, out=vel)

    def pose_into(
        self, pos: np.ndarray, vel: np.ndarray, R: np.ndarray, w: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`pose` into buffers: the 1 kHz path. Returns the orientation (3, 3) and
        angular velocity (3,) to use: ``R`` and ``w`` filled, or (where the tool turns no
        more, e.g. a position path after its approach) constant arrays of the reference,
        not to be written to: such a step costs nothing over :meth:`point_into`."""
        self.point_into(pos, vel)  # (leaves the cursor on the segment of s)
        i = self._i
        if i >= self._still_from:
            return self._R_still, self._w_still
        s = self.s if self.s < self._duration else self._duration
        rate = 0.0 if s >= self._duration else self.rate
        kernels.slerp_into(self._quat[i], self._omega[i], s - self._tl[i], rate, R, w)
        return R, w

    def advance(self, dt: float, target_rate: float, stop_time_s: float, lag_s: float) -> None:
        """One step of ``dt`` s: the rate toward ``target_rate`` with the time constant
        ``lag_s`` (or down to 0 at ``1 / stop_time_s`` per s when stopping), then ``s``."""
        if self.stopping:
            rate = self.rate - dt / stop_time_s
            self.rate = rate if rate > 0.0 else 0.0
        else:
            alpha = dt / lag_s
            self.rate += (target_rate - self.rate) * (alpha if alpha < 1.0 else 1.0)
        s = self.s + self.rate * dt
        self.s = s if s < self._duration else self._duration

    def rest_s(self, dt: float, stop_time_s: float) -> float:
        """Where (path time, s) a stop starting now brings the reference to rest: the same
        discrete ramp :meth:`advance` will run."""
        s, rate = self.s, self.rate
        while rate > 0.0 and s < self._duration:
            rate = max(0.0, rate - dt / stop_time_s)
            s = min(s + rate * dt, self._duration)
        return s


def plan_approach(
    here: np.ndarray, t: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`plan_pose_approach` of a position path (the tool's orientation not turned)."""
    ta, ya, approach, _ = plan_pose_approach(here, None, t, y, None)
    return ta, ya, approach


def plan_pose_approach(
    here: np.ndarray,
    here_q: np.ndarray | None,
    t: np.ndarray,
    y: np.ndarray,
    orientation: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray | None]:
    """Prefix the path ``t`` (n,) s, ``y`` (n, 3) m with an approach from ``here`` (3,) m.

    Minimum jerk along the straight line (so it starts and ends at rest), taking
    ``gap / APPROACH_SPEED_M_S`` but at least :data:`APPROACH_MIN_S`, then a dwell of
    :data:`APPROACH_DWELL_S` for the marker to settle on the plate. With ``here_q`` (4,)
    (the tool's orientation, x, y, z, w) the tool turns on the same profile to the path's
    first orientation (``orientation[0]``; the tool down when None), the short way round,
    taking at least ``angle / APPROACH_TURN_RAD_S``. Returns the new ``t, y``, the path
    time at which the path itself begins (0: no approach needed) and the orientations
    (None when neither ``here_q`` nor ``orientation`` was given).
    """
    first_q = TOOL_DOWN_Q if orientation is None else np.asarray(orientation[0], dtype=float)
    angle = 0.0
    if here_q is not None:
        here_q = np.asarray(here_q, dtype=float)
        if float(np.dot(here_q, first_q)) < 0.0:
            here_q = -here_q
        rel = quat_multiply(first_q, here_q * np.array([-1.0, -1.0, -1.0, 1.0]))
        turn = quat_log(rel[None])[0]  # here -> first, world frame
        angle = float(np.linalg.norm(turn))
    gap = float(np.linalg.norm(y[0] - here))
    if gap <= APPROACH_GAP_M and angle <= APPROACH_GAP_RAD:
        return t, y, 0.0, _pose(orientation, here_q, t.size)
    approach = max(APPROACH_MIN_S, gap / APPROACH_SPEED_M_S, angle / APPROACH_TURN_RAD_S)
    ta = np.linspace(0.0, approach, max(int(approach * 100), 2))
    b, _, _ = min_jerk(ta / approach)
    ya = here + b[:, None] * (y[0] - here)
    approach += APPROACH_DWELL_S
    quat = None
    if here_q is not None or orientation is not None:
        path_q = _pose(orientation, here_q, t.size)
        assert path_q is not None
        qa = (
            np.repeat(first_q[None], ta.size, axis=0)
            if here_q is None
            else quat_multiply(quat_exp(b[:, None] * turn[None]), here_q[None])
        )
        quat = np.vstack([qa, path_q[:1], path_q[1:]])
    return (
        np.concatenate([ta, [approach], t[1:] + approach]),
        np.vstack([ya, y[:1], y[1:]]),
        approach,
        quat,
    )


def _pose(orientation: np.ndarray | None, here_q: np.ndarray | None, n: int) -> np.ndarray | None:
    """The path's orientations (n, 4): as given, the tool down when a turn needs them."""
    if orientation is not None:
        return np.asarray(orientation, dtype=float)
    return None if here_q is None else np.repeat(TOOL_DOWN_Q[None], n, axis=0)
