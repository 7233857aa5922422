"""The robot-sim service: the simulator on the Zenoh backbone.

One thread steps the simulation (real-time paced, or as fast as possible);
query handlers run in the runtime's worker threads and hand their work to
the stepping thread through a command queue, so MuJoCo's data is touched by
one thread only. Trajectory validation (IK along the path) runs in the
handler thread on its own MuJoCo data.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, replace
from typing import Any

import mujoco
import numpy as np
import rerun as rr

from lap_common.bus import keys, recording
from lap_common.bus import messages as msgs
from lap_common.bus.messages import (
    ExecuteReply,
    ExecuteRequest,
    ExecutionResult,
    ModeReply,
    ModeRequest,
    OperatorScript,
    OperatorScriptReply,
    OperatorWrench,
    RecordReply,
    RecordRequest,
    RobotMode,
    RobotState,
    StopReply,
    StopRequest,
    TrajectoryMsg,
)
from lap_common.bus.runtime import RequestError, Service
from lap_common.core.trajectory import Trajectory
from services.robot_sim.operator import OperatorConfig, SimulatedOperator, path_target
from services.robot_sim.scenarios import CorrectingHand
from services.robot_sim.sim import (
    Mode,
    Recording,
    Simulator,
    TrajectoryRejected,
    WrenchSource,
)

log = logging.getLogger("lap.robot_sim")

MODES = {
    RobotMode.POSITION: Mode.POSITION,
    RobotMode.IMPEDANCE: Mode.IMPEDANCE,
    RobotMode.FREE_DRIVE: Mode.FREEDRIVE,
}
MODE_NAMES = {v: k for k, v in MODES.items()}

#: An external wrench older than this is ignored (the stream went quiet), s. A haptic
#: device streams at 100 Hz or more; a quarter second tolerates a loaded machine.
WRENCH_TIMEOUT_S = 0.25
#: How long a handler waits for the stepping thread, s.
COMMAND_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class Options:
    """realtime : pace the simulation 1:1 with the wall clock (else as fast as possible)
    state_hz : state stream rate, Hz (250 by default, up to 1000)
    rerun_hz : rate of the robot's samples on the Rerun recording, Hz
    """

    realtime: bool = True
    state_hz: float = 250.0
    rerun_hz: float = 50.0

    def __post_init__(self) -> None:
        if not 1.0 <= self.state_hz <= 1000.0:
            raise ValueError(f"state rate must be in [1, 1000] Hz, got {self.state_hz}")


class WrenchInput:
    """The latest wrench from ``lap/operator/wrench`` with a watchdog."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._force = np.zeros(3)
        self._torque = np.zeros(3)
        self._stamp = -np.inf  # monotonic wall time of the last message
        self.active = False  # a stream was live and has not gone quiet since

    def update(self, msg: OperatorWrench) -> None:
        with self._lock:
            self._force = np.asarray(msg.force, dtype=float)
            self._torque = np.asarray(msg.torque, dtype=float)
            self._stamp = time.monotonic()

    def fresh(self) -> bool:
        with self._lock:
            return time.monotonic() - self._stamp <= WRENCH_TIMEOUT_S

    def __call__(
        self, t: float, x: np.ndarray, v: np.ndarray, tool_z: np.ndarray, w: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            if time.monotonic() - self._stamp > WRENCH_TIMEOUT_S:
                return np.zeros(3), np.zeros(3)
            return self._force.copy(), self._torque.copy()


def to_msg(rec: Recording | Trajectory) -> TrajectoryMsg:
    if isinstance(rec, Recording):
        rec = Trajectory.from_arrays(rec.t, rec.y, rec.impedance)
    return TrajectoryMsg.from_trajectory(rec)


class RobotSim:
    """The service logic around one :class:`Simulator`."""

    def __init__(
        self, svc: Service, sim: Simulator, options: Options | None = None, record: bool = True
    ) -> None:
        self.svc = svc
        self._record_rerun = record
        self.sim = sim
        self.options = options or Options()
        self.wrench = WrenchInput()
        sim.wrench_sources.append(self.wrench)
        self._commands: queue.Queue[tuple[Callable[[], Any], Future[Any]]] = queue.Queue()
        self._seq = 0
        self._state = svc.publisher(keys.ROBOT_STATE, RobotState)
        self._rec: rr.RecordingStream | None = None
        self._rerun_buf: list[tuple[float, np.ndarray, np.ndarray, float, bool]] = []
        svc.queryable(keys.ROBOT_MODE, ModeRequest, self.on_mode)
        svc.queryable(keys.ROBOT_EXECUTE, ExecuteRequest, self.on_execute)
        svc.queryable(keys.ROBOT_STOP, StopRequest, self.on_stop, allow_empty=True)
        svc.queryable(keys.ROBOT_RECORD, RecordRequest, self.on_record)
        svc.subscribe(keys.OPERATOR_WRENCH, OperatorWrench, self.on_wrench)
        svc.queryable(keys.OPERATOR_SCRIPT, OperatorScript, self.on_script)
        self._script: WrenchSource | None = None
        #: execution id -> the service whose liveliness it depends on (ExecuteRequest.owner)
        self._owners: dict[str, str] = {}
        #: execution id -> why it was stopped, for its ExecutionResult
        self._stop_reasons: dict[str, str] = {}
        svc.watch_alive(keys.ALIVE_ALL, self._on_alive)
        self._thread = threading.Thread(target=self._loop, name="robot-sim:step", daemon=True)
        #: a mujoco.viewer handle, synced from the stepping thread (``--viewer``)
        self.viewer: Any = None

    # ----------------------------------------------------------- lifecycle

    def start(self) -> None:
        if self._record_rerun:
            try:
                self._rec = recording.open_recording("robot-sim")
            except OSError as exc:
                log.warning("no Rerun recording: %s", exc)
        self._thread.start()

    def join(self, timeout: float = 5.0) -> None:
        self._thread.join(timeout)
        if self._rec is not None:
            self._flush_rerun()
            recording.close_recording(self._rec)
            self._rec = None

    def _call(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn`` in the stepping thread between two steps; return its result."""
        fut: Future[Any] = Future()
        self._commands.put((fn, fut))
        return fut.result(timeout=COMMAND_TIMEOUT_S)

    # ----------------------------------------------------------- handlers

    def on_mode(self, req: ModeRequest) -> ModeReply:
        mode = MODES[req.mode]
        control = self.sim.control
        changes: dict[str, float] = {}
        if req.stiffness is not None:
            if mode != Mode.IMPEDANCE:
                raise RequestError("stiffness applies to impedance mode only", field="stiffness")
            changes["stiffness_n_m"] = float(np.mean(req.stiffness.translational))
            changes["rot_stiffness_nm_rad"] = float(np.mean(req.stiffness.rotational))
            changes["damping_ratio"] = req.stiffness.damping_ratio
        if req.speed_scale is not None:
            changes["impedance_speed"] = req.speed_scale
        try:
            new_control = replace(control, **changes) if changes else control
        except ValueError as exc:
            raise RequestError(str(exc)) from None

        def apply() -> Mode:
            self.sim.control = new_control
            previous = self.sim.set_mode(mode)
            if previous != mode:
                self._log_text(f"mode {previous} -> {mode}")
            return previous

        previous = self._call(apply)
        return ModeReply(mode=req.mode, previous=MODE_NAMES[previous])

    def on_execute(self, req: ExecuteRequest) -> ExecuteReply:
        if req.mode == RobotMode.FREE_DRIVE:  # nothing follows a reference in free-drive
            raise RequestError(
                "a trajectory cannot be executed in free-drive; use position or impedance",
                field="mode",
            )
        traj = req.trajectory.trajectory
        q_now = self._call(lambda: self.sim.data.qpos[:7].copy())
        try:
            t, y = self.sim.check_trajectory(traj.t, traj.y, req.speed_scale, q_start=q_now)
        except TrajectoryRejected as exc:
            raise RequestError(f"trajectory rejected: {exc}", field="trajectory") from None
        mode = MODES[req.mode]

        def start() -> float:
            if self.sim.mode != mode:
                self.sim.set_mode(mode)
            ref = self.sim.execute(t, y, req.execution_id)
            if req.owner is not None:
                self._owners[req.execution_id] = req.owner
            self._log_text(f"execute {req.execution_id} ({ref.duration_s:.2f} s)")
            return ref.duration_s

        duration = self._call(start)
        return ExecuteReply(
            execution_id=req.execution_id,
            result_key=keys.robot_execution(req.execution_id),
            expected_duration_s=duration,
        )

    def on_stop(self, req: StopRequest) -> StopReply:
        def stop() -> tuple[bool, str | None]:
            ref = self.sim.reference
            stopped = self.sim.stop()
            if stopped:
                self._log_text(f"stop ({req.reason or 'requested'})", "WARN")
            return stopped, ref.execution_id if (ref is not None and stopped) else None

        stopped, execution_id = self._call(stop)
        return StopReply(stopped=stopped, execution_id=execution_id)

    def on_record(self, req: RecordRequest) -> RecordReply:
        def record() -> RecordReply:
            if req.action == "start":
                if self.sim.recording:
                    raise RequestError("already recording; stop first", field="action")
                self.sim.start_recording()
                self._log_text("recording started")
                return RecordReply(recording=None, samples=0)
            if not self.sim.recording:
                raise RequestError("not recording; start first", field="action")
            rec = self.sim.stop_recording()
            self._log_text(f"recording stopped ({rec.t.size} samples)")
            if rec.t.size < 2:
                raise RequestError("the recording holds fewer than 2 samples", field="action")
            return RecordReply(recording=to_msg(rec), samples=int(rec.t.size))

        result: RecordReply = self._call(record)
        return result

    def on_script(self, req: OperatorScript) -> OperatorScriptReply:
        """Give the simulated operator a path to teach or to correct toward (or cancel)."""
        try:
            config = OperatorConfig(max_force_n=req.max_force_n, delay_s=req.delay_s, seed=req.seed)
        except ValueError as exc:
            raise RequestError(str(exc)) from None
        path = None if req.path is None else req.path.trajectory
        if path is not None and path.dims != 3:
            raise RequestError(f"the path must be 3-D, got {path.dims} columns", field="path")
        if req.kind == "place" and path is not None:
            return self._place(req.script_id, path)
        if path is not None:  # the hand takes the arm along it: the robot's checks apply
            q_now = self._call(lambda: self.sim.data.qpos[:7].copy())
            try:
                self.sim.check_trajectory(path.t, path.y, q_start=q_now, approach=False)
            except TrajectoryRejected as exc:
                raise RequestError(f"path rejected: {exc}", field="path") from None

        def install() -> OperatorScriptReply:
            self._release_hand()
            now = self.sim.time
            if req.kind == "cancel" or path is None:
                self._log_text(f"operator script {req.script_id}: cancelled")
                return OperatorScriptReply(script_id=req.script_id, starts_at_s=now)
            if req.kind == "teach":
                t0 = now + req.start_in_s
                end = t0 + path.duration_s
                hand: WrenchSource = SimulatedOperator(
                    path_target(path.t, path.y, t0), now, end + config.onset_s, config
                ).wrench
                reply = OperatorScriptReply(script_id=req.script_id, starts_at_s=t0, ends_at_s=end)
            else:
                target = path_target(path.t, path.y)
                hand = CorrectingHand(self.sim, lambda s: target(s), config)  # type: ignore[arg-type, return-value]
                reply = OperatorScriptReply(script_id=req.script_id, starts_at_s=now)
            self._script = hand
            self.sim.wrench_sources.append(hand)
            self._log_text(f"operator script {req.script_id}: {req.kind}")
            return reply

        result: OperatorScriptReply = self._call(install)
        return result

    def _place(self, script_id: str, path: Trajectory) -> OperatorScriptReply:
        """The operator puts the tool at ``path``'s first point: an approach in position
        mode (the hand guiding the arm there), then a short hold, as execution
        ``script_id``."""
        hold_t = np.linspace(0.0, 0.5, 26)
        hold_y = np.repeat(path.y[:1], hold_t.size, axis=0)
        q_now = self._call(lambda: self.sim.data.qpos[:7].copy())
        try:
            t, y = self.sim.check_trajectory(hold_t, hold_y, q_start=q_now)
        except TrajectoryRejected as exc:
            raise RequestError(f"cannot place the tool there: {exc}", field="path") from None

        def start() -> OperatorScriptReply:
            self._release_hand()
            if self.sim.mode != Mode.POSITION:
                self.sim.set_mode(Mode.POSITION)
            now = self.sim.time
            ref = self.sim.execute(t, y, script_id)
            self._log_text(f"operator script {script_id}: place ({ref.duration_s:.2f} s)")
            return OperatorScriptReply(
                script_id=script_id, starts_at_s=now, ends_at_s=now + ref.duration_s
            )

        result: OperatorScriptReply = self._call(start)
        return result

    def _release_hand(self) -> None:
        """The simulated operator lets go (stepping thread)."""
        if self._script is not None:
            self.sim.wrench_sources.remove(self._script)
            self._script = None

    def on_wrench(self, msg: OperatorWrench, _key: str) -> None:
        self.wrench.update(msg)

    def _on_alive(self, gone: str, alive: bool) -> None:  # zenoh thread: hand over, never block
        if alive:
            return

        def stop_if_owned() -> None:
            ref = self.sim.reference
            if ref is None or self._owners.get(ref.execution_id) != gone:
                return
            if self.sim.stop():
                why = f"{gone} went away (crashed or lost its connection): stopped and holding"
                self._stop_reasons[ref.execution_id] = why
                log.warning("execution %s: %s", ref.execution_id, why)
                self._log_text(f"stop: {why}", "WARN")

        self._commands.put((stop_if_owned, Future()))

    # ----------------------------------------------------------- stepping

    def _loop(self) -> None:
        sim, opts = self.sim, self.options
        state_every = max(1, round(1.0 / (opts.state_hz * sim.dt)))
        rerun_every = max(1, round(1.0 / (opts.rerun_hz * sim.dt)))
        batch = 4  # steps between command checks and pacing (4 ms)
        start_wall = time.monotonic()
        start_sim = sim.time
        steps = 0
        try:
            while not self.svc.stopping:
                self._run_commands()
                for _ in range(batch):
                    sim.step()
                    steps += 1
                    if steps % state_every == 0:
                        self._publish_state()
                    if steps % rerun_every == 0 and self._rec is not None:
                        self._buffer_rerun()
                self._watchdog()
                self._publish_results()
                if self.viewer is not None and steps % 16 == 0:
                    self.viewer.sync()
                if opts.realtime:
                    ahead = (sim.time - start_sim) - (time.monotonic() - start_wall)
                    if ahead > 0:
                        time.sleep(ahead)
                    elif ahead < -0.5:  # fell behind (loaded machine): do not try to catch up
                        start_wall = time.monotonic() - (sim.time - start_sim)
        finally:
            self._run_commands()  # answer what is pending rather than time it out

    def _run_commands(self) -> None:
        while True:
            try:
                fn, fut = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                fut.set_result(fn())
            except (RequestError, ValueError) as exc:
                fut.set_exception(exc)

    def _watchdog(self) -> None:
        """Hold position when a streamed wrench goes quiet in free-drive."""
        fresh = self.wrench.fresh()
        if fresh:
            self.wrench.active = True
        elif self.wrench.active:
            self.wrench.active = False
            if self.sim.mode == Mode.FREEDRIVE:
                log.warning("operator wrench stream went quiet: holding position")
                self.sim.set_mode(Mode.POSITION)
                self._log_text("wrench stream quiet: holding position", "WARN")

    def _publish_state(self) -> None:
        sim = self.sim
        d = sim.data
        twist = sim.tcp_twist()
        ref = sim.reference
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[sim.tcp_site])
        force, _ = sim.last_wrench
        # every value comes from the simulator: construct without re-validating
        msg = RobotState.model_construct(
            schema_version=1,
            seq=self._seq,
            stamp_s=time.time(),
            mode=MODE_NAMES[sim.mode],
            q=tuple(float(v) for v in d.qpos[:7]),  # type: ignore[arg-type]
            dq=tuple(float(v) for v in d.qvel[:7]),  # type: ignore[arg-type]
            tau=tuple(float(v) for v in sim.last_tau),  # type: ignore[arg-type]
            ee_position=tuple(float(v) for v in d.site_xpos[sim.tcp_site]),  # type: ignore[arg-type]
            ee_orientation=tuple(float(v) for v in quat),  # type: ignore[arg-type]
            ee_velocity=tuple(float(v) for v in twist[:3]),  # type: ignore[arg-type]
            external_force=tuple(float(v) for v in force),  # type: ignore[arg-type]
            pen_force=sim.pen_force(),
            sim_time_s=sim.time,
            execution_id=None if ref is None else ref.execution_id,
            progress=0.0 if ref is None else ref.progress,
        )
        self._seq += 1
        self._state.put(msg)

    def _publish_results(self) -> None:
        while self.sim.finished:
            done = self.sim.finished.pop(0)
            executed = to_msg(done.executed) if done.executed.t.size >= 2 else None
            self._owners.pop(done.execution_id, None)
            result = ExecutionResult(
                execution_id=done.execution_id,
                status=done.status,
                message=self._stop_reasons.pop(done.execution_id, ""),
                executed=executed,
            )
            key = keys.robot_execution(done.execution_id)
            qos = keys.qos_for(key)
            self.svc.session.put(
                key,
                msgs.encode(result),
                encoding=msgs.encoding_of(ExecutionResult),
                congestion_control=qos.congestion,
                priority=qos.priority,
            )
            self.svc.counters.inc(keys.ROBOT_EXECUTION_ALL, "published")
            self._log_text(f"execution {done.execution_id} {done.status}")

    # ----------------------------------------------------------- rerun

    def _log_text(self, text: str, level: str = "INFO") -> None:
        log.info("%s", text)
        if self._rec is not None:
            self._rec.set_time(recording.TIME, duration=self.sim.time)
            recording.log_command(self._rec, f"robot-sim: {text}", level)

    def _buffer_rerun(self) -> None:
        sim = self.sim
        self._rerun_buf.append(
            (
                sim.time,
                sim.tcp_position(),
                sim.data.qpos[:7].copy(),
                sim.pen_force(),
                sim.pen_drawing(),
            )
        )
        if len(self._rerun_buf) >= 50:
            self._flush_rerun()

    def _flush_rerun(self) -> None:
        buf, self._rerun_buf = self._rerun_buf, []
        if not buf or self._rec is None:
            return
        import rerun as rr

        t = np.array([b[0] for b in buf])
        ee = np.array([b[1] for b in buf])
        q = np.array([b[2] for b in buf])
        force = np.array([b[3] for b in buf])
        drawing = np.array([b[4] for b in buf])
        times = [rr.TimeColumn(recording.TIME, duration=t)]
        for j, axis in enumerate("xyz"):
            self._rec.send_columns(
                recording.entity("robot", "ee", axis),
                indexes=times,
                columns=rr.Scalars.columns(scalars=ee[:, j]),
            )
        for j in range(7):
            self._rec.send_columns(
                recording.entity("robot", "joints", f"a{j + 1}"),
                indexes=times,
                columns=rr.Scalars.columns(scalars=q[:, j]),
            )
        self._rec.send_columns(
            recording.entity("robot", "pen_force"),
            indexes=times,
            columns=rr.Scalars.columns(scalars=force),
        )
        if drawing.any():
            self._rec.set_time(recording.TIME, duration=float(t[-1]))
            self._rec.log(
                recording.entity("path3d", "pen trace"),
                rr.Points3D(ee[drawing], radii=0.0005),
            )
