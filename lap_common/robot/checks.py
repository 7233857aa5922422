"""Whether the iiwa 14 may execute a TCP path: the checks before any motion (pure numpy).

:func:`check_path` is what a driver (robot-sim, a real robot's bridge) runs on a
request before it accepts it: the samples are well formed, the motion lasts at most
:data:`~lap_common.robot.iiwa14.MAX_EXECUTION_S`, every point is in the workspace, the
straight approach from the tool to the first point keeps out of the base column, and
the joint path (:func:`lap_common.robot.kinematics.joint_path`, every sample) reaches
every point with the tool down (or, for a full-pose path, in the orientation of each
sample: unit quaternions scalar last, ``(x, y, z, w)``), stays inside the joint ranges
and moves no joint faster than ``velocity_margin`` of its datasheet speed. Vectorised: a
20 s path at 500 Hz is checked in tens of milliseconds (``lap bench robot``: ``check_ms_20s``).

:func:`check_approach` is the cheap part (microseconds, no IK) that a driver repeats on
its stepping thread at the moment a motion starts, from where the tool is then.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lap_common.robot.iiwa14 import (
    HOLDER_LENGTH_M,
    HOME_POSTURE,
    JOINT_RANGE,
    JOINT_SPEED,
    MAX_EXECUTION_S,
    MIN_REACH_M,
    RANGE_CHECK_MARGIN_RAD,
    REACH,
    REACH_MARGIN_M,
    SHOULDER,
    VELOCITY_MARGIN,
    WRIST_TO_FLANGE_M,
)
from lap_common.robot.kinematics import (
    forward_kinematics,
    joint_path,
    orientation_error,
    orientation_matrices,
)

FloatArray = NDArray[np.float64]

__all__ = [
    "MAX_EXECUTION_S", "CheckedPath", "TrajectoryRejected", "check_approach", "check_path",
    "outside_workspace",
]  # fmt: skip

#: A path the IK follows worse than this is refused (the tool cannot point down there), m.
IK_ERROR_LIMIT_M = 0.002
#: ... or whose orientation it misses by more than this (a full-pose path), degrees.
IK_ERROR_LIMIT_DEG = 0.5
#: A path shorter than this is refused, s.
MIN_DURATION_S = 0.05
#: Speed scales accepted (the path's times are divided by it).
MAX_SPEED_SCALE = 10.0
#: The tool closer than this to the first point needs no approach, m.
APPROACH_GAP_M = 1e-4


class TrajectoryRejected(ValueError):  # noqa: N818 - reads as what happened
    """A trajectory the robot must not execute; the message says why."""


@dataclass(frozen=True)
class CheckedPath:
    """A path :func:`check_path` accepted.

    t : (n,) s from 0, after the speed scale; y : (n, 3) m, the TCP path as given;
    q : (n, 7) rad, the joint path it takes (tool down, from the seed's branch);
    orientation : (n, 4) the unit quaternions (x, y, z, w) normalised, or None (tool down).
    """

    t: FloatArray
    y: FloatArray
    q: FloatArray
    orientation: FloatArray | None = None


def _wrist_offset(holder_length_m: float) -> float:
    """TCP → wrist point (A6) with the tool pointing down: straight up by this, m."""
    return holder_length_m + WRIST_TO_FLANGE_M


_DOWN = np.array([0.0, 0.0, -1.0])


def outside_workspace(
    y: FloatArray, holder_length_m: float = HOLDER_LENGTH_M, tool_axis: FloatArray | None = None
) -> int | None:
    """Index of the first point of ``y`` (n, 3) m outside the reachable workspace, or None.

    The wrist point is behind the TCP along the tool axis (``tool_axis`` (n, 3) or (3,),
    unit, world frame: the TCP frame's z; default pointing down, so the wrist is straight
    above the TCP); it must be within ``REACH - REACH_MARGIN_M`` of the shoulder and at
    least ``MIN_REACH_M`` from it, and the TCP above the floor (z >= 0).
    """
    y = np.asarray(y, dtype=float)
    axis = _DOWN if tool_axis is None else np.asarray(tool_axis, dtype=float)
    wrist = y - _wrist_offset(holder_length_m) * axis
    with np.errstate(over="ignore", invalid="ignore"):
        reach = np.linalg.norm(wrist - SHOULDER, axis=1)
    ok = (reach <= REACH - REACH_MARGIN_M) & (y[:, 2] >= 0.0) & (reach >= MIN_REACH_M)
    bad = np.flatnonzero(~ok)
    return int(bad[0]) if bad.size else None


def _fmt(p: FloatArray | tuple[float, ...]) -> str:
    return ", ".join(f"{float(v):.3f}" for v in p)


def check_approach(
    here: FloatArray,
    first: FloatArray,
    holder_length_m: float = HOLDER_LENGTH_M,
    here_axis: FloatArray | None = None,
    first_axis: FloatArray | None = None,
) -> None:
    """Refuse the straight approach from the tool at ``here`` (3,) m to ``first`` (3,) m.

    ``here_axis``, ``first_axis`` (3,): the tool axis (the TCP frame's z, world frame)
    there and at the first point (default: pointing down); the wrist is checked on the
    line between its two ends (the approach turns the tool with the same profile as it
    moves it: the wrist's path is that line up to the small bow of the turn).

    ``first`` must be in the workspace (:func:`outside_workspace`); the reach limit and
    the floor bound convex regions, so the line between two points inside them stays
    inside; what it can cross is the ball of ``MIN_REACH_M`` around the shoulder (the
    base column), which it must not enter (a tool already in it, e.g. after free-drive,
    may leave it). Closed form, no IK: microseconds, for the stepping thread at the start
    of a motion. Raises :class:`TrajectoryRejected`.
    """
    hx, hy, hz = (float(v) for v in here)
    fx, fy, fz = (float(v) for v in first)
    if not all(math.isfinite(v) for v in (hx, hy, hz, fx, fy, fz)):
        raise TrajectoryRejected("NaN or infinite value in the approach")
    off = _wrist_offset(holder_length_m)
    hax, hay, haz = (float(v) for v in (_DOWN if here_axis is None else here_axis))
    fax, fay, faz = (float(v) for v in (_DOWN if first_axis is None else first_axis))
    if not all(math.isfinite(v) for v in (hax, hay, haz, fax, fay, faz)):
        raise TrajectoryRejected("NaN or infinite value in the approach's orientation")
    # the wrist points at both ends
    wfx, wfy, wfz = fx - off * fax, fy - off * fay, fz - off * faz
    whx, why, whz = hx - off * hax, hy - off * hay, hz - off * haz
    sx, sy, sz = (float(v) for v in SHOULDER)
    reach = math.sqrt((wfx - sx) ** 2 + (wfy - sy) ** 2 + (wfz - sz) ** 2)
    if not (MIN_REACH_M <= reach <= REACH - REACH_MARGIN_M and fz >= 0.0):
        raise TrajectoryRejected(
            f"the first point ({_fmt((fx, fy, fz))}) m is outside the reachable workspace"
        )
    if (fx - hx) ** 2 + (fy - hy) ** 2 + (fz - hz) ** 2 <= APPROACH_GAP_M**2:
        return
    dx, dy, dz = wfx - whx, wfy - why, wfz - whz
    a = dx * dx + dy * dy + dz * dz
    if a <= 1e-18:
        return
    # the wrist w(s) = w0 + s d, s in [0, 1]: where |w(s) - shoulder| = MIN_REACH_M
    ox, oy, oz = whx - sx, why - sy, whz - sz
    c = ox * ox + oy * oy + oz * oz - MIN_REACH_M**2
    if c <= 0.0:
        return  # starts inside: the ball is convex, the line only leaves it
    b = 2.0 * (dx * ox + dy * oy + dz * oz)
    disc = b * b - 4.0 * a * c
    if disc <= 0.0:
        return
    s = (-b - math.sqrt(disc)) / (2.0 * a)  # the first crossing: entering
    if 0.0 <= s < 1.0:
        p = (hx + s * (fx - hx), hy + s * (fy - hy), hz + s * (fz - hz))
        raise TrajectoryRejected(
            f"the approach from the tool ({_fmt((hx, hy, hz))}) m to the first point passes "
            f"outside the reachable workspace, through the robot's base at ({_fmt(p)}) m"
        )


def _samples(t: FloatArray, y: FloatArray, speed_scale: float) -> tuple[FloatArray, FloatArray]:
    """The well-formedness and duration checks; returns (t from 0 after the scale, y)."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if y.ndim != 2 or y.shape[1] != 3 or t.shape != (y.shape[0],):
        raise TrajectoryRejected(f"expected t (n,) and y (n, 3), got {t.shape} and {y.shape}")
    if t.size < 2:
        raise TrajectoryRejected(f"too short: {t.size} samples")
    if not (np.isfinite(t).all() and np.isfinite(y).all()):
        raise TrajectoryRejected("NaN or infinite value in the trajectory")
    if not (math.isfinite(speed_scale) and 0 < speed_scale <= MAX_SPEED_SCALE):
        raise TrajectoryRejected(
            f"speed scale must be in (0, {MAX_SPEED_SCALE:g}], got {speed_scale}"
        )
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0)) + 1
        raise TrajectoryRejected(f"time does not increase at sample {i} ({t[i]} s)")
    t = (t - t[0]) / speed_scale
    if t[-1] < MIN_DURATION_S:
        raise TrajectoryRejected(f"too short: {t[-1]:.3f} s")
    if t[-1] > MAX_EXECUTION_S:
        raise TrajectoryRejected(
            f"too long: {t[-1]:.6g} s at speed scale {speed_scale:g}; the robot executes "
            f"at most {MAX_EXECUTION_S:.0f} s (a work cycle)"
        )
    return t, y


def check_path(
    t: FloatArray,
    y: FloatArray,
    speed_scale: float,
    seed: FloatArray,
    *,
    approach: bool = True,
    holder_length_m: float = HOLDER_LENGTH_M,
    posture: FloatArray = HOME_POSTURE,
    velocity_margin: float = VELOCITY_MARGIN,
    orientation: FloatArray | None = None,
) -> CheckedPath:
    """Check a TCP path before any motion; raise :class:`TrajectoryRejected` naming why.

    In order: the samples (shapes, finite, time strictly increasing, ``speed_scale`` in
    (0, 10]); the duration after the scale (at least :data:`MIN_DURATION_S`, at most
    :data:`MAX_EXECUTION_S`: a work cycle; a longer motion is refused, not truncated);
    every point in the workspace (:func:`outside_workspace`); with ``approach``, the
    straight approach from the tool (the forward kinematics of ``seed``) to the first
    point (:func:`check_approach`; not for a path the tool is not sent along, e.g. an
    operator's push); then on the joint path at every sample: the IK reaches each point
    within :data:`IK_ERROR_LIMIT_M` (and, with ``orientation``, each orientation within
    :data:`IK_ERROR_LIMIT_DEG`; a pose it cannot reach is refused naming the first such
    sample), no joint comes within ``RANGE_CHECK_MARGIN_RAD``
    of its range, and no joint moves faster between two samples than
    ``velocity_margin`` of its datasheet speed (a wiggle between samples far apart in
    time would be caught on the samples themselves: there is no decimation).

    Parameters
    ----------
    t : array, shape (n,)
        Sample times, s (any origin).
    y : array, shape (n, 3)
        TCP positions, m.
    speed_scale : float
        The path runs this much faster than its times say.
    seed : array, shape (7,)
        The robot's joints now, rad: where the tool is and which IK branch it is on.
    approach : bool
        Check the approach from the tool to the first point as well.
    holder_length_m, posture, velocity_margin
        The tool (flange → TCP, m), the posture the redundancy is resolved toward (rad),
        the fraction of the datasheet joint speeds allowed.
    orientation : array, shape (n, 4), optional
        The tool's orientation per sample (a full-pose path): unit quaternions, scalar
        last (x, y, z, w). Default: the tool pointing down throughout.

    Returns
    -------
    CheckedPath
        ``t`` from 0 after the scale (s), ``y`` (m) and the joint path ``q`` (n, 7) rad.
    """
    t, y = _samples(t, y, speed_scale)
    R: FloatArray | None = None
    quat: FloatArray | None = None
    if orientation is not None:
        try:
            R = orientation_matrices(orientation, y.shape[0])
        except ValueError as exc:
            raise TrajectoryRejected(str(exc)) from None
        quat = np.asarray(orientation, dtype=float)
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    axis = None if R is None else R[:, :, 2]
    bad = outside_workspace(y, holder_length_m, axis)
    if bad is not None:
        raise TrajectoryRejected(
            f"point {bad} ({_fmt(y[bad])}) m at {t[bad]:.3f} s is outside the reachable workspace"
        )
    seed = np.asarray(seed, dtype=float)
    if seed.shape != (7,) or not np.isfinite(seed).all():
        raise TrajectoryRejected(f"the robot's joints must be 7 finite angles, got {seed}")
    if approach:
        here, R_here = forward_kinematics(seed[None], holder_length_m)
        check_approach(
            here[0], y[0], holder_length_m, R_here[0, :, 2], None if axis is None else axis[0]
        )
    q = joint_path(y, seed, posture=posture, holder_length_m=holder_length_m, orientation=quat)
    x, Rq = forward_kinematics(q, holder_length_m)
    x_err = np.sqrt(np.sum((x - y) ** 2, axis=1))
    r_err = np.zeros_like(x_err)
    if R is not None:
        r_err = np.degrees(np.linalg.norm(orientation_error(Rq, R), axis=1))
    missed = (x_err > IK_ERROR_LIMIT_M) | (r_err > IK_ERROR_LIMIT_DEG)
    if missed.any():
        k = int(np.argmax(missed))
        if quat is None:
            how = "with the tool pointing down"
        else:
            how = f"in its orientation (qx, qy, qz, qw) = ({_fmt(quat[k])})"
        raise TrajectoryRejected(
            f"the path cannot be followed: the pose at point {k} ({_fmt(y[k])}) m at "
            f"{t[k]:.3f} s cannot be reached {how} (IK error {x_err[k] * 1000:.1f} mm, "
            f"{r_err[k]:.1f}°)"
        )
    near = np.abs(q) > JOINT_RANGE - RANGE_CHECK_MARGIN_RAD
    if near.any():
        k, j = (int(v) for v in np.argwhere(near)[0])
        raise TrajectoryRejected(
            f"joint A{j + 1} would reach its range (±{math.degrees(JOINT_RANGE[j]):.0f}°) "
            f"at {t[k]:.3f} s"
        )
    speed = np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None]
    over = speed > JOINT_SPEED * velocity_margin
    if over.any():
        k, j = (int(v) for v in np.argwhere(over)[0])
        raise TrajectoryRejected(
            f"joint A{j + 1} would move at {math.degrees(speed[k, j]):.0f}°/s at "
            f"{t[k]:.3f} s, over {velocity_margin:.0%} of its limit "
            f"({math.degrees(JOINT_SPEED[j]):.0f}°/s); slow the trajectory down"
        )
    return CheckedPath(t, y, q, quat)
