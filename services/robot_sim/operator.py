"""A simulated operator: a hand that pushes the end effector the way a person does.

Physically, the hand holds the tool, so its own stiffness acts on the tool's
*current* position at once; what lags is the *intention*: where the person
wants the pen is what they saw and decided a reaction time ago (about
150 ms). The force is

    F(t) = envelope(t) * [K (p(t - delay) - x) - D v + I(t)] + tremor(t),

clipped to a maximum norm (about 40 N), with ``I`` a slow, leaky integral of
the position error (a person pushes harder until the pen is where they want
it), a smooth onset and release (``envelope``), and a tremor of a few tenths
of a newton at 8-12 Hz, seeded for reproducibility.

The torque works the same way on the orientation: with an orientation target (a
full-pose path) the hand turns the tool toward the orientation it wants (delayed
like the position), ``envelope * [K_r e_R + I_r - D_r omega]`` with ``e_R`` the
rotation from the tool to it (axis times angle) and a leaky integral ``I_r``,
clipped to ``max_torque_nm``; without one a rotational spring keeps the marker
upright, as a hand holding a pen does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.robot_sim import kernels

Target = Callable[[float], np.ndarray | None]


@dataclass(frozen=True)
class OperatorConfig:
    """How the simulated person pushes. SI units.

    stiffness_n_m : hand-arm stiffness toward the intended point, N/m (300..3000)
    damping_n_s_m : hand damping, N·s/m
    integral_n_m_s : growth of the extra push per metre of error per second
    max_force_n : the most a person pushes with, N (about 40)
    delay_s : reaction time of the intention, s (about 0.15)
    onset_s : time to engage fully, and to let go, s
    tremor_n : amplitude of the tremor, N; seed : of the tremor's phases
    rot_stiffness_nm_rad, rot_damping_nms_rad : turning the tool toward the orientation
        wanted (or keeping the pen upright), N·m/rad, N·m·s/rad
    rot_integral_nm_rad_s : growth of the extra twist per radian of error per second
    max_torque_nm : the most a person twists with, N·m (a hand on a tool: a few)
    """

    stiffness_n_m: float = 1500.0
    damping_n_s_m: float = 30.0
    integral_n_m_s: float = 8000.0
    max_force_n: float = 40.0
    delay_s: float = 0.15
    onset_s: float = 0.3
    tremor_n: float = 0.3
    seed: int = 0
    # 40 / 4 / 20: on the tilted eight taught by hand the tilt's plateau wobbled by 3.0° RMS
    # (±5°: under-damped) at 20 / 1 / 40, and holds within 0.9° RMS at these
    rot_stiffness_nm_rad: float = 40.0
    rot_damping_nms_rad: float = 4.0
    rot_integral_nm_rad_s: float = 20.0
    max_torque_nm: float = 8.0

    def __post_init__(self) -> None:
        for name in ("rot_stiffness_nm_rad", "rot_damping_nms_rad", "rot_integral_nm_rad_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"OperatorConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("stiffness_n_m", "max_force_n", "onset_s", "max_torque_nm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"OperatorConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("damping_n_s_m", "integral_n_m_s", "delay_s", "tremor_n"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"OperatorConfig.{name} must be >= 0, got {getattr(self, name)}")


class SimulatedOperator:
    """Pushes toward ``target(t)`` between ``t_start`` and ``t_end`` (simulation time, s).

    ``target`` returns the point (3,) the person wants the tool at, in metres,
    or None where they do not care (then they let go smoothly). ``orientation_target``
    (with ``tool_frame``, a live view (3, 3) of the tool's axes as columns: e.g.
    ``sim.controller.tcp.R``) returns the orientation (3, 3) they want it in, or None;
    without it the hand keeps the pen upright.
    """

    def __init__(
        self,
        target: Target,
        t_start: float,
        t_end: float,
        config: OperatorConfig | None = None,
        orientation_target: Target | None = None,
        tool_frame: np.ndarray | None = None,
    ) -> None:
        if orientation_target is not None and tool_frame is None:
            raise ValueError("an orientation target needs the tool's frame")
        self.target = target
        self.orientation_target = orientation_target
        self.tool_frame = tool_frame
        self.t_start = t_start
        self.t_end = t_end
        self.config = config or OperatorConfig()
        self._rot_integral = np.zeros(3)
        self._e3 = np.zeros(3)
        self._last_goal_R: np.ndarray | None = None
        rng = np.random.default_rng(self.config.seed)
        self._tremor_f = rng.uniform(8.0, 12.0, (3, 3))
        self._tremor_phase = rng.uniform(0.0, 2 * np.pi, (3, 3))
        self._integral = np.zeros(3)
        self._last_t: float | None = None
        self._last_goal: np.ndarray | None = None

    def envelope(self, t: float) -> float:
        """0 before the start, rising to 1 over ``onset_s``, falling to 0 at the end."""
        c = self.config
        return min(_ramp((t - self.t_start) / c.onset_s), _ramp((self.t_end - t) / c.onset_s))

    def tremor(self, t: float) -> np.ndarray:
        c = self.config
        waves = np.sin(2 * np.pi * self._tremor_f * t + self._tremor_phase).sum(axis=1)
        out: np.ndarray = c.tremor_n / 3.0 * waves
        return out

    def wrench(
        self, t: float, x: np.ndarray, v: np.ndarray, tool_z: np.ndarray, omega: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Force (3,) N and torque (3,) N·m on the tool at time ``t``.

        x, v : tool position, m, and velocity, m/s; tool_z : the tool axis
        (unit, world frame); omega : tool angular velocity, rad/s.
        """
        c = self.config
        dt = 0.0 if self._last_t is None else max(t - self._last_t, 0.0)
        self._last_t = t
        env = self.envelope(t)
        if env <= 0.0:
            self._integral[:] = 0.0
            self._rot_integral[:] = 0.0
            return np.zeros(3), np.zeros(3)
        goal = self.target(t - c.delay_s)
        if goal is None:
            goal = self._last_goal
        if goal is None:
            return np.zeros(3), np.zeros(3)
        self._last_goal = goal
        error = goal - x
        self._integral += c.integral_n_m_s * error * dt
        self._integral *= np.exp(-dt / 2.0)  # leaky: the person does not wind up forever
        limit = 0.5 * c.max_force_n
        norm = np.linalg.norm(self._integral)
        if norm > limit:
            self._integral *= limit / norm
        force = env * (c.stiffness_n_m * error - c.damping_n_s_m * v + self._integral)
        force = force + env * self.tremor(t)
        norm = np.linalg.norm(force)
        if norm > c.max_force_n:
            force *= c.max_force_n / norm
        torque = env * (c.rot_stiffness_nm_rad * self._turn(t, tool_z, dt)
                        - c.rot_damping_nms_rad * omega)  # fmt: skip
        tnorm = np.linalg.norm(torque)
        if tnorm > c.max_torque_nm:
            torque *= c.max_torque_nm / tnorm
        return force, torque

    def _turn(self, t: float, tool_z: np.ndarray, dt: float) -> np.ndarray:
        """The rotation (3,) rad the hand turns the tool by, plus its integral's share
        (over the stiffness): toward the orientation wanted, or (none) upright."""
        c = self.config
        goal = None if self.orientation_target is None else self.orientation_target(t - c.delay_s)
        if goal is None:
            goal = self._last_goal_R
        if goal is None or self.tool_frame is None:
            # keep the marker pointing down: rotate tool_z toward -z (tool_z x -e_z)
            return np.array([-tool_z[1], tool_z[0], 0.0])
        self._last_goal_R = goal
        e = self._e3
        kernels.rotation_error(goal, self.tool_frame.reshape(9), e)
        ri = self._rot_integral
        ri += c.rot_integral_nm_rad_s * e * dt
        ri *= np.exp(-dt / 2.0)  # leaky, like the push
        limit = 0.5 * c.max_torque_nm
        norm = float(np.linalg.norm(ri))
        if norm > limit:
            ri *= limit / norm
        if c.rot_stiffness_nm_rad > 0:
            out: np.ndarray = e + ri / c.rot_stiffness_nm_rad
            return out
        return e.copy()


