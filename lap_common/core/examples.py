"""Generated trajectories: the paper's eight-figure experiment, and random test curves.

The eight is a lemniscate of Gerono drawn on a horizontal plate: the upper
loop (y > 0) first, then the lower loop, starting and ending at rest at the
crossing point. The paper's D1 is deliberately wrong, its lower half too
big; the operator's correction D2 shrinks the middle of the lower loop back
while the robot runs at reduced speed in impedance mode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lap_common.core.dmp import min_jerk
from lap_common.core.rotation import quat_exp, quat_multiply
from lap_common.core.trajectory import Trajectory

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class EightSpec:
    """Geometry and timing of the eight, SI units.

    centre_m : centre of the figure on the plate (x, y, z), m
    width_m : width of the upper loop, m; height_m : height of the upper loop, m
    duration_s : time to draw it once, s; rate_hz : sampling rate, Hz
    lower_scale : size of the lower loop relative to the upper (1.5: the wrong eight)
    """

    centre_m: tuple[float, float, float] = (0.55, 0.0, 0.10)
    width_m: float = 0.16
    height_m: float = 0.10
    duration_s: float = 20.0
    rate_hz: float = 1000.0
    lower_scale: float = 1.5


def _smooth_bump(s: FloatArray, rise: float) -> FloatArray:
    """0 outside [0, 1], 1 on [rise, 1 - rise], minimum-jerk flanks."""
    up, _, _ = min_jerk(s / rise)
    down, _, _ = min_jerk((1.0 - s) / rise)
    out: FloatArray = np.minimum(up, down)
    return out


def eight_path(theta: FloatArray, spec: EightSpec, lower_scale: FloatArray | float) -> FloatArray:
    """Points of the eight at curve parameter ``theta`` in [0, 2 pi], shape (n, 3), m.

    The lower loop (theta in (pi, 2 pi)) is scaled by ``lower_scale``
    (scalar or per-sample), blended in smoothly around the crossing at
    theta = pi so that the path has no kink; the pen presses slightly harder
    in the loops (z varies by 0.5 mm), as in the paper's setup.
    """
    cx, cy, cz = spec.centre_m
    blend, _, _ = min_jerk((theta - np.pi + 0.3) / 0.6)
    scale = 1.0 + (np.asarray(lower_scale) - 1.0) * blend
    x = cx + spec.width_m * np.sin(theta) * np.cos(theta) * scale
    y = cy + spec.height_m * np.sin(theta) * scale
    z = cz - 0.0005 * np.sin(theta) ** 2
    return np.column_stack([x, y, z])


#: The pen pointing straight down onto the plate: a half turn about the world y axis
#: (the robot's ``TOOL_DOWN``), quaternion (x, y, z, w).
PEN_DOWN = np.array([0.0, 1.0, 0.0, 0.0])


@dataclass(frozen=True)
class TiltSpec:
    """How the pen is held on the eight (the ``tilt`` task), degrees.

    tilt_deg : on the lower loop the demonstration tilts the pen this far from the
        plate normal, about the world x axis (the wrong tilt; smooth onset and release)
    yaw_deg : the pen also turns about its own axis along the path, ``yaw_deg sin(theta)``
        (so that all three rotation axes move)
    """

    tilt_deg: float = 20.0
    yaw_deg: float = 15.0


def pen_orientation(
    theta: FloatArray, spec: TiltSpec, tilt_scale: FloatArray | float
) -> FloatArray:
    """The pen's orientation at curve parameter ``theta`` (n,), quaternions (n, 4).

    ``tilt_scale`` (scalar or per sample) multiplies the lower loop's tilt
    (1: the demonstration's, 0: upright).
    """
    lower = _smooth_bump((np.asarray(theta) - np.pi) / np.pi, 0.25)
    tilt = np.radians(spec.tilt_deg) * lower * tilt_scale
    yaw = np.radians(spec.yaw_deg) * np.sin(theta)
    n = np.size(theta)
    r_tilt = np.zeros((n, 3))
    r_tilt[:, 0] = tilt
    r_yaw = np.zeros((n, 3))
    r_yaw[:, 2] = yaw
    # world-frame tilt after the yaw about the pen's own (down-pointing) axis
    q_pen = quat_multiply(PEN_DOWN[None, :], quat_exp(r_yaw))
    return quat_multiply(quat_exp(r_tilt), q_pen)


def eight_demo(spec: EightSpec | None = None, tilt: TiltSpec | None = None) -> Trajectory:
    """D1: the wrong eight (lower loop ``spec.lower_scale`` too big), rest to rest.

    With ``tilt`` it is a full pose: the pen held wrongly tilted on the lower loop.
    """
    spec = spec or EightSpec()
    n = round(spec.duration_s * spec.rate_hz) + 1
    t = np.linspace(0.0, spec.duration_s, n)
    b, _, _ = min_jerk(t / spec.duration_s)
    theta = 2 * np.pi * b
    y = eight_path(theta, spec, spec.lower_scale)
    if tilt is None:
        return Trajectory(t, y)
    return Trajectory.from_arrays(t, y, orientation=pen_orientation(theta, tilt, 1.0))


@dataclass(frozen=True)
class CorrectionSpec:
    """How the operator corrects the eight.

    theta_start, theta_end : part of the curve corrected (radians of the curve
        parameter; the default is the middle of the lower loop)
    slowdown : the robot's speed in impedance mode relative to normal (0.5: half)
    noise_m : standard deviation of the position sensor noise, m
    rate_hz : sampling rate of the recording, Hz
    target_scale : the lower loop's size the operator wants
    seed : noise seed
    speed_wobble : the robot's progress speed inside the segment varies by this
        fraction around ``slowdown`` (an operator pushing along the path), 0 to < 1
    target_tilt : with a :class:`TiltSpec`, the fraction of the lower loop's tilt
        the operator leaves (0: holds the pen upright)
    noise_deg : orientation sensor noise, degrees (standard deviation per axis)
    """

    theta_start: float = 1.15 * np.pi
    theta_end: float = 1.85 * np.pi
    slowdown: float = 0.5
    noise_m: float = 0.0002
    rate_hz: float = 1000.0
    target_scale: float = 1.0
    seed: int = 0
    speed_wobble: float = 0.0
    target_tilt: float = 0.0
    noise_deg: float = 0.02


def eight_correction(
    spec: EightSpec | None = None,
    corr: CorrectionSpec | None = None,
    tilt: TiltSpec | None = None,
    *,
    ref_t: bool = False,
) -> tuple[Trajectory, Trajectory]:
    """D2, the recorded correction run, and the operator's intended path on D1's timing.

    The robot runs D1's timing, except that between ``theta_start`` and
    ``theta_end`` it is in impedance mode and advances ``slowdown`` times as
    fast while the operator shrinks the lower loop to ``target_scale`` (with
    smooth onset and release). Returns ``(d2, intended)``: D2 sampled at
    ``corr.rate_hz`` with sensor noise and the ``impedance`` flag, and the
    noise-free corrected path on D1's time grid (the ground truth of an
    alignment). With ``tilt`` both have orientation (the operator also turns
    the pen to ``corr.target_tilt`` of its tilt); ``ref_t`` gives D2 the D1
    time the robot tracked at each sample (as robot-sim records it).
    """
    spec = spec or EightSpec()
    corr = corr or CorrectionSpec()
    if not 0 < corr.slowdown <= 1:
        raise ValueError(f"slowdown must be in (0, 1], got {corr.slowdown}")
    if not 0 <= corr.speed_wobble < 1:
        raise ValueError(f"speed_wobble must be in [0, 1), got {corr.speed_wobble}")
    T = spec.duration_s

    # Curve parameter as a function of D1's time, and its inverse.
    t_fine = np.linspace(0.0, T, 200_001)
    theta_fine = 2 * np.pi * min_jerk(t_fine / T)[0]
    t0, t1 = np.interp([corr.theta_start, corr.theta_end], theta_fine, t_fine)

    def scale_at(theta: FloatArray) -> FloatArray:
        s = (theta - corr.theta_start) / (corr.theta_end - corr.theta_start)
        w = _smooth_bump(s, 0.25)
        out: FloatArray = spec.lower_scale + (corr.target_scale - spec.lower_scale) * w
        return out

    # D2's clock runs slower inside the segment: D1-time tau(t2).
    seg = (t1 - t0) / corr.slowdown
    T2 = T + seg - (t1 - t0)
    n2 = round(T2 * corr.rate_hz) + 1
    t2 = np.linspace(0.0, T2, n2)
    # Inside, progress follows sigma + wobble/(4 pi) sin(4 pi sigma): its speed varies
    # by +-wobble around the mean and the segment still takes ``seg``.
    sigma = np.clip((t2 - t0) / seg, 0.0, 1.0)
    warped = sigma + corr.speed_wobble / (4 * np.pi) * np.sin(4 * np.pi * sigma)
    tau = np.where(
        t2 < t0,
        t2,
        np.where(t2 < t0 + seg, t0 + warped * (t1 - t0), t2 - seg + (t1 - t0)),
    )
    theta2 = np.interp(tau, t_fine, theta_fine)
    rng = np.random.default_rng(corr.seed)
    y2 = eight_path(theta2, spec, scale_at(theta2)) + rng.normal(0.0, corr.noise_m, (n2, 3))
    imp = (t2 >= t0) & (t2 < t0 + seg)

    def tilt_at(theta: FloatArray) -> FloatArray:
        s = (theta - corr.theta_start) / (corr.theta_end - corr.theta_start)
        out: FloatArray = 1.0 + (corr.target_tilt - 1.0) * _smooth_bump(s, 0.25)
        return out

    q2 = None
    if tilt is not None:
        noise = rng.normal(0.0, np.radians(corr.noise_deg), (n2, 3))
        q2 = quat_multiply(quat_exp(noise), pen_orientation(theta2, tilt, tilt_at(theta2)))
    d2 = Trajectory.from_arrays(t2, y2, imp, orientation=q2, ref_t=tau if ref_t else None)

    n1 = round(T * spec.rate_hz) + 1
    t_1 = np.linspace(0.0, T, n1)
    theta1 = 2 * np.pi * min_jerk(t_1 / T)[0]
    q1 = None if tilt is None else pen_orientation(theta1, tilt, tilt_at(theta1))
    intended = Trajectory.from_arrays(
        t_1, eight_path(theta1, spec, scale_at(theta1)), orientation=q1
    )
    return d2, intended


def random_rest_to_rest(
    rng: np.random.Generator,
    *,
    duration_s: float,
    rate_hz: float,
    dims: int = 3,
    n_waves: int = 4,
    amplitude_m: float = 0.1,
    closed: bool = False,
) -> Trajectory:
    """A random smooth trajectory that starts and ends at rest (for property tests).

    A minimum-jerk point-to-point motion plus sine waves whose envelope
    ``sin(pi s)**3`` vanishes with its first two derivatives at both ends.
    ``closed`` makes the goal equal to the start.
    """
    n = round(duration_s * rate_hz) + 1
    t = np.linspace(0.0, duration_s, n)
    s = t / duration_s
    y0 = rng.uniform(-0.2, 0.2, dims) + np.array([0.5, 0.0, 0.3])[:dims]
    goal = y0 if closed else y0 + rng.uniform(-amplitude_m, amplitude_m, dims)
    b, _, _ = min_jerk(s)
    y = y0 + b[:, None] * (goal - y0)
    env = np.sin(np.pi * s) ** 3
    for _ in range(n_waves):
        freq = rng.integers(1, 5)
        amp = rng.uniform(-amplitude_m, amplitude_m, dims) / n_waves
        ph = rng.uniform(0, 2 * np.pi)
        y = y + env[:, None] * np.sin(2 * np.pi * freq * s + ph)[:, None] * amp
    return Trajectory(t, y)


@dataclass(frozen=True)
class PickPlaceSpec:
    """The paper's second task: pick at one place, put down at another; the height varies.

    pick_m, place_m : (x, y, z) of the grasp and of the put-down, m
    travel_height_m : height of the transfer, m
    place_error_m : the demonstration puts down this much too high, m (the correction)
    duration_s : the whole motion, s (six rest-to-rest legs); rate_hz : sampling, Hz
    """

    pick_m: tuple[float, float, float] = (0.50, -0.15, 0.15)
    place_m: tuple[float, float, float] = (0.55, 0.15, 0.15)
    travel_height_m: float = 0.26
    place_error_m: float = 0.04
    duration_s: float = 12.0
    rate_hz: float = 500.0


def _legs(points: list[tuple[float, float, float]], spec: PickPlaceSpec) -> Trajectory:
    """Minimum-jerk legs through ``points`` (rest at each), equal durations."""
    n = round(spec.duration_s * spec.rate_hz) + 1
    t = np.linspace(0.0, spec.duration_s, n)
    legs = len(points) - 1
    k = np.minimum((t / spec.duration_s * legs).astype(int), legs - 1)
    s = t / spec.duration_s * legs - k
    b, _, _ = min_jerk(s)
    p = np.asarray(points, dtype=np.float64)
    y = p[k] + b[:, None] * (p[k + 1] - p[k])
    return Trajectory(t, y)


def pick_place_paths(spec: PickPlaceSpec | None = None) -> tuple[Trajectory, Trajectory]:
    """D1 (puts down ``place_error_m`` too high) and the intended path on D1's timing."""
    spec = spec or PickPlaceSpec()
    h = spec.travel_height_m
    px, py, pz = spec.pick_m
    qx, qy, qz = spec.place_m

    def points(place_z: float) -> list[tuple[float, float, float]]:
        return [(px, py, h), (px, py, pz), (px, py, h), (qx, qy, h), (qx, qy, place_z),
                (qx, qy, h), (px, py, h)]  # fmt: skip

    return _legs(points(qz + spec.place_error_m), spec), _legs(points(qz), spec)


def pick_place_segment(spec: PickPlaceSpec | None = None) -> tuple[float, float]:
    """Where (D1's clock, s) the put-down differs: the descent to it and the rise from it."""
    spec = spec or PickPlaceSpec()
    leg = spec.duration_s / 6
    return 3 * leg, 5 * leg
