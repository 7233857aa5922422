"""The iiwa's three control laws at 1 kHz, and the bumpless blend between them.

position
    Stiff Cartesian tracking in two stages. A differential IK integrates the
    *commanded* joints ``q_cmd`` (not the measured ones: the joint loop's small
    tracking error must not feed back into the Cartesian command) toward the TCP
    reference, the full pose: position and orientation (6 of the iiwa's 7 degrees of
    freedom; the seventh, the elbow's swivel, is pulled toward a posture in the null
    space of the Jacobian); a computed-torque law ``M (ddq_c + Kp e + Ki ∫e + Kd de) + bias``
    makes the arm follow ``q_cmd``. Multiplying by the mass matrix M decouples the
    joints, so one bandwidth holds for the whole arm whatever its posture.
impedance
    Cartesian impedance ``J^T [K (x_ref - x) + D (v_ref - v); K_r e_R + D_r (w_ref - w)]``
    plus gravity and Coriolis compensation and a null-space posture term: the
    TCP behaves like a mass on a spring toward the reference, so the operator
    can push it off (the paper's "low speed and stiffness"); ``e_R`` is the rotation
    (axis times angle) from the tool's orientation to the reference's, so a torque
    ``tau`` turns the tool by about ``tau / K_r`` rad.
free-drive
    Gravity and Coriolis compensation and a little joint damping: the arm floats
    where the hand takes it. A weak spring holds the elbow (the redundant joint)
    where it was when free-drive began, projected with the *dynamically
    consistent* null space so that it never accelerates the TCP. Like the real
    iiwa's hand guiding, which moves only while the enabling switch is pressed, the
    arm floats only while a hand pushes it: :data:`FREEDRIVE_RELEASE_S` after the last
    push it holds its joints where they are (a joint-space hold), so nobody pushing
    means the tool stays where it is — also when the pressed marker's spring would
    otherwise lift it off the plate.

Everything per step works on buffers allocated once (the loop runs 1000 times per
simulated second in Python: each avoided temporary array is worth ~0.5 µs), uses
MuJoCo's C routines for the Jacobian (``mj_jacSite``), the mass matrix products
(``mj_mulM``, ``mj_solveM``, on the factor ``mj_step1`` already computed) and a
Cholesky factor for the 6x6 damped solve instead of an inverse.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from lap_common.robot.iiwa14 import (
    HOME_POSTURE,
    JOINT_RANGE,
    JOINT_SPEED,
    JOINT_TORQUE,
)
from services.robot_sim import kernels

#: Free-drive: stiffness of the null-space spring holding the elbow, N·m/rad.
FREEDRIVE_NULL_STIFFNESS = 10.0
#: Free-drive holds the arm this long after the hand's last push, s (a hand is never
#: quite still; a quarter second tolerates a force passing through zero).
FREEDRIVE_RELEASE_S = 0.2
#: Damping λ² of the least squares J^T (J J^T + λ² I)^-1: keeps joint speeds bounded
#: near singularities at the price of a little tracking there.
IK_DAMPING = 1e-4
#: Regularisation of the operational-space inertia (J M^-1 J^T) before it is inverted.
OSI_DAMPING = 1e-6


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
    rot_stiffness_nm_rad : impedance-mode rotational stiffness, N·m/rad, about the
        reference orientation (low: a hand turns the tool by torque / stiffness)
    damping_ratio : impedance-mode damping ratio; apparent_mass_kg,
        apparent_inertia_kgm2 : the mass and rotational inertia it is computed for
        (damping ``2 ζ sqrt(K m)``, N·s/m, and ``2 ζ sqrt(K_r I)``, N·m·s/rad)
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
    rot_stiffness_nm_rad: float = 20.0
    damping_ratio: float = 0.8
    apparent_mass_kg: float = 3.0
    apparent_inertia_kgm2: float = 0.05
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
            ("apparent_inertia_kgm2", 1e-4, 10.0),
        ):
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise ValueError(f"ControlConfig.{name} must be in [{lo}, {hi}], got {value}")


class SiteJacobian:
    """The TCP site of one MjData: live views of its position and orientation, and its
    6x7 Jacobian (linear rows first) into a buffer, for the arm's seven joints."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, site: int) -> None:
        self.model, self.data, self.site = model, data, site
        self._jac = np.zeros((6, model.nv))
        self._jacp, self._jacr = self._jac[:3], self._jac[3:]
        #: (3,) m, live view (valid after the data's kinematics)
        self.x: np.ndarray = data.site_xpos[site]
        #: (9,) row-major and (3, 3), live views
        self.xmat: np.ndarray = data.site_xmat[site]
        self.R: np.ndarray = self.xmat.reshape(3, 3)
        #: (6, 7), filled by :meth:`update`
        self.J = np.zeros((6, 7))
        self._jac7 = self._jac[:, :7]
        #: the tool axis (3,), live view
        self.z_axis: np.ndarray = self.R[:, 2]

    def update(self) -> np.ndarray:
        """The Jacobian at the data's current kinematics (``mj_kinematics`` + ``mj_comPos``)."""
        self.update_full()
        np.copyto(self.J, self._jac7)
        return self.J

    def update_full(self) -> np.ndarray:
        """:meth:`update`'s Jacobian over every dof (6, nv), the buffer itself (no copy)."""
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site)
        return self._jac


