"""What the arm is asked to follow: the TCP reference, its approach, stop and hand-over.

A motion is a TCP path ``y(s)`` over path time ``s``. The reference advances ``s`` at a
*rate* (1: the path's own timing) that follows its target with a first-order lag, so
speed changes (impedance mode's slower reference) are smooth. A stop ramps the rate to
0 at ``1 / stop_time_s`` per second: the reference decelerates to a hold within
``stop_time_s`` from full speed, whatever the path's shape, and the arm follows it.

The approach from where the tool is to the path's first point is planned when the
motion *starts* (a minimum-jerk line at most 5 cm/s, then a dwell for the marker to
settle), never from where the tool was when the request arrived: in between the arm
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
from lap_common.robot.checks import APPROACH_GAP_M

#: After approaching a trajectory's first point the robot waits this long, s.
APPROACH_DWELL_S = 0.3
#: The approach goes at most this fast on average, m/s ...
APPROACH_SPEED_M_S = 0.05
#: ... and takes at least this long, s.
APPROACH_MIN_S = 0.5


@dataclass
class Reference:
    """A TCP path being executed: position as a function of path time ``s``.

    t (n,) s from 0, y (n, 3) m; ``approach_s``: path time before which the robot is
    still approaching the first point; ``rate``: ds/dt; ``message``: why it ended early.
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

    def __post_init__(self) -> None:
        self._prepare()
        #: the path without its approach (t, y), for re-planning the approach at start
        self.path: tuple[np.ndarray, np.ndarray] = (self.t, self.y)

    def _prepare(self) -> None:
        t = np.asarray(self.t, dtype=float)
        y = np.asarray(self.y, dtype=float)
        self.t, self.y = t, y
        self._tl: list[float] = t.tolist()
        self._slope = np.diff(y, axis=0) / np.diff(t)[:, None]  # (n - 1, 3) m/s
        self._duration = float(self._tl[-1])
        self._last = t.size - 2
        self._i = 0

    def replan(self, t: np.ndarray, y: np.ndarray, approach_s: float) -> None:
        """New samples (an approach planned from elsewhere); ``s`` starts again at 0."""
        self.t, self.y, self.approach_s, self.s = t, y, approach_s, 0.0
        self._prepare()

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

    def point(self) -> tuple[np.ndarray, np.ndarray]:
        """Reference position (3,) m and velocity (3,) m/s now (new arrays)."""
        pos, vel = np.empty(3), np.empty(3)
        self.point_into(pos, vel)
        return pos, vel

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
    """Prefix the path ``t`` (n,) s, ``y`` (n, 3) m with an approach from ``here`` (3,) m.

    Minimum jerk along the straight line (so it starts and ends at rest), taking
    ``gap / APPROACH_SPEED_M_S`` but at least :data:`APPROACH_MIN_S`, then a dwell of
    :data:`APPROACH_DWELL_S` for the marker to settle on the plate. Returns the new
    ``t, y`` and the path time at which the path itself begins (0: no approach needed).
    """
    gap = float(np.linalg.norm(y[0] - here))
    if gap <= APPROACH_GAP_M:
        return t, y, 0.0
    approach = max(APPROACH_MIN_S, gap / APPROACH_SPEED_M_S)
    ta = np.linspace(0.0, approach, max(int(approach * 100), 2))
    b, _, _ = min_jerk(ta / approach)
    ya = here + b[:, None] * (y[0] - here)
    approach += APPROACH_DWELL_S
    return (
        np.concatenate([ta, [approach], t[1:] + approach]),
        np.vstack([ya, y[:1], y[1:]]),
        approach,
    )
