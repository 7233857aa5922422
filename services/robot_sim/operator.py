"""A simulated operator: a hand that pushes the end effector the way a person does.

Physically, the hand holds the tool, so its own stiffness acts on the tool's
*current* position at once; what lags is the *intention*: where the person
wants the pen is what they saw and decided a reaction time ago (about
150 ms). The force is

    F(t) = envelope(t) * [K (p(t - delay) - x) - D v + I(t)] + tremor(t),

clipped to a maximum norm (about 40 N), with ``I`` a slow, leaky integral of
the position error (a person pushes harder until the pen is where they want
it), a smooth onset and release (``envelope``), and a tremor of a few tenths
of a newton at 8-12 Hz, seeded for reproducibility. A rotational spring keeps
the marker upright, as a hand holding a pen does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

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
    rot_stiffness_nm_rad, rot_damping_nms_rad, max_torque_nm : keeping the pen upright
    """

    stiffness_n_m: float = 1500.0
    damping_n_s_m: float = 30.0
    integral_n_m_s: float = 8000.0
    max_force_n: float = 40.0
    delay_s: float = 0.15
    onset_s: float = 0.3
    tremor_n: float = 0.3
    seed: int = 0
    rot_stiffness_nm_rad: float = 20.0
    rot_damping_nms_rad: float = 1.0
    max_torque_nm: float = 3.0

    def __post_init__(self) -> None:
        for name in ("stiffness_n_m", "max_force_n", "onset_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"OperatorConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("damping_n_s_m", "integral_n_m_s", "delay_s", "tremor_n"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"OperatorConfig.{name} must be >= 0, got {getattr(self, name)}")


class SimulatedOperator:
    """Pushes toward ``target(t)`` between ``t_start`` and ``t_end`` (simulation time, s).

    ``target`` returns the point (3,) the person wants the tool at, in metres,
    or None where they do not care (then they let go smoothly).
    """

    def __init__(
        self,
        target: Target,
        t_start: float,
        t_end: float,
        config: OperatorConfig | None = None,
    ) -> None:
        self.target = target
        self.t_start = t_start
        self.t_end = t_end
        self.config = config or OperatorConfig()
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
        # keep the marker pointing down: rotate tool_z toward -z (tool_z x -e_z)
        tilt = np.array([-tool_z[1], tool_z[0], 0.0])
        torque = env * (c.rot_stiffness_nm_rad * tilt - c.rot_damping_nms_rad * omega)
        tnorm = np.linalg.norm(torque)
        if tnorm > c.max_torque_nm:
            torque *= c.max_torque_nm / tnorm
        return force, torque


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