class DampedSolver:
    """``(J J^T + λ² I)^-1`` applied through a Cholesky factor (6x6, refactored per J)."""

    def __init__(self, damping: float) -> None:
        self._damping = damping * np.eye(6)
        self._A = np.zeros((6, 6))
        self._out = np.zeros(6)

    def factor(self, J: np.ndarray) -> None:
        np.dot(J, J.T, out=self._A)
        self._A += self._damping
        mujoco.mju_cholFactor(self._A, 0.0)

    def solve(self, v: np.ndarray) -> np.ndarray:
        """(6,) solution for the last factored J; the buffer is reused by the next call."""
        mujoco.mju_cholSolve(self._out, self._A, v)
        return self._out


class Controller:
    """The three laws over one :class:`mujoco.MjData`; the torque of the active mode
    (blended with the previous one for ``switch_blend_s`` after a switch).

    ``kin`` is a second MjData of the same model: the kinematics of the commanded joints.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        kin: mujoco.MjData,
        tcp_site: int,
        control: ControlConfig,
    ) -> None:
        kernels.warm_up()  # compiled now, not in the first control step
        self.model, self.data, self.kin = model, data, kin
        self.control = control
        self.dt = float(model.opt.timestep)
        posture = HOME_POSTURE.copy()
        self.mode = Mode.POSITION
        self.blend_from: Mode | None = None
        self.blend_left = 0.0
        self.tcp = SiteJacobian(model, data, tcp_site)
        self.tcp_cmd = SiteJacobian(model, kin, tcp_site)
        self._dls = DampedSolver(IK_DAMPING)
        # Position mode's joint state, one row each, so that every linear combination
        # the laws need (errors, the PID's acceleration, the next command) is one small
        # matrix product (coefficients @ rows) instead of a chain of vector operations.
        self._S = np.zeros((_ROWS, 7))
        #: the coefficients (5, 8) of the linear combinations of S's rows (set_config)
        self._C = np.zeros((5, _ROWS))
        self._e3 = np.zeros(3)
        S = self._S
        #: commanded joints (7,) rad, speeds rad/s, accelerations rad/s²; error integral
        self.q_cmd: np.ndarray = S[_Q]
        self.dq_cmd: np.ndarray = S[_DQ]
        self.ddq_cmd: np.ndarray = S[_DDQ]
        self.q_integral: np.ndarray = S[_INT]
        S[_POSTURE] = posture
        self.posture: np.ndarray = S[_POSTURE]
        #: the force (3,) N impedance mode keeps pressing with (taken over on a switch)
        self.hold_force = np.zeros(3)
        #: the joints free-drive holds the elbow at (its null-space spring's rest), rad
        self.freedrive_anchor = np.zeros(7)
        #: free-drive with nobody pushing: the joints are held at freedrive_hold_q, rad
        self.freedrive_held = False
        self.freedrive_hold_q = np.zeros(7)
        # views into the MjData arrays (fixed for its lifetime): no view created per use
        self._qpos, self._qvel = data.qpos[:7], data.qvel[:7]
        self._bias = data.qfrc_bias[:7]
        self._kin_qpos = kin.qpos[:7]
        #: the torques (7,) N·m applied in the last step: the actuators' ``ctrl``
        self.last_tau: np.ndarray = data.ctrl[:7]
        self._jac_step = -1  # the step the data's Jacobian was computed for
        self.steps = 0
        nv = model.nv
        self._tau = np.zeros(7)
        self._old = np.zeros(7)
        self._v6 = np.zeros(6)
        self._r6 = np.zeros(6)
        self._t7 = np.zeros(7)
        self._acc = np.zeros(nv)  # 8: the marker's slide stays 0 (not actuated)
        self._macc = np.zeros(nv)
        self._z8 = np.zeros(nv)
        self._minv_jt = np.zeros((6, nv))
        self._jac8 = np.zeros((6, nv))
        self._osi = np.zeros((6, 6))
        self._osi_damping = OSI_DAMPING * np.eye(6)
        self._b6 = np.zeros(6)
        self._twist = np.zeros(6)
        #: views (slicing costs as much as a small operation: made once)
        self.twist_lin, self.twist_ang = self._twist[:3], self._twist[3:]
        self._acc7, self._macc7, self._z7 = self._acc[:7], self._macc[:7], self._z8[:7]
        self._neg_torque = -JOINT_TORQUE
        self.set_config(control)

    def set_config(self, control: ControlConfig) -> None:
        """New gains (the service's mode requests change stiffness and speed)."""
        self.control = c = control
        w = 2 * math.pi * c.joint_bandwidth_hz
        # PID with a triple pole at the bandwidth: (s + w)^3 = s^3 + 3w s^2 + 3w² s + w³
        self._kp, self._kd, self._ki = 3 * w * w, 3 * w, w**3
        self._speed_limit = JOINT_SPEED * c.velocity_margin
        self._inv_speed_limit = 1.0 / self._speed_limit
        self._range = JOINT_RANGE - c.range_margin_rad
        dt = self.dt
        rows = self._C
        # integral increment dt (q_cmd - q)
        rows[:] = 0.0
        rows[kernels.C_INT, _Q], rows[kernels.C_INT, _QM] = dt, -dt
        # acc = ddq_cmd + Kp (q_cmd - q) + Ki ∫ + Kd (dq_cmd - dq)
        rows[kernels.C_ACC, [_DDQ, _Q, _QM, _INT, _DQ, _DQM]] = (
            1.0,
            self._kp,
            -self._kp,
            self._ki,
            self._kd,
            -self._kd,
        )
        # the next command q_cmd + dt dq_new
        rows[kernels.C_NEXT, _Q], rows[kernels.C_NEXT, _DQN] = 1.0, dt
        # the feedforward, lightly filtered: 0.8 ddq + 0.2 (dq_new - dq_cmd) / dt
        rows[kernels.C_FF, [_DDQ, _DQN, _DQ]] = 0.8, 0.2 / dt, -0.2 / dt
        # the posture pull null_gain (posture - q_cmd)
        rows[kernels.C_NULL, _POSTURE], rows[kernels.C_NULL, _Q] = c.null_gain_1_s, -c.null_gain_1_s

    # ---------------------------------------------------------- switching

    def start_position(self) -> None:
        """Joint targets from the measured state: no pull back to an older target."""
        self.q_cmd[:] = self._qpos
        self.dq_cmd[:] = self._qvel
        self.ddq_cmd[:] = 0.0
        self.q_integral[:] = 0.0

    def start_impedance(self) -> None:
        """Keep pressing as hard as the arm pressed a moment ago (the marker's force), so
        the compliant arm does not rise off the plate: the TCP force (3,) N of the last
        torque, ``(J J^T)^-1 J (tau - bias)``."""
        self.hold_force[:] = 0.0
        if self.steps > 0:  # last_tau is the torque of the previous step
            J = self.jacobian()
            rhs = J @ (self.last_tau - self._bias)
            self.hold_force[:] = np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), rhs)[:3]

    def invalidate(self) -> None:
        """The data's state was set from outside (a reset): recompute what was cached."""
        self._jac_step = -1

    def start_freedrive(self) -> None:
        self.freedrive_anchor[:] = self.data.qpos[:7]
        self.hold_freedrive(True)  # until a hand pushes

    def hold_freedrive(self, held: bool) -> None:
        """Free-drive with nobody pushing (``held``: hold the joints where they are now) or
        with a hand on the tool (float)."""
        if held and not self.freedrive_held:
            self.freedrive_hold_q[:] = self.data.qpos[:7]
        self.freedrive_held = held

    def switch(self, mode: Mode) -> None:
        self.blend_from = self.mode
        self.blend_left = self.control.switch_blend_s
        self.mode = mode

    # ------------------------------------------------------------- queries

    def jacobian(self) -> np.ndarray:
        """The measured arm's TCP Jacobian (6, 7), computed once per step."""
        if self._jac_step != self.steps:
            self.tcp.update()
            self._jac_step = self.steps
        return self.tcp.J

    def twist(self) -> np.ndarray:
        """TCP linear (m/s) and angular (rad/s) velocity (6,) of the measured arm (buffer)."""
        if self._jac_step != self.steps:  # (jacobian() inlined: this runs every step)
            tcp = self.tcp
            mujoco.mj_jacSite(self.model, self.data, tcp._jacp, tcp._jacr, tcp.site)
            np.copyto(tcp.J, tcp._jac7)
            self._jac_step = self.steps
        np.dot(self.tcp.J, self._qvel, out=self._twist)
        return self._twist

    # ---------------------------------------------------------------- step

    def torque(
        self, x_ref: np.ndarray, v_ref: np.ndarray, R_ref: np.ndarray, w_ref: np.ndarray
    ) -> np.ndarray:
        """Actuator torques (7,) N·m for the reference pose: ``x_ref`` (3,) m, ``v_ref``
        (3,) m/s, ``R_ref`` (3, 3) (the tool frame's axes as columns), ``w_ref`` (3,) rad/s.

        Call after ``mj_step1`` (kinematics, mass matrix and its factor, bias forces of
        the current state). The result is clipped to the datasheet torques.
        """
        blend = self.blend_from
        if self.mode == Mode.POSITION or blend == Mode.POSITION:
            self._update_joint_targets(x_ref, v_ref, R_ref, w_ref)
        tau = self._law(self.mode, x_ref, v_ref, R_ref, w_ref, self._tau)
        if blend is not None:
            w = 1.0 - self.blend_left / self.control.switch_blend_s
            old = self._law(blend, x_ref, v_ref, R_ref, w_ref, self._old)
            tau *= w
            old *= 1.0 - w
            tau += old
            self.blend_left -= self.dt
            if self.blend_left <= 0.0:
                self.blend_from = None
        # into the actuators (np.clip costs 4x as much)
        np.minimum(tau, JOINT_TORQUE, out=tau)
        np.maximum(tau, self._neg_torque, out=self.last_tau)
        return self.last_tau

    def _law(
        self,
        mode: Mode,
        x_ref: np.ndarray,
        v_ref: np.ndarray,
        R_ref: np.ndarray,
        w_ref: np.ndarray,
        out: np.ndarray,
    ) -> np.ndarray:
        if mode == Mode.POSITION:
            return self._position(out)
        if mode == Mode.IMPEDANCE:
            return self._impedance(x_ref, v_ref, R_ref, w_ref, out)
        return self._freedrive(out)

    def _position(self, out: np.ndarray) -> np.ndarray:
        """Computed torque on the commanded joints: ``M acc + bias`` with
        ``acc = ddq_c + Kp e + Ki ∫e + Kd de``. The integral removes the static deflection
        under a steady push (position mode is stiff); it is clamped (anti-windup)."""
        acc = self._acc
        kernels.position_acc(self._S, self._qpos, self._qvel, self._C,
                             self.mode == Mode.POSITION, 0.01, acc)  # fmt: skip
        mujoco.mj_mulM(self.model, self.data, self._macc, acc)  # M (8x8) @ [acc; 0]
        np.add(self._macc7, self._bias, out=out)
        return out

    def _impedance(
        self,
        x_ref: np.ndarray,
        v_ref: np.ndarray,
        R_ref: np.ndarray,
        w_ref: np.ndarray,
        out: np.ndarray,
    ) -> np.ndarray:
        c = self.control
        J = self.jacobian()
        twist = self.twist()
        k = c.stiffness_n_m
        d_lin = 2 * c.damping_ratio * math.sqrt(k * c.apparent_mass_kg)
        kr = c.rot_stiffness_nm_rad
        d_rot = 2 * c.damping_ratio * math.sqrt(kr * c.apparent_inertia_kgm2)
        q, dq = self._qpos, self._qvel
        wrench = self._v6
        wrench[:3] = k * (x_ref - self.tcp.x) + d_lin * (v_ref - twist[:3]) + self.hold_force
        kernels.rotation_error(R_ref, self.tcp.xmat, self._e3)
        np.multiply(self._e3, kr, out=wrench[3:])
        wrench[3:] += d_rot * (w_ref - twist[3:])
        # posture: (I - J^+ J) z with the damped pseudo-inverse J^+ = J^T (J J^T + λ² I)^-1
        z = 20.0 * (self.posture - q) - 2.0 * dq
        self._dls.factor(J)
        np.dot(J, z, out=self._r6)
        null = z - J.T @ self._dls.solve(self._r6)
        np.dot(J.T, wrench, out=out)
        out += null
        out += self._bias
        return out

    def _freedrive(self, out: np.ndarray) -> np.ndarray:
        """``bias - D dq + N^T K (q_anchor - q)``, ``N^T = I - J^T Λ J M^-1`` and
        ``Λ = (J M^-1 J^T)^-1`` (Khatib's dynamically consistent null space): the spring's
        torque accelerates the joints only in directions where ``J M^-1 τ = 0``, so it
        cannot move the TCP. (The kinematic projector ``I - J^T J^+T`` does not have that
        property: its torque leaked into the task space and the idle tool crept 1.3 mm/s.)
        """
        m, d, c = self.model, self.data, self.control
        if self.freedrive_held:
            return self._hold(out)
        self.jacobian()
        jac = self._jac8
        jac[:, :7] = self.tcp.J  # (6, 8): the marker's slide does not move the TCP
        z, z7 = self._z8, self._z7
        np.subtract(self.freedrive_anchor, self._qpos, out=z7)
        z7 *= FREEDRIVE_NULL_STIFFNESS
        mujoco.mj_solveM(m, d, self._minv_jt, jac)  # rows: (M^-1 J^T)^T = J M^-1
        np.dot(self._minv_jt, jac.T, out=self._osi)  # Λ^-1 = J M^-1 J^T
        self._osi += self._osi_damping
        mujoco.mju_cholFactor(self._osi, 0.0)
        np.dot(self._minv_jt, z, out=self._r6)  # J M^-1 z
        mujoco.mju_cholSolve(self._b6, self._osi, self._r6)  # Λ J M^-1 z
        np.dot(self.tcp.J.T, self._b6, out=out)
        np.subtract(z7, out, out=out)
        np.multiply(self._qvel, c.freedrive_damping_nms_rad, out=self._t7)
        out -= self._t7
        out += self._bias
        return out

    def _hold(self, out: np.ndarray) -> np.ndarray:
        """Computed-torque hold of ``freedrive_hold_q``: ``M (Kp (q_h - q) - Kd dq) + bias``
        with the position law's triple pole at the joint bandwidth (critically damped)."""
        w = 2.0 * math.pi * self.control.joint_bandwidth_hz
        acc = self._acc
        acc[:] = 0.0
        np.subtract(self.freedrive_hold_q, self._qpos, out=self._acc7)
        self._acc7 *= 3.0 * w * w
        np.multiply(self._qvel, 3.0 * w, out=self._t7)
        self._acc7 -= self._t7
        mujoco.mj_mulM(self.model, self.data, self._macc, acc)
        np.add(self._macc7, self._bias, out=out)
        return out

    def _update_joint_targets(
        self, x_ref: np.ndarray, v_ref: np.ndarray, R_ref: np.ndarray, w_ref: np.ndarray
    ) -> None:
        """One step of differential IK on the commanded joints.

        ``dq = n + J^+ (v - J n)``: the Cartesian twist ``v = [v_ref + K (x_ref - x);
        w_ref + K e_R]`` (feedforward plus a pull onto the path, in position and in
        orientation: ``e_R`` the rotation from the commanded tool to ``R_ref``), and the
        posture pull ``n`` kept to the motions that do not move the TCP (the elbow's
        swivel, the seventh degree of freedom); ``J^+`` damped least squares (bounded near
        singularities). Then the speeds are scaled down together (the direction kept) to
        ``velocity_margin`` of the datasheet and a joint at its range margin stops
        (:func:`services.robot_sim.kernels.ik_step`).
        """
        kin = self.kin
        self._kin_qpos[:] = self.q_cmd
        mujoco.mj_kinematics(self.model, kin)
        mujoco.mj_comPos(self.model, kin)
        cmd = self.tcp_cmd
        kernels.ik_step(cmd.update_full(), cmd.x, cmd.xmat, R_ref, x_ref, v_ref, w_ref,
                        self._S, self._C, self.control.ik_gain_1_s, self._inv_speed_limit,
                        self._range, IK_DAMPING)  # fmt: skip


# rows of Controller._S
_Q, _DQ, _DDQ, _INT, _QM, _DQM, _DQN, _POSTURE = (kernels.Q, kernels.DQ, kernels.DDQ,
    kernels.INT, kernels.QM, kernels.DQM, kernels.DQN, kernels.POSTURE)  # fmt: skip
_ROWS = kernels.ROWS
