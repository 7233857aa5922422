"""The simulated robot: MuJoCo physics at 1 kHz and the iiwa's three control modes.

:class:`Simulator` composes the parts, each in its own module:

- the model (:mod:`services.robot_sim.model`): the MJCF of the iiwa 14, marker and plate;
- the control laws (:mod:`services.robot_sim.control`): position (computed torque on a
  differential IK), Cartesian impedance, free-drive, and the blend between them;
- the motion (:mod:`services.robot_sim.motion`): the TCP reference (the full pose: a
  path's orientation, unit quaternions scalar last ``(x, y, z, w)``, or the tool pointing
  down), the approach to a path's first pose, stop and hand-over decelerations;
- the recorder (:mod:`services.robot_sim.recorder`): the operator's recordings and each
  execution's samples;
- the trajectory checks (here, for now): a path is refused before any motion if the arm
  cannot follow it within its limits.

One step (``mj_step1`` → control → ``mj_step2``): MuJoCo computes the kinematics, mass
matrix and bias forces of the current state; the reference advances; the active law
turns it into torques; MuJoCo integrates. The split lets the control read what
``mj_step1`` computed instead of computing it again. Mode switches are bumpless: the
torques of the old and new laws are blended over ``switch_blend_s``, and position mode
starts its joint targets from the measured state, so neither the commanded torque nor
the end effector jumps.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from lap_common.core.rotation import quat_to_matrix
from lap_common.robot import kinematics
from lap_common.robot.checks import MAX_EXECUTION_S as MAX_EXECUTION_S  # re-exported
from lap_common.robot.checks import TrajectoryRejected as TrajectoryRejected  # re-exported
from lap_common.robot.checks import check_approach, check_path
from lap_common.robot.iiwa14 import TOOL_DOWN
from services.robot_sim.control import (
    FREEDRIVE_NULL_STIFFNESS,
    FREEDRIVE_RELEASE_S,
    ControlConfig,
    Controller,
    Mode,
)
from services.robot_sim.model import ModelSpec, mjcf
from services.robot_sim.motion import APPROACH_DWELL_S, Reference, plan_pose_approach
from services.robot_sim.recorder import MAX_RECORDING_S, Finished, Recorder, Recording

__all__ = [
    "APPROACH_DWELL_S",
    "FREEDRIVE_NULL_STIFFNESS",
    "MAX_EXECUTION_S",
    "MAX_RECORDING_S",
    "TOOL_DOWN",
    "ControlConfig",
    "Finished",
    "Mode",
    "PhysicsError",
    "Recording",
    "Reference",
    "Simulator",
    "TrajectoryRejected",
    "Wrench",
    "WrenchSource",
]  # fmt: skip

#: The marker draws while its tip is at most this far above the plate, m.
DRAWING_GAP_M = 1e-4
#: MuJoCo's warnings that mean the simulation cannot be trusted any more: a full contact
#: or constraint buffer, NaN/inf/huge positions, velocities, accelerations or controls
#: (on a bad acceleration MuJoCo resets the arm to its straight-up pose by itself).
_FATAL_WARNINGS = slice(
    int(mujoco.mjtWarning.mjWARN_CONTACTFULL), int(mujoco.mjtWarning.mjWARN_BADCTRL) + 1
)

_any = np.logical_or.reduce  # (without ndarray.any's Python-level wrapper)
_count_nonzero = np.count_nonzero

Wrench = tuple[np.ndarray, np.ndarray]
#: ``source(t, x, v, tool_z, w) -> (force, torque)``: a hand on the tool. The arrays it is
#: given are the simulator's buffers, valid during the call only.
WrenchSource = Callable[[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray], Wrench]


class PhysicsError(RuntimeError):
    """The simulation became unstable (NaN, divergence, full buffers): its state means
    nothing any more. Not a client's error: the driver must end (and be restarted)."""


