"""The simulated robot: MuJoCo physics at 1 kHz and the iiwa's three control modes.

position
    Stiff Cartesian tracking. A differential IK on the *commanded* joint
    state (damped least squares, velocity-limited to a margin of the
    datasheet speeds, clamped to the joint ranges, with a null-space pull to
    a posture) turns the TCP reference into joint targets; a computed-torque
    law ``M (ddq_c + Kp e + Kd de) + bias`` tracks them.
impedance
    Cartesian impedance ``J^T [K (x_ref - x) + D (v_ref - v); K_r e_R - D_r w]``
    plus gravity and Coriolis compensation and a null-space posture term; the
    reference keeps advancing along the trajectory at a reduced speed (the
    paper: "low speed and stiffness") so the operator can push the arm off it.
free-drive
    Gravity and Coriolis compensation and a little joint damping: the arm
    goes where the hand takes it (teaching the first demonstration).

Mode switches are bumpless: the torques of the old and new laws are blended
over ``switch_blend_s``, and position mode starts its joint targets from the
measured state, so neither the commanded torque nor the end effector jumps.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from lap_common.core.dmp import min_jerk
from lap_common.robot import kinematics
from lap_common.robot.checks import MAX_EXECUTION_S as MAX_EXECUTION_S  # re-exported
from lap_common.robot.checks import TrajectoryRejected as TrajectoryRejected  # re-exported
from lap_common.robot.checks import check_path
from lap_common.robot.iiwa14 import JOINT_RANGE, JOINT_SPEED, JOINT_TORQUE, TOOL_DOWN
from services.robot_sim.model import ModelSpec, mjcf

#: Free-drive: stiffness of the null-space posture spring, N·m/rad.
FREEDRIVE_NULL_STIFFNESS = 10.0
#: The marker draws while its tip is at most this far above the plate, m.
DRAWING_GAP_M = 1e-4
#: After approaching a trajectory's first point the robot waits this long, s.
APPROACH_DWELL_S = 0.3
#: A recording keeps at most this long (the first 15 minutes), s: bounded memory.
MAX_RECORDING_S = 900.0

Wrench = tuple[np.ndarray, np.ndarray]
WrenchSource = Callable[[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray], Wrench]


class Mode(enum.StrEnum):
    POSITION = "position"
    IMPEDANCE = "impedance"
    FREEDRIVE = "freedrive"


@dataclass(frozen=True)
class ControlConfig:
    """Controller gains and limits, SI units.

    ik_gain_1_s : position-error gain of the differential IK, 1/s
    joint_bandwidth_hz : of the computed-torque joint tracking
    velocity_margin : fraction of the datasheet joint speeds the IK may command
    range_margin_rad : the IK keeps this far inside the joint ranges
    null_gain_1_s : pull of the redundant joint toward the posture, 1/s
    stiffness_n_m : impedance-mode translational stiffness, N/m (low: 100..1000)
    rot_stiffness_nm_rad : impedance-mode rotational stiffness, N·m/rad
    damping_ratio : impedance-mode damping ratio; apparent_mass_kg : for it
    impedance_speed : the reference's speed in impedance mode, fraction of normal
    freedrive_damping_nms_rad : extra joint damping in free-drive
    switch_blend_s : torque blend on a mode switch, s
    stop_time_s : deceleration of a stop, s (the robot holds within 0.1 s)
    rate_time_constant_s : how fast the reference speed follows a change, s
    """

    ik_gain_1_s: float = 30.0
    joint_bandwidth_hz: float = 20.0
    velocity_margin: float = 0.9
    range_margin_rad: float = 0.05
    null_gain_1_s: float = 2.0
    stiffness_n_m: float = 300.0
    rot_stiffness_nm_rad: float = 40.0
    damping_ratio: float = 0.8
    apparent_mass_kg: float = 3.0
    impedance_speed: float = 0.5
    freedrive_damping_nms_rad: float = 1.0
    switch_blend_s: float = 0.05
    stop_time_s: float = 0.08
    rate_time_constant_s: float = 0.1

    def __post_init__(self) -> None:
        for name, lo, hi in (
            ("stiffness_n_m", 1.0, 5000.0),
            ("impedance_speed", 0.01, 1.0),
            ("velocity_margin", 0.1, 1.0),
            ("damping_ratio", 0.05, 3.0),
            ("stop_time_s", 0.001, 0.1),
            ("rot_stiffness_nm_rad", 0.0, 300.0),
        ):
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise ValueError(f"ControlConfig.{name} must be in [{lo}, {hi}], got {value}")


@dataclass
class Reference:
    """A TCP path being executed: position as a function of path time ``s``."""

    t: np.ndarray  # (n,) s
    y: np.ndarray  # (n, 3) m
    execution_id: str
    speed_scale: float = 1.0
    #: path time before which the robot is still approaching the first point
    approach_s: float = 0.0
    s: float = 0.0
    rate: float = 1.0
    stopping: bool = False
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])

    @property
    def done(self) -> bool:
        return self.s >= self.duration_s

    @property
    def progress(self) -> float:
        span = self.duration_s - self.approach_s
        return float(np.clip((self.s - self.approach_s) / span, 0.0, 1.0)) if span > 0 else 1.0

    def point(self) -> tuple[np.ndarray, np.ndarray]:
        """Reference position (3,) m and velocity (3,) m/s now."""
        s = min(self.s, self.duration_s)
        i = int(np.clip(np.searchsorted(self.t, s, side="right") - 1, 0, self.t.size - 2))
        w = (s - self.t[i]) / (self.t[i + 1] - self.t[i])
        pos = self.y[i] * (1 - w) + self.y[i + 1] * w
        if self.done:
            return pos, np.zeros(3)
        slope = (self.y[i + 1] - self.y[i]) / (self.t[i + 1] - self.t[i])
        return pos, slope * self.rate


@dataclass(frozen=True)
class Recording:
    """TCP samples: t (n,) s from the first sample, y (n, 3) m, impedance (n,) bool."""

    t: np.ndarray
    y: np.ndarray
    impedance: np.ndarray


@dataclass(frozen=True)
class Finished:
    """An execution that ended: ``status`` completed or stopped, and what the robot did."""

    execution_id: str
    status: str
    executed: Recording


def _to_recording(samples: list[tuple[float, np.ndarray, bool]]) -> Recording:
    if not samples:
        return Recording(np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=bool))
    t = np.array([s[0] for s in samples])
    return Recording(
        t - t[0], np.array([s[1] for s in samples]), np.array([s[2] for s in samples], dtype=bool)
    )


class Simulator:
    """MuJoCo iiwa 14 with marker and plate, stepped at the model's timestep (1 kHz)."""

    def __init__(
        self,
        spec: ModelSpec | None = None,
        control: ControlConfig | None = None,
        start_tcp: np.ndarray | None = None,
    ) -> None:
        self.spec = spec or ModelSpec()
        self.control = control or ControlConfig()
        self.model = mujoco.MjModel.from_xml_string(mjcf(self.spec))
        self.data = mujoco.MjData(self.model)
        self.kin = mujoco.MjData(self.model)  # kinematics of the commanded joints
        #: (t, y) check_trajectory returned last: execute() need not check them again
        self._checked: tuple[np.ndarray, np.ndarray] | None = None
        self.dt = float(self.model.opt.timestep)
        site = mujoco.mjtObj.mjOBJ_SITE
        self.tcp_site = mujoco.mj_name2id(self.model, site, "tcp")
        self.pen_site = mujoco.mj_name2id(self.model, site, "pen_tip")
        self.tool_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "tool")
        self.pen_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "pen_tip")
        self.plate_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "plate")
        self.nq = 7
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))
        self._mass = np.zeros((self.model.nv, self.model.nv))
        self._qfrc = np.zeros(self.model.nv)
        self._contact = np.zeros(6)
        self.posture = np.array([0.0, 0.6, 0.0, -1.3, 0.0, 1.25, 0.0])
        self.mode = Mode.POSITION
        self.reference: Reference | None = None
        self.hold = np.zeros(3)
        self.q_cmd = np.zeros(7)
        self.dq_cmd = np.zeros(7)
        self._ddq_cmd = np.zeros(7)
        self._blend_from: Mode | None = None
        self._hold_force = np.zeros(3)
        self._q_integral = np.zeros(7)
        self._blend_left = 0.0
        self.wrench_sources: list[WrenchSource] = []
        self.last_tau = np.zeros(7)
        self.last_wrench: Wrench = (np.zeros(3), np.zeros(3))
        #: record every this many steps (2: 500 Hz)
        self.record_every = 2
        self._max_recording = int(MAX_RECORDING_S / (self.dt * self.record_every))
        self._steps = 0
        self._recording: list[tuple[float, np.ndarray, bool]] | None = None
        self._executed: list[tuple[float, np.ndarray, bool]] = []
        self.finished: list[Finished] = []
        self.reset(start_tcp)

    # ------------------------------------------------------------ set-up

    def reset(self, start_tcp: np.ndarray | None = None) -> None:
        """Put the arm at rest with the TCP at ``start_tcp`` (default: above the plate centre)."""
        if start_tcp is None:
            px, py = self.spec.plate.centre_m
            start_tcp = np.array([px, py, self.spec.plate.surface_m + 0.03])
        q = self.inverse_kinematics(np.asarray(start_tcp, dtype=float), self.posture)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:7] = q
        mujoco.mj_forward(self.model, self.data)
        self.q_cmd = q.copy()
        self.dq_cmd[:] = 0.0
        self._ddq_cmd[:] = 0.0
        self._q_integral = np.zeros(7)
        self.mode = Mode.POSITION
        self.reference = None
        self.hold = self.tcp_position()
        self._blend_from = None

    def inverse_kinematics(
        self, target: np.ndarray, seed: np.ndarray, iterations: int = 300
    ) -> np.ndarray:
        """Joint angles (7,) putting the TCP at ``target`` with the tool down (damped LS,
        null-space pull to the posture): :func:`lap_common.robot.kinematics.inverse_kinematics`."""
        return kinematics.inverse_kinematics(
            target,
            seed,
            iterations,
            posture=self.posture,
            holder_length_m=self.spec.pen.holder_length_m,
        )

    def _kinematics(
        self, q: np.ndarray, data: mujoco.MjData | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """TCP position, orientation and 6x7 Jacobian of joint angles ``q`` (kinematic model)."""
        kin = self.kin if data is None else data
        kin.qpos[:7] = q
        kin.qpos[7] = 0.0
        mujoco.mj_kinematics(self.model, kin)
        mujoco.mj_comPos(self.model, kin)
        jac = np.zeros((6, self.model.nv))
        mujoco.mj_jacSite(self.model, kin, jac[:3], jac[3:], self.tcp_site)
        J = jac[:, :7].copy()
        return (
            kin.site_xpos[self.tcp_site].copy(),
            kin.site_xmat[self.tcp_site].reshape(3, 3).copy(),
            J,
        )

    # ----------------------------------------------------------- queries

    @property
    def time(self) -> float:
        return float(self.data.time)

    def tcp_position(self) -> np.ndarray:
        return np.asarray(self.data.site_xpos[self.tcp_site]).copy()

    def tcp_rotation(self) -> np.ndarray:
        return np.asarray(self.data.site_xmat[self.tcp_site]).reshape(3, 3).copy()

    def pen_tip(self) -> np.ndarray:
        return np.asarray(self.data.site_xpos[self.pen_site]).copy()

    def jacobian(self) -> np.ndarray:
        """6x7 Jacobian of the TCP (linear rows first) at the current state."""
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.tcp_site)
        J = np.empty((6, 7))
        J[:3] = self._jacp[:, :7]
        J[3:] = self._jacr[:, :7]
        return J

    def tcp_twist(self) -> np.ndarray:
        """Linear (m/s) and angular (rad/s) velocity of the TCP, (6,)."""
        out: np.ndarray = self.jacobian() @ self.data.qvel[:7]
        return out

    def pen_gap(self) -> float:
        """Height of the marker tip above the plate surface, m (negative: pressed in)."""
        return float(self.data.site_xpos[self.pen_site][2] - self.spec.plate.surface_m)

    def pen_drawing(self) -> bool:
        """True while the marker draws: pressed on the plate, or within 0.1 mm of it.

        A felt tip is compliant by about that much; MuJoCo's soft contact lets a
        sliding spring-loaded tip lift by micrometres for a millisecond now and then.
        """
        return self.pen_gap() <= DRAWING_GAP_M or self.pen_force() > 0.0

    def pen_force(self) -> float:
        """Normal contact force between the marker and the plate, N (0 without contact)."""
        total = 0.0
        for i in range(self.data.ncon):
            con = self.data.contact[i]
            if {int(con.geom1), int(con.geom2)} == {self.pen_geom, self.plate_geom}:
                mujoco.mj_contactForce(self.model, self.data, i, self._contact)
                total += abs(float(self._contact[0]))
        return total

    # ---------------------------------------------------------- commands

    def set_mode(self, mode: Mode) -> Mode:
        """Switch mode bumplessly; returns the previous mode."""
        previous = self.mode
        if mode == previous:
            return previous
        if mode == Mode.POSITION:
            # start the joint targets where the arm is, and hold there when idle:
            # no pull back to where the arm was before it was pushed
            self.q_cmd = self.data.qpos[:7].copy()
            self.dq_cmd = self.data.qvel[:7].copy()
            self._ddq_cmd[:] = 0.0
            self._q_integral[:] = 0.0
            if self.reference is None:
                self.hold = self._kinematics(self.q_cmd)[0]
        if mode == Mode.IMPEDANCE:
            # keep pressing as hard as the arm pressed a moment ago (the marker's
            # force), so the compliant arm does not rise off the plate
            self._hold_force = np.zeros(3)
            if self._steps > 0:  # last_tau is the torque of the previous step
                J = self.jacobian()
                rhs = J @ (self.last_tau - self.data.qfrc_bias[:7])
                self._hold_force = np.linalg.solve(J @ J.T + 1e-6 * _I6, rhs)[:3]
        self._blend_from = previous
        self._blend_left = self.control.switch_blend_s
        self.mode = mode
        return previous

    def execute(
        self, t: np.ndarray, y: np.ndarray, execution_id: str, speed_scale: float = 1.0
    ) -> Reference:
        """Start following the TCP path ``y`` (n, 3) at times ``t`` (n,) / ``speed_scale``.

        If the path starts away from the TCP the robot first approaches its
        first point (minimum jerk, at most 0.1 m/s). Raises
        :class:`TrajectoryRejected` naming the problem. ``t, y`` just returned by
        :meth:`check_trajectory` (e.g. in a request handler's thread) are not checked
        again: the IK along the path takes up to seconds and this runs between two
        control steps.
        """
        checked = self._checked
        if not (checked is not None and checked[0] is t and checked[1] is y and speed_scale == 1):
            t, y = self.check_trajectory(t, y, speed_scale)
        here = self.tcp_position()
        gap = float(np.linalg.norm(y[0] - here))
        approach = max(0.5, gap / 0.05) if gap > 1e-4 else 0.0
        if approach > 0:
            # approach, then dwell a moment so that the marker settles on the plate
            ta = np.linspace(0.0, approach, max(int(approach * 100), 2))
            b, _, _ = min_jerk(ta / approach)
            ya = here + b[:, None] * (y[0] - here)
            approach += APPROACH_DWELL_S
            t = np.concatenate([ta, [approach], t[1:] + approach])
            y = np.vstack([ya, y[:1], y[1:]])
        if self.reference is not None:  # a new trajectory replaces the running one
            self.finished.append(
                Finished(self.reference.execution_id, "stopped", _to_recording(self._executed))
            )
        self._executed = []
        ref = Reference(t, y, execution_id, speed_scale, approach)
        ref.rate = self._target_rate(ref)
        self.reference = ref
        return ref

    def check_trajectory(
        self,
        t: np.ndarray,
        y: np.ndarray,
        speed_scale: float = 1.0,
        q_start: np.ndarray | None = None,
        *,
        approach: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Validate a TCP path; returns (t from 0, y). Raises :class:`TrajectoryRejected`.

        The robot layer's :func:`lap_common.robot.checks.check_path` with this robot's
        tool, posture and velocity margin: the workspace, the duration (at most
        :data:`MAX_EXECUTION_S`), the approach from the tool to the first point (with
        ``approach``; not for a path the tool is not sent along, e.g. an operator
        script's), and the joint path at every sample within the ranges and speeds.
        Pure numpy: safe from any thread; ``q_start`` seeds the IK (default: the arm's
        joints).
        """
        seed = self.data.qpos[:7].copy() if q_start is None else np.asarray(q_start, float)
        checked = check_path(
            t,
            y,
            speed_scale,
            seed,
            approach=approach,
            holder_length_m=self.spec.pen.holder_length_m,
            posture=self.posture,
            velocity_margin=self.control.velocity_margin,
        )
        self._checked = (checked.t, checked.y)
        return checked.t, checked.y

    def start_recording(self) -> None:
        """Record the TCP (at 1 kHz / ``record_every``) until :meth:`stop_recording`, at
        most :data:`MAX_RECORDING_S` (the rest is not kept: bounded memory)."""
        self._recording = []

    def stop_recording(self) -> Recording:
        """The samples since :meth:`start_recording` (empty if it was not called)."""
        samples, self._recording = self._recording or [], None
        return _to_recording(samples)

    @property
    def recording(self) -> bool:
        return self._recording is not None

    def stop(self) -> bool:
        """Decelerate the reference to a hold within ``stop_time_s``; False if idle."""
        ref = self.reference
        if ref is None or ref.done:
            return False
        ref.stopping = True
        return True

    # --------------------------------------------------------------- step

    def _target_rate(self, ref: Reference) -> float:
        if ref.stopping:
            return 0.0
        rate = 1.0 if ref.s < ref.approach_s else ref.speed_scale
        if self.mode == Mode.IMPEDANCE:
            rate *= self.control.impedance_speed
        return rate

    def _advance_reference(self) -> None:
        ref = self.reference
        if ref is None:
            return
        target = self._target_rate(ref)
        if ref.stopping:
            ref.rate = max(0.0, ref.rate - self.dt / self.control.stop_time_s * 1.0)
        else:
            alpha = self.dt / self.control.rate_time_constant_s
            ref.rate += (target - ref.rate) * min(alpha, 1.0)
        ref.s = min(ref.s + ref.rate * self.dt, ref.duration_s)

    def reference_point(self) -> tuple[np.ndarray, np.ndarray]:
        if self.reference is None:
            return self.hold, np.zeros(3)
        x, v = self.reference.point()
        if self.reference.stopping and self.reference.rate <= 0.0:
            v = np.zeros(3)
        return x, v

    def step(self, n: int = 1) -> None:
        """Advance the simulation by ``n`` control-and-physics steps."""
        for _ in range(n):
            self._step()

    def _step(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_step1(m, d)
        self._advance_reference()
        x_ref, v_ref = self.reference_point()
        q, dq = d.qpos[:7], d.qvel[:7]
        J = self.jacobian()
        mujoco.mj_fullM(m, d, self._mass)
        bias = d.qfrc_bias[:7]
        if Mode.POSITION in (self.mode, self._blend_from):
            self._update_joint_targets(x_ref, v_ref)
        tau = self._torque(self.mode, x_ref, v_ref, q, dq, J, bias)
        if self._blend_from is not None:
            w = 1.0 - self._blend_left / self.control.switch_blend_s
            old = self._torque(self._blend_from, x_ref, v_ref, q, dq, J, bias)
            tau = w * tau + (1.0 - w) * old
            self._blend_left -= self.dt
            if self._blend_left <= 0.0:
                self._blend_from = None
        np.clip(tau, -JOINT_TORQUE, JOINT_TORQUE, out=tau)
        d.ctrl[:7] = tau
        self.last_tau = tau
        # the hand (or haptic device): a wrench applied at the TCP
        d.qfrc_applied[:] = 0.0
        force, torque = np.zeros(3), np.zeros(3)
        if self.wrench_sources:
            x = d.site_xpos[self.tcp_site].copy()
            twist = J @ dq
            tool_z = d.site_xmat[self.tcp_site].reshape(3, 3)[:, 2].copy()
            for source in self.wrench_sources:
                f, t = source(self.time, x, twist[:3], tool_z, twist[3:])
                force, torque = force + f, torque + t
            if force.any() or torque.any():
                self._qfrc[:] = 0.0
                mujoco.mj_applyFT(m, d, force, torque, x, self.tool_body, self._qfrc)
                d.qfrc_applied[:] = self._qfrc
        self.last_wrench = (force, torque)
        mujoco.mj_step2(m, d)
        self._steps += 1
        if self._steps % self.record_every == 0:
            self._record()

    def _record(self) -> None:
        sample = (self.time, self.tcp_position(), self.mode == Mode.IMPEDANCE)
        if self._recording is not None and len(self._recording) < self._max_recording:
            self._recording.append(sample)
        ref = self.reference
        if ref is None:
            return
        if ref.s >= ref.approach_s:
            self._executed.append(sample)
        halted = ref.stopping and ref.rate <= 0.0
        if ref.done or halted:
            status = "completed" if ref.done and not ref.stopping else "stopped"
            self.finished.append(Finished(ref.execution_id, status, _to_recording(self._executed)))
            self._executed = []
            self.hold = ref.point()[0]
            self.reference = None

    def _torque(
        self,
        mode: Mode,
        x_ref: np.ndarray,
        v_ref: np.ndarray,
        q: np.ndarray,
        dq: np.ndarray,
        J: np.ndarray,
        bias: np.ndarray,
    ) -> np.ndarray:
        c = self.control
        if mode == Mode.POSITION:
            # PID with a triple pole at the bandwidth: the integral removes the
            # static deflection under a steady push (position mode is stiff)
            w = 2 * np.pi * c.joint_bandwidth_hz
            err = self.q_cmd - q
            if self.mode == Mode.POSITION:
                self._q_integral += err * self.dt
                np.clip(self._q_integral, -0.01, 0.01, out=self._q_integral)
            acc = (
                self._ddq_cmd
                + 3 * w * w * err
                + w**3 * self._q_integral
                + 3 * w * (self.dq_cmd - dq)
            )
            out: np.ndarray = self._mass[:7, :7] @ acc + bias
            return out
        if mode == Mode.IMPEDANCE:
            x = self.data.site_xpos[self.tcp_site]
            R = self.data.site_xmat[self.tcp_site].reshape(3, 3)
            twist = J @ dq
            k = c.stiffness_n_m
            d_lin = 2 * c.damping_ratio * math.sqrt(k * c.apparent_mass_kg)
            kr = c.rot_stiffness_nm_rad
            d_rot = 2 * c.damping_ratio * math.sqrt(kr * 0.05)
            force = k * (x_ref - x) + d_lin * (v_ref - twist[:3]) + self._hold_force
            moment = kr * _orientation_error(R, TOOL_DOWN) - d_rot * twist[3:]
            null = _nullspace(J) @ (20.0 * (self.posture - q) - 2.0 * dq)
            out = J.T @ np.concatenate([force, moment]) + null + bias
            return out
        # free-drive: float, with a little damping like the real robot's hand guiding, and
        # a weak posture spring in the null space (it does not move the TCP) so that the
        # elbow does not drift while the hand guides the tool
        null = _nullspace(J) @ (FREEDRIVE_NULL_STIFFNESS * (self.posture - q))
        out = bias - c.freedrive_damping_nms_rad * dq + null
        return out

    def _update_joint_targets(self, x_ref: np.ndarray, v_ref: np.ndarray) -> None:
        """One step of differential IK on the commanded joints."""
        c = self.control
        x, R, J = self._kinematics(self.q_cmd)
        v = np.empty(6)
        v[:3] = v_ref + c.ik_gain_1_s * (x_ref - x)
        v[3:] = c.ik_gain_1_s * _orientation_error(R, TOOL_DOWN)
        pinv = J.T @ np.linalg.inv(J @ J.T + 1e-4 * _I6)  # damped: bounded near singularities
        null = c.null_gain_1_s * (self.posture - self.q_cmd)
        dq = pinv @ v + null - pinv @ (J @ null)
        limit = JOINT_SPEED * c.velocity_margin
        scale = float(np.max(np.abs(dq) / limit))
        if scale > 1.0:
            dq /= scale  # keep the direction, respect every joint's speed
        q_next = self.q_cmd + dq * self.dt
        hi = JOINT_RANGE - c.range_margin_rad
        blocked = np.abs(q_next) > hi
        if blocked.any():
            dq[blocked] = 0.0
            q_next = np.minimum(np.maximum(q_next, -hi), hi)
        ddq = (dq - self.dq_cmd) / self.dt
        self._ddq_cmd += 0.2 * (ddq - self._ddq_cmd)  # light filter of the feedforward
        self.q_cmd = q_next
        self.dq_cmd = dq


_I6 = np.eye(6)
_I7 = np.eye(7)


def _nullspace(J: np.ndarray) -> np.ndarray:
    """Projector onto the joint motions that do not move the TCP (damped near singularities)."""
    pinv = J.T @ np.linalg.inv(J @ J.T + 1e-4 * _I6)
    out: np.ndarray = _I7 - pinv @ J
    return out


def _orientation_error(R: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """Rotation vector (axis times angle, world frame) taking ``R`` to ``R_ref``."""
    E = R_ref @ R.T
    vee = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    cos = max(-1.0, min(1.0, 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)))
    sin = math.sqrt(vee[0] * vee[0] + vee[1] * vee[1] + vee[2] * vee[2])
    angle = math.atan2(sin, cos)
    if sin < 1e-9:
        if cos > 0:
            return vee  # no rotation
        # half a turn: the axis is the eigenvector of E with eigenvalue 1
        w, v = np.linalg.eigh(0.5 * (E + E.T))
        out: np.ndarray = v[:, int(np.argmax(w))] * math.pi
        return out
    return vee * (angle / sin)