def _ramp(s: float) -> float:
    """Minimum-jerk ramp of a scalar: 0 below 0, 1 above 1."""
    if s <= 0.0:
        return 0.0
    if s >= 1.0:
        return 1.0
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def path_target(t: np.ndarray, y: np.ndarray, t0: float = 0.0) -> Target:
    """The intention of following a sampled path ``y`` (n, 3) at times ``t0 + t`` (n,).

    Before the path the person wants its first point, after it its last.
    """

    def target(time: float) -> np.ndarray | None:
        s = time - t0
        return np.array([np.interp(s, t, y[:, j]) for j in range(y.shape[1])])

    return target


def orientation_target(t: np.ndarray, orientation: np.ndarray, t0: float = 0.0) -> Target:
    """The intention of holding the tool in the orientations ``orientation`` (n, 4) (unit
    quaternions, scalar last: x, y, z, w) at times ``t0 + t`` (n,): the rotation matrix
    (3, 3) wanted, slerped between samples (before the path its first, after it its last).
    """
    from services.robot_sim.motion import Reference

    ref = Reference(np.asarray(t, float), np.zeros((len(t), 3)), "hand", orientation=orientation)
    ref.rate = 0.0
    pos, vel, w = np.empty(3), np.empty(3), np.empty(3)

    def target(time: float) -> np.ndarray | None:
        ref.s = min(max(time - t0, 0.0), ref.duration_s)
        R, _ = ref.pose_into(pos, vel, np.empty((3, 3)), w)
        return R.copy()

    return target