class Simulator:
    """MuJoCo iiwa 14 with marker and plate, stepped at the model's timestep (1 kHz)."""

    def __init__(
        self,
        spec: ModelSpec | None = None,
        control: ControlConfig | None = None,
        start_tcp: np.ndarray | None = None,
    ) -> None:
        self.spec = spec or ModelSpec()
        self.model = mujoco.MjModel.from_xml_string(mjcf(self.spec))
        self.data = mujoco.MjData(self.model)
        self.kin = mujoco.MjData(self.model)  # kinematics of the commanded joints
        #: (t, y) check_trajectory returned last and the orientation it was given:
        #: execute() need not check them again
        self._checked: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None
        self.dt = float(self.model.opt.timestep)
        site = mujoco.mjtObj.mjOBJ_SITE
        self.tcp_site = mujoco.mj_name2id(self.model, site, "tcp")
        self.pen_site = mujoco.mj_name2id(self.model, site, "pen_tip")
        self.tool_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "tool")
        self.pen_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "pen_tip")
        self.plate_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "plate")
        self.nq = 7
        self.controller = Controller(
            self.model, self.data, self.kin, self.tcp_site, control or ControlConfig()
        )
        #: the posture the redundant joint is pulled toward (the controller's array)
        self.posture = self.controller.posture
        #: the running motion; a motion taking over waits in _pending until it is at rest
        self.reference: Reference | None = None
        self._pending: Reference | None = None
        #: the motion being stopped for a switch to free-drive, and that switch
        self._freedrive_stop: Reference | None = None
        self._pending_mode: Mode | None = None
        self.hold = np.zeros(3)
        #: the orientation held while idle (3, 3): the tool frame's axes as columns
        self.hold_R = TOOL_DOWN.copy()
        self.wrench_sources: list[WrenchSource] = []
        self._no_wrench: Wrench = (np.zeros(3), np.zeros(3))
        self.last_wrench: Wrench = self._no_wrench
        self._qfrc = np.zeros(self.model.nv)
        self._applied = False  # qfrc_applied holds a hand's wrench
        self._last_push_s = -math.inf  # sim time of the last step a hand pushed, s
        self._contact = np.zeros(6)
        self._quat = np.zeros(4)
        self._x_ref = np.zeros(3)
        self._v_ref = np.zeros(3)
        self._R_ref = TOOL_DOWN.copy()
        self._w_ref = np.zeros(3)
        self._zero3 = np.zeros(3)
        self._tcp_x = self.data.site_xpos[self.tcp_site]  # live view
        self._warnings = self.data.warning.number  # live view of MuJoCo's warning counters
        self._fatal = self._warnings[_FATAL_WARNINGS]
        #: record every this many steps (2: 500 Hz)
        self.record_every = 2
        self.recorder = Recorder(int(MAX_RECORDING_S / (self.dt * self.record_every)))
        self._steps = 0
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
        ctl = self.controller
        ctl.invalidate()
        ctl.start_position()
        ctl.mode = Mode.POSITION
        ctl.blend_from = None
        self.reference = None
        self._pending = None
        self._freedrive_stop = None
        self._pending_mode = None
        self.hold = self.tcp_position()
        self.hold_R = TOOL_DOWN.copy()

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
    def control(self) -> ControlConfig:
        return self.controller.control

    @control.setter
    def control(self, control: ControlConfig) -> None:
        self.controller.set_config(control)

    @property
    def mode(self) -> Mode:
        """The law in control (a switch to free-drive waits until a running motion stopped)."""
        return self.controller.mode

    @property
    def q_cmd(self) -> np.ndarray:
        """Position mode's commanded joints (7,) rad."""
        return self.controller.q_cmd

    @property
    def dq_cmd(self) -> np.ndarray:
        """Position mode's commanded joint speeds (7,) rad/s."""
        return self.controller.dq_cmd

    @property
    def last_tau(self) -> np.ndarray:
        """The actuator torques (7,) N·m of the last step (the controller's buffer)."""
        return self.controller.last_tau

    @property
    def time(self) -> float:
        return float(self.data.time)

    def tcp_position(self) -> np.ndarray:
        return np.array(self._tcp_x)

    def pen_tip(self) -> np.ndarray:
        return np.asarray(self.data.site_xpos[self.pen_site]).copy()

    def jacobian(self) -> np.ndarray:
        """6x7 Jacobian of the TCP (linear rows first) at the current state."""
        return self.controller.jacobian().copy()

    def tcp_twist(self) -> np.ndarray:
        """Linear (m/s) and angular (rad/s) velocity of the TCP, (6,)."""
        return self.controller.twist().copy()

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
        d = self.data
        if d.ncon == 0:
            return 0.0
        pair = {self.pen_geom, self.plate_geom}
        total = 0.0
        for i, (g1, g2) in enumerate(d.contact.geom.tolist()):
            if {g1, g2} == pair:
                mujoco.mj_contactForce(self.model, d, i, self._contact)
                total += abs(float(self._contact[0]))
        return total

    def state_snapshot(self) -> dict[str, object]:
        """The robot state now as plain Python values (SI units), for a state message.

        q, dq, tau (7-lists: rad, rad/s, N·m), ee_position (m), ee_orientation (w, x, y,
        z quaternion), ee_velocity (m/s), external_force (N, the hand's), pen_force (N),
        sim_time_s, execution_id (None when idle) and progress (0..1). Built with
        ``tolist`` (a fifth of the cost of converting element by element: at 250 Hz
        this is a noticeable share of the unpaced service's loop).
        """
        d, ctl = self.data, self.controller
        quat = self._quat
        mujoco.mju_mat2Quat(quat, ctl.tcp.xmat)
        ref = self.reference
        return {
            "q": ctl._qpos.tolist(),
            "dq": ctl._qvel.tolist(),
            "tau": ctl.last_tau.tolist(),
            "ee_position": self._tcp_x.tolist(),
            "ee_orientation": quat.tolist(),
            "ee_velocity": ctl.twist()[:3].tolist(),
            "external_force": self.last_wrench[0].tolist(),
            "pen_force": self.pen_force(),
            "sim_time_s": float(d.time),
            "execution_id": None if ref is None else ref.execution_id,
            "progress": 0.0 if ref is None else ref.progress,
        }

    def reference_point(self) -> tuple[np.ndarray, np.ndarray]:
        """The TCP reference now: position (3,) m, velocity (3,) m/s (new arrays)."""
        if self.reference is None:
            return self.hold.copy(), np.zeros(3)
        return self.reference.point()

    def reference_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The TCP reference now: position (3,) m, velocity (3,) m/s, orientation (3, 3)
        (axes as columns), angular velocity (3,) rad/s (new arrays)."""
        if self.reference is None:
            return self.hold.copy(), np.zeros(3), self.hold_R.copy(), np.zeros(3)
        return self.reference.pose()

    def tcp_quaternion(self) -> np.ndarray:
        """The TCP's orientation now, a unit quaternion scalar last (x, y, z, w) (new
        array; :meth:`state_snapshot` writes MuJoCo's (w, x, y, z))."""
        wxyz = np.empty(4)
        mujoco.mju_mat2Quat(wxyz, self.controller.tcp.xmat)
        return np.array([wxyz[1], wxyz[2], wxyz[3], wxyz[0]])

    # ---------------------------------------------------------- commands

    def set_mode(self, mode: Mode) -> Mode:
        """Switch mode bumplessly; returns the previous mode.

        Free-drive while a motion runs: the motion is stopped first (decelerated like a
        stop, its result ``stopped`` saying how far the arm ended from the path's end)
        and the arm goes into free-drive once at rest; :attr:`mode` changes then.
        """
        previous = self.mode
        self._pending_mode = None
        self._settle()
        if mode == Mode.FREEDRIVE and self.reference is not None:
            self._cancel_pending("the robot was switched to free-drive")
            self.reference.stopping = True
            self._freedrive_stop = self.reference
            self._pending_mode = Mode.FREEDRIVE
            return previous
        if mode != previous:
            self._switch(mode)
        return previous

    def _switch(self, mode: Mode) -> None:
        ctl = self.controller
        if mode == Mode.POSITION:
            # start the joint targets where the arm is, and hold there when idle:
            # no pull back to where the arm was before it was pushed
            ctl.start_position()
            if self.reference is None:  # hold the pose the arm is in (turned or not)
                self.hold, self.hold_R, _ = self._kinematics(ctl.q_cmd)
        elif mode == Mode.IMPEDANCE:
            ctl.start_impedance()
        else:
            ctl.start_freedrive()
        ctl.switch(mode)

    def execute(
        self,
        t: np.ndarray,
        y: np.ndarray,
        execution_id: str,
        speed_scale: float = 1.0,
        *,
        orientation: np.ndarray | None = None,
        clock_scale: float = 1.0,
    ) -> Reference:
        """Start following the TCP path ``y`` (n, 3) at times ``t`` (n,) / ``speed_scale``.

        ``orientation`` (n, 4): the tool's orientation per sample (unit quaternions, scalar
        last: x, y, z, w); None: the tool pointing down. ``clock_scale``: ``t`` already runs
        this much faster than the trajectory's own clock (a caller that checked it with
        its speed scale): the executed samples' ``ref_t`` are on that clock.

        The path is checked (:meth:`check_trajectory`) unless ``t, y`` are what it just
        returned (e.g. in a request handler's thread: the IK along the path takes up to
        seconds and this runs between two control steps). The approach to the first point
        (minimum jerk, at most 5 cm/s) is planned and checked from where the tool is now.

        While another motion runs this is a hand-over: the running motion decelerates
        exactly like a stop (its result ``stopped``, "pre-empted by <id>"), then this one
        starts with its approach planned from where the arm came to rest; the approach is
        checked now from the point the stop will reach (and again at the start: if it
        cannot start from there, its result is ``failed``). A motion still waiting for a
        hand-over is replaced (``cancelled``). Raises :class:`TrajectoryRejected` naming
        the problem; nothing changes then.
        """
        checked = self._checked
        if not (
            checked is not None
            and checked[0] is t
            and checked[1] is y
            and checked[2] is orientation
            and speed_scale == 1
        ):
            t, y = self.check_trajectory(t, y, speed_scale, orientation=orientation)
        self._settle()
        running = self.reference
        if running is None:
            here, here_q = self.tcp_position(), self.tcp_quaternion()
        else:
            # where the stop will bring the reference, plus where the arm is off it now
            # (in impedance mode a hand may hold it centimetres away): the arm's rest point
            rest_s = running.rest_s(self.dt, self.control.stop_time_s)
            rest = running.position_at(rest_s)
            here = rest + (self.tcp_position() - self.reference_point()[0])
            here_q = running.orientation_at(rest_s)
        self._check_approach(here, y[0], orientation)  # microseconds
        ta, ya, approach, quat = plan_pose_approach(here, here_q, t, y, orientation)
        # the speed is in t already (check_trajectory divided by it): the rate is 1
        ref = Reference(ta, ya, execution_id, 1.0, approach, orientation=quat,
                        clock_scale=speed_scale * clock_scale)  # fmt: skip
        ref.path = (t, y)
        ref.path_orientation = orientation
        ref.rate = self._target_rate(ref)
        self._pending_mode = None  # the latest command wins over a pending free-drive
        self._freedrive_stop = None
        if running is None:
            self.recorder.take_executed()
            self.reference = ref
            return ref
        self._cancel_pending(f"pre-empted by {execution_id} before it started")
        if not running.stopping:
            running.stopping = True
            running.message = f"pre-empted by {execution_id}"
        self._pending = ref
        return ref

    def _check_approach(
        self, here: np.ndarray, first: np.ndarray, orientation: np.ndarray | None
    ) -> None:
        """:func:`check_approach` from the tool (its axis now) to a path's first pose."""
        first_axis = None if orientation is None else quat_to_matrix(orientation[0])[:, 2]
        check_approach(here, first, self.spec.pen.holder_length_m,
                       self.controller.tcp.z_axis.copy(), first_axis)  # fmt: skip

    def start_recording(self) -> None:
        """Record the TCP (at 1 kHz / ``record_every``) until :meth:`stop_recording`, at
        most :data:`MAX_RECORDING_S` (the rest is not kept: bounded memory)."""
        self.recorder.start()

    def stop_recording(self) -> Recording:
        """The samples since :meth:`start_recording` (empty if it was not called)."""
        return self.recorder.stop()

    @property
    def recording(self) -> bool:
        return self.recorder.recording

    def stop(self, reason: str = "") -> bool:
        """Decelerate the reference to a hold within ``stop_time_s``; False if idle.

        A motion waiting to take over is cancelled. ``reason`` becomes the stopped
        motion's message (default "stop requested").
        """
        ref = self.reference
        if ref is None or ref.done:
            return False
        self._cancel_pending(f"stopped before it started ({reason or 'stop requested'})")
        ref.stopping = True
        if self._freedrive_stop is not ref:
            ref.message = reason or "stop requested"
        return True

    # --------------------------------------------------------------- step

    def _target_rate(self, ref: Reference) -> float:
        rate = 1.0 if ref.s < ref.approach_s else ref.speed_scale
        if self.controller.mode == Mode.IMPEDANCE:
            rate *= self.control.impedance_speed
        return rate

    def step(self, n: int = 1) -> None:
        """Advance the simulation by ``n`` control-and-physics steps.

        Raises :class:`PhysicsError` if the simulation became unstable.
        """
        for _ in range(n):
            self._step()

    def _step(self) -> None:
        m, d, ctl = self.model, self.data, self.controller
        mujoco.mj_step1(m, d)  # kinematics, M and its factor, bias forces of this state
        ctl.steps += 1
        ref = self.reference
        if ref is None:
            x_ref, v_ref, R_ref, w_ref = self.hold, self._zero3, self.hold_R, self._zero3
        else:
            c = ctl.control
            if ref.stopping:
                target = 0.0
            else:
                target = 1.0 if ref.s < ref.approach_s else ref.speed_scale
                if ctl.mode == Mode.IMPEDANCE:
                    target *= c.impedance_speed
            ref.advance(self.dt, target, c.stop_time_s, c.rate_time_constant_s)
            x_ref, v_ref = self._x_ref, self._v_ref
            R_ref, w_ref = ref.pose_into(x_ref, v_ref, self._R_ref, self._w_ref)
        ctl.torque(x_ref, v_ref, R_ref, w_ref)  # into d.ctrl
        if self.wrench_sources:
            self._apply_wrench()
        elif self._applied:
            d.qfrc_applied[:] = 0.0
            self._applied = False
            self.last_wrench = self._no_wrench
        if ctl.mode == Mode.FREEDRIVE:
            # the enabling switch: float while a hand (or the viewer's mouse) pushes
            if self._applied or _any(d.xfrc_applied, axis=None):
                self._last_push_s = float(d.time)
            held = float(d.time) - self._last_push_s > FREEDRIVE_RELEASE_S
            if held != ctl.freedrive_held:
                ctl.hold_freedrive(held)
        mujoco.mj_step2(m, d)
        self._steps += 1
        if self._steps % self.record_every == 0:
            self._record()

    def _apply_wrench(self) -> None:
        """The hand (or haptic device): a wrench at the TCP, from every source summed."""
        m, d, ctl = self.model, self.data, self.controller
        x, tool_z, v, w = self._tcp_x, ctl.tcp.z_axis, ctl.twist_lin, ctl.twist_ang
        ctl.twist()  # into v, w
        force, torque = self._no_wrench
        for i, source in enumerate(self.wrench_sources):
            f, t = source(float(d.time), x, v, tool_z, w)
            force, torque = (f, t) if i == 0 else (force + f, torque + t)
        if _count_nonzero(force) or _count_nonzero(torque):  # (NaN counts: it will blow up)
            self._qfrc[:] = 0.0
            mujoco.mj_applyFT(m, d, force, torque, x, self.tool_body, self._qfrc)
            d.qfrc_applied[:] = self._qfrc
            self._applied = True
        elif self._applied:
            d.qfrc_applied[:] = 0.0
            self._applied = False
        self.last_wrench = (force, torque)

    def _record(self) -> None:
        if _any(self._fatal):
            self._raise_physics_error()
        ref = self.reference
        executing = ref is not None and ref.s >= ref.approach_s
        rec = self.recorder
        if executing or rec.recording:
            quat = self._quat  # (w, x, y, z) -> (x, y, z, w)
            mujoco.mju_mat2Quat(quat, self.controller.tcp.xmat)
            w, qx, qy, qz = quat.tolist()
            rec.sample(
                float(self.data.time),
                self._tcp_x,
                [qx, qy, qz, w],
                self.controller.mode == Mode.IMPEDANCE,
                executing,
                ref.ref_t if executing and ref is not None else -1.0,
            )
        if ref is not None and (ref.s >= ref.duration_s or (ref.stopping and ref.rate <= 0.0)):
            self._settle()

    def _raise_physics_error(self) -> None:
        lo, hi, _ = _FATAL_WARNINGS.indices(len(self._warnings))
        found = [
            f"{mujoco.mjtWarning(i).name} (dof/index {int(self.data.warning.lastinfo[i])})"
            for i in range(lo, hi)
            if self._warnings[i]
        ]
        raise PhysicsError(
            f"the simulation became unstable at t = {self.time:.3f} s: MuJoCo warned "
            f"{', '.join(found)}; its state cannot be trusted (restart the driver)"
        )

    def _settle(self) -> None:
        """End the running motion if it completed or came to rest; then start the motion
        waiting to take over, its approach planned from where the arm is now."""
        ref = self.reference
        if ref is None or not (ref.done or ref.halted):
            return
        if ref.done and not ref.stopping:
            self._end(ref, "completed", "", self.recorder.take_executed())
        else:
            message = ref.message
            if ref is self._freedrive_stop:
                gap = float(np.linalg.norm(self._tcp_x - ref.y[-1]))
                message = (
                    f"switched to free-drive: the arm ended {gap * 1e3:.1f} mm from the path's end"
                )
            self._end(ref, "stopped", message, self.recorder.take_executed())
        self.hold = ref.position_at(ref.s)
        self.hold_R = quat_to_matrix(ref.orientation_at(ref.s))
        self.reference = None
        if ref is self._freedrive_stop:
            self._freedrive_stop = None
            if self._pending_mode == Mode.FREEDRIVE:
                self._pending_mode = None
                self._switch(Mode.FREEDRIVE)
        nxt, self._pending = self._pending, None
        if nxt is None:
            return
        here = self.tcp_position()
        t, y = nxt.path
        try:
            self._check_approach(here, y[0], nxt.path_orientation)
        except TrajectoryRejected as exc:
            self._end(nxt, "failed", f"cannot start from where the arm came to rest: {exc}")
            return
        ta, ya, approach, quat = plan_pose_approach(
            here, self.tcp_quaternion(), t, y, nxt.path_orientation
        )
        nxt.replan(ta, ya, approach, quat)
        nxt.rate = self._target_rate(nxt)
        self.reference = nxt

    def _cancel_pending(self, why: str) -> None:
        if self._pending is not None:
            self._end(self._pending, "cancelled", why)
            self._pending = None

    def _end(
        self, ref: Reference, status: str, message: str, executed: Recording | None = None
    ) -> None:
        if executed is None:
            executed = Recording(np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=bool),
                                 np.zeros((0, 4)), np.zeros(0))  # fmt: skip
        self.finished.append(Finished(ref.execution_id, status, executed, message))

    def check_trajectory(
        self,
        t: np.ndarray,
        y: np.ndarray,
        speed_scale: float = 1.0,
        q_start: np.ndarray | None = None,
        *,
        approach: bool = True,
        orientation: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Validate a TCP path; returns (t from 0, y). Raises :class:`TrajectoryRejected`.

        ``orientation`` (n, 4): a full-pose path's orientations (unit quaternions, scalar
        last: x, y, z, w), checked with it (workspace, IK, joint ranges and speeds); None:
        the tool pointing down.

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
            orientation=orientation,
        )
        self._checked = (checked.t, checked.y, orientation)
        return checked.t, checked.y
