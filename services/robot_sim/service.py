"""The robot-sim service: the simulator on the Zenoh backbone, as a robot driver.

Threads, and what each may do:

- the *stepping* thread steps the simulation (real-time paced, or as fast as possible)
  and is the only one that touches MuJoCo's data; other threads hand it work through a
  command queue, run between two steps. An exception in it ends the process (exit 1,
  the liveliness token goes with it, ``lap up`` restarts the service): a robot whose
  control loop died must not look alive.
- the *checker* thread checks trajectories (the robot layer's vectorised
  :func:`~lap_common.robot.checks.check_path`, pure numpy), one at a time from a bounded
  queue (:data:`CHECK_QUEUE`); a query worker never waits for a check: execute and
  operator scripts answer with a deferred reply (a Future the runtime sends when the
  motion has started, or it was refused or cancelled). A stop or the owner's death
  cancels a request waiting for or in its check: a check already under way finishes
  (bounded: at most :data:`~lap_common.robot.iiwa14.MAX_EXECUTION_S` of path) and its
  outcome is dropped.
- query workers only validate, arbitrate (cheap, under one lock) and hand work on.

One owner of motion: a motion (an execute, or the simulated operator's ``place``) is
*accepted* from the moment its request passes arbitration until its result: being
checked, queued to start, running. While one is accepted another is refused ``busy``,
naming it and its owner, unless it comes from the same owner with ``preempt``. The
owner must hold ``lap/<cell>/alive/<owner>`` when the request arrives and when the motion
starts; a stop, or the owner's token vanishing, cancels every accepted motion that has
not started (result ``cancelled``) and stops the running one.
"""

from __future__ import annotations

import enum
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import rerun as rr
from pydantic import BaseModel

from lap_common.bus import keys, recording
from lap_common.bus.messages import (
    ErrorCode,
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
from lap_common.robot.checks import TrajectoryRejected
from lap_common.robot.iiwa14 import MAX_EXECUTION_S
from services.robot_sim.operator import (
    OperatorConfig,
    SimulatedOperator,
    orientation_target,
    path_target,
)
from services.robot_sim.scenarios import CorrectingHand
from services.robot_sim.scene import RobotLog
from services.robot_sim.sim import Mode, Recording, Simulator, WrenchSource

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
#: The robot's samples go to the Rerun recording in batches of at most this many.
RERUN_BATCH_MAX = 1000
#: How long a handler waits for the stepping thread to take a command, s (it takes one
#: every 4 ms of robot time; a command not taken by then is withdrawn, never run late).
COMMAND_TIMEOUT_S = 5.0
#: Requests waiting for the checker thread, at most (one motion is accepted at a time; the
#: rest are operator scripts' paths). More are refused ``busy``.
CHECK_QUEUE = 4
#: The owner of the simulated operator's ``place`` (OperatorScript names none; it needs no
#: token, and like any motion it is refused while another owner's motion is accepted).
OPERATOR_OWNER = "operator"


@dataclass(frozen=True)
class Options:
    """realtime : pace the simulation 1:1 with the wall clock (else as fast as possible
        while anything moves or is about to, and 1:1 while the robot is idle: a fast
        simulator standing still would only burn a core the rest of the cell needs)
    state_hz : state stream rate, Hz (250 by default, up to 1000)
    rerun_hz : rate of the robot's samples on the Rerun recording, Hz
    max_rate : not realtime: at most this many simulated seconds per wall second while
        anything moves (None: as fast as possible). For runs that mix the robot with what
        takes wall time, e.g. spoken commands: at 20x the 20 s eight is over in a second,
        before a command spoken during it is recognised.
    """

    realtime: bool = True
    state_hz: float = 250.0
    rerun_hz: float = 50.0
    max_rate: float | None = None

    def __post_init__(self) -> None:
        if not 1.0 <= self.state_hz <= 1000.0:
            raise ValueError(f"state rate must be in [1, 1000] Hz, got {self.state_hz}")
        if self.max_rate is not None and not 1.0 <= self.max_rate <= 1000.0:
            raise ValueError(f"the maximum rate must be in [1, 1000], got {self.max_rate:g}")


class WrenchInput:
    """The latest wrench from ``lap/<cell>/operator/wrench`` with a watchdog.

    A message acts for :data:`WRENCH_TIMEOUT_S` of wall time after it arrived (a haptic
    device streams at 100 Hz or more). A mode switch forgets it: a stream must be live in
    the new mode to push the arm, so the last message of a stream that pushed in
    impedance mode does not push the arm on in the free-drive that follows."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._force = np.zeros(3)
        self._torque = np.zeros(3)
        self._stamp = -np.inf  # monotonic wall time of the last message
        self._zero = (np.zeros(3), np.zeros(3))
        self.active = False  # a stream was live and has not gone quiet since

    def update(self, msg: OperatorWrench) -> None:
        with self._lock:
            self._force = np.asarray(msg.force, dtype=float)
            self._torque = np.asarray(msg.torque, dtype=float)
            self._stamp = time.monotonic()

    def forget(self) -> None:
        """Drop the latest message (a mode switch)."""
        with self._lock:
            self._stamp = -np.inf

    def fresh(self) -> bool:
        with self._lock:
            return time.monotonic() - self._stamp <= WRENCH_TIMEOUT_S

    def __call__(
        self, t: float, x: np.ndarray, v: np.ndarray, tool_z: np.ndarray, w: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            if time.monotonic() - self._stamp > WRENCH_TIMEOUT_S:
                return self._zero
            return self._force.copy(), self._torque.copy()


def state_fields(sim: Simulator, seq: int, stamp_s: float) -> dict[str, object]:
    """The fields of the :class:`RobotState` of ``sim`` now, in the message's order, as
    JSON values (published as they are, see :meth:`TypedPublisher.put_fields`)."""
    fields: dict[str, object] = {
        "schema_version": 1,
        "seq": seq,
        "stamp_s": stamp_s,
        "mode": MODE_NAMES[sim.mode].value,
    }
    fields.update(sim.state_snapshot())
    return fields


def to_msg(rec: Recording | Trajectory) -> TrajectoryMsg:
    """A recording as a message: positions, impedance flags, orientations (x, y, z, w) and,
    for an execution's samples, ``ref_t``."""
    if isinstance(rec, Recording):
        rec = Trajectory.from_arrays(
            rec.t, rec.y, rec.impedance, orientation=rec.orientation, ref_t=rec.ref_t
        )
    return TrajectoryMsg.from_trajectory(rec)


class Stage(enum.StrEnum):
    """Where an accepted request is (the words complete "execution 'A' of owner 'o' is")."""

    CHECKING = "being checked"
    QUEUED = "queued to start"
    RUNNING = "running"


#: What the stepping thread runs once a request is checked: the reply, or None when the
#: request was settled meanwhile (cancelled).
Start = Callable[[], BaseModel | None]


@dataclass(eq=False)
class Job:
    """One request on its way through the checker to the stepping thread.

    A *motion* (``motion_id`` set) is what arbitration is about; an operator script that
    only installs a hand (teach, correct) has none. ``reply`` is the query's deferred
    reply, settled exactly once (:meth:`RobotSim._settle`).
    """

    what: str  # "execution 'A'" / "operator script 's'", for messages
    check: Callable[[], Start]  # runs in the checker thread; raises RequestError
    motion_id: str | None = None
    owner: str | None = None
    needs_token: bool = False  # the owner must hold lap/<cell>/alive/<owner>
    exclusive: bool = False  # refused while any motion is accepted (teach)
    stage: Stage = Stage.CHECKING
    cancelled: str | None = None  # why, once cancelled (it never starts)
    started: bool = False
    settled: bool = False
    reply: Future[Any] = field(default_factory=Future)


@dataclass(frozen=True)
class Running:
    """The motion the simulator runs (from its start to its result)."""

    execution_id: str
    owner: str


def owner_refusal(owner: str) -> RequestError:
    token = keys.in_cell(keys.alive(owner), keys.current_cell())  # the whole key, cell too
    return RequestError(f"owner {owner!r} holds no liveliness token {token}", field="owner")


def bound_duration(traj: Trajectory, speed_scale: float, field_name: str) -> None:
    """Refuse at once what lasts longer than a work cycle (before it waits for a check)."""
    duration = float(traj.t[-1] - traj.t[0]) / speed_scale
    if duration > MAX_EXECUTION_S:
        raise RequestError(
            f"too long: {duration:.6g} s at speed scale {speed_scale:g}; the robot executes "
            f"at most {MAX_EXECUTION_S:.0f} s (a work cycle)",
            field=field_name,
        )


class RobotSim:
    """The service logic around one :class:`Simulator`."""

    def __init__(
        self, svc: Service, sim: Simulator, options: Options | None = None, record: bool = True
    ) -> None:
        self.svc = svc
        self._record_rerun = record
        self.sim = sim
        self.options = options or Options()
        #: acts on the arm (is one of the simulator's wrench sources) only while fresh
        self.wrench = WrenchInput()
        # handed to the stepping thread (append and popleft are atomic: no lock, and the
        # loop's check for work, 250 times per simulated second, costs nothing)
        self._commands: deque[tuple[Callable[[], Any], Future[Any]]] = deque()
        self._seq = 0
        self._state = svc.publisher(keys.ROBOT_STATE, RobotState)
        self._rec: rr.RecordingStream | None = None
        #: the robot's samples for the Rerun recording (the 3-D scene and the plots)
        self._robot_log = RobotLog(sim)
        self._rerun_flushed = time.monotonic()
        self._script: WrenchSource | None = None
        #: the arm's joints, copied by the stepping thread every few steps (seeds the checks)
        self._q_now = sim.data.qpos[:7].copy()
        #: set when the stepping thread failed: the process ends with a non-zero exit
        self.fault: BaseException | None = None
        # arbitration: everything below is guarded by _lock, held briefly, never blocking
        self._lock = threading.Lock()
        self._alive: set[str] = set()  # names holding lap/<cell>/alive/<name>
        self._jobs: list[Job] = []  # accepted, not started, not settled
        self._running: Running | None = None
        self._checks: queue.Queue[Job | None] = queue.Queue()
        # the owners' tokens first (those alive before robot-sim started are reported
        # too), then the keys that need them
        svc.watch_alive(keys.ALIVE_ALL, self._on_alive, history=True)
        svc.queryable(keys.ROBOT_MODE, ModeRequest, self.on_mode)
        svc.queryable(keys.ROBOT_EXECUTE, ExecuteRequest, self.on_execute)
        svc.queryable(keys.ROBOT_STOP, StopRequest, self.on_stop, allow_empty=True)
        svc.queryable(keys.ROBOT_RECORD, RecordRequest, self.on_record)
        svc.subscribe(keys.OPERATOR_WRENCH, OperatorWrench, self.on_wrench)
        svc.queryable(keys.OPERATOR_SCRIPT, OperatorScript, self.on_script)
        self._thread = threading.Thread(target=self._loop, name="robot-sim:step", daemon=True)
        self._checker = threading.Thread(
            target=self._check_loop, name="robot-sim:check", daemon=True
        )
        #: a mujoco.viewer handle, synced from the stepping thread (``--viewer``)
        self.viewer: Any = None

    # ----------------------------------------------------------- lifecycle

    def start(self) -> None:
        if self._record_rerun:
            try:
                # the learning service's blueprint shows robot-sim's views too
                self._rec = recording.open_recording("robot-sim", blueprint=False)
                self._robot_log.log_static(self._rec)
            except OSError as exc:
                log.warning("no Rerun recording: %s", exc)
        self._checker.start()
        self._thread.start()

    def join(self, timeout: float = 5.0) -> None:
        self._checks.put(None)
        self._thread.join(timeout)
        self._checker.join(timeout)
        if self._rec is not None:
            self._flush_rerun()
            recording.close_recording(self._rec)
            self._rec = None

    def _call(self, fn: Callable[[], Any], timeout: float = COMMAND_TIMEOUT_S) -> Any:
        """Run ``fn`` in the stepping thread between two steps; return its result.

        A command the stepping thread has not taken within ``timeout`` is withdrawn (it
        never runs after its caller gave up); one it has taken is waited for."""
        fut: Future[Any] = Future()
        self._commands.append((fn, fut))
        try:
            return fut.result(timeout)
        except TimeoutError:
            if not fut.cancel():  # it is running now: its outcome is the answer
                return fut.result()
            raise RequestError(
                f"robot-sim's control loop did not take the command within {timeout:g} s; "
                "nothing was done",
                code=ErrorCode.BUSY,
            ) from None

    # ----------------------------------------------------------- arbitration

    def _accepted(self) -> list[tuple[str, str, Stage, Job | None]]:
        """(execution id, owner, stage, job) of every accepted motion (under the lock)."""
        out: list[tuple[str, str, Stage, Job | None]] = []
        if self._running is not None:
            out.append((self._running.execution_id, self._running.owner, Stage.RUNNING, None))
        for job in self._jobs:
            if job.motion_id is not None and job.owner is not None:
                out.append((job.motion_id, job.owner, job.stage, job))
        return out

    def _admit(self, job: Job, preempt: bool = False) -> Future[Any]:
        """Accept ``job`` or refuse it (RequestError); queue its check. Never blocks."""
        with self._lock:
            if job.needs_token and job.owner is not None and job.owner not in self._alive:
                raise owner_refusal(job.owner)
            replaced: list[Job] = []
            for motion_id, owner, stage, other in self._accepted():
                if job.motion_id is not None and motion_id == job.motion_id:
                    raise RequestError(
                        f"execution {motion_id!r} is already {stage}; a new motion needs a "
                        "new execution_id",
                        field="execution_id",
                    )
                if job.motion_id is not None and preempt and owner == job.owner:
                    if other is not None:
                        replaced.append(other)
                    continue
                if job.motion_id is not None or job.exclusive:
                    raise RequestError(
                        f"busy: execution {motion_id!r} of owner {owner!r} is {stage}",
                        code=ErrorCode.BUSY,
                    )
            waiting = sum(1 for j in self._jobs if j.stage == Stage.CHECKING)
            if waiting >= CHECK_QUEUE:
                raise RequestError(
                    f"busy: {waiting} requests are waiting for their trajectory check; retry later",
                    code=ErrorCode.BUSY,
                )
            why = f"replaced by {job.motion_id!r} of the same owner before it started"
            for other in replaced:
                other.cancelled = why
                self._jobs.remove(other)
            self._jobs.append(job)
            self._checks.put(job)
        self._finish_cancelled(replaced, why)
        return job.reply

    def _cancel_where(self, which: Callable[[Job], bool], why: str) -> list[Job]:
        """Mark the accepted, not started requests ``which`` selects as cancelled (under the
        lock: from now on none of them can start); :meth:`_finish_cancelled` settles them."""
        with self._lock:
            gone = [j for j in self._jobs if which(j)]
            for job in gone:
                job.cancelled = why
                self._jobs.remove(job)
        return gone

    def _finish_cancelled(self, jobs: list[Job], why: str) -> None:
        """Answer cancelled requests and publish their motions' results (any thread but
        Zenoh's)."""
        for job in jobs:
            self._settle(job, error=RequestError(f"{job.what} was cancelled before it "
                                                 f"started: {why}"))  # fmt: skip
            if job.motion_id is not None:
                self._publish_result(
                    ExecutionResult(execution_id=job.motion_id, status="cancelled", message=why)
                )
                log.warning("%s cancelled before it started: %s", job.what, why)

    def _settle(
        self, job: Job, reply: BaseModel | None = None, error: BaseException | None = None
    ) -> None:
        """Complete ``job``'s deferred reply, once (later calls are ignored)."""
        with self._lock:
            if job.settled:
                return
            job.settled = True
            if job in self._jobs:
                self._jobs.remove(job)
        if error is not None:
            job.reply.set_exception(error)
        else:
            job.reply.set_result(reply)

    def _take(self, job: Job) -> bool:
        """At its start (stepping thread, under the lock): may ``job`` start? Marks it
        started; False if it was cancelled or settled meanwhile."""
        if job.cancelled is not None or job.settled or job.started:
            return False
        job.started = True
        if job in self._jobs:
            self._jobs.remove(job)
        return True

    # ----------------------------------------------------------- the checker

    def _check_loop(self) -> None:
        """Check the queued requests one at a time; hand each checked one to the stepping
        thread and settle its reply with what starting it gave."""
        while True:
            job = self._checks.get()
            if job is None:
                return
            with self._lock:
                if job.cancelled is not None or job.settled:
                    continue  # settled by whoever cancelled it
            try:
                start = job.check()
                with self._lock:
                    if job.cancelled is not None or job.settled:
                        continue
                    job.stage = Stage.QUEUED
                reply = self._call(start)
            except Exception as exc:  # noqa: BLE001 - handed to the reply: a RequestError is answered with its code, anything else is logged with its traceback and answered "internal"
                self._settle(job, error=exc)
                continue
            if reply is not None:
                self._settle(job, reply)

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
        except ValueError as exc:  # ControlConfig names the bad value
            raise RequestError(str(exc)) from None

        def apply() -> Mode:
            self.sim.control = new_control
            previous = self.sim.set_mode(mode)
            if previous != mode:
                self.wrench.forget()
                self._log_text(f"mode {previous} -> {mode}")
            return previous

        previous = self._call(apply)
        return ModeReply(mode=req.mode, previous=MODE_NAMES[previous])

    def on_execute(self, req: ExecuteRequest) -> Future[Any]:
        """Arbitrate at once; the reply follows when the motion has started (or failed)."""
        if req.mode == RobotMode.FREE_DRIVE:  # nothing follows a reference in free-drive
            raise RequestError(
                "a trajectory cannot be executed in free-drive; use position or impedance",
                field="mode",
            )
        traj = req.trajectory.trajectory
        bound_duration(traj, req.speed_scale, "trajectory")
        mode = MODES[req.mode]
        eid = req.execution_id
        quat = traj.orientation  # None: the tool pointing down

        def check() -> Start:  # checker thread
            try:
                t, y = self.sim.check_trajectory(
                    traj.t, traj.y, req.speed_scale, q_start=self._q_now, orientation=quat
                )
            except TrajectoryRejected as exc:
                raise RequestError(f"trajectory rejected: {exc}", field="trajectory") from None

            def start() -> ExecuteReply | None:  # stepping thread
                duration = self._start_motion(job, t, y, mode, orientation=quat,
                                              clock_scale=req.speed_scale)  # fmt: skip
                if duration is None:
                    return None
                return ExecuteReply(execution_id=eid, result_key=keys.robot_execution(eid),
                                    expected_duration_s=duration)  # fmt: skip

            return start

        job = Job(f"execution {eid!r}", check, motion_id=eid, owner=req.owner, needs_token=True)
        return self._admit(job, req.preempt)

    def _start_motion(
        self,
        job: Job,
        t: np.ndarray,
        y: np.ndarray,
        mode: Mode,
        hand_off: bool = False,
        *,
        orientation: np.ndarray | None = None,
        clock_scale: float = 1.0,
    ) -> float | None:
        """Start a checked motion (stepping thread): its duration, s, or None if it was
        cancelled meanwhile. The owner's token is checked again here: nothing starts that
        its owner no longer wants. ``hand_off``: the simulated operator lets go first.
        ``orientation``: the path's (as checked); ``clock_scale``: its speed scale (``t``
        is divided by it already), for the executed samples' ``ref_t``."""
        assert job.motion_id is not None and job.owner is not None
        previous: Running | None = None
        lost: str | None = None
        with self._lock:
            if not self._take(job):
                return None
            if job.needs_token and job.owner not in self._alive:
                job.cancelled = lost = f"owner {job.owner!r} went away before it started"
            else:
                previous = self._running
                self._running = Running(job.motion_id, job.owner)
        if lost is not None:
            self._finish_cancelled([job], lost)
            return None
        if hand_off:
            self._release_hand()
        before = self.sim.mode
        if before != mode:
            self.sim.set_mode(mode)
        try:
            ref = self.sim.execute(t, y, job.motion_id, orientation=orientation,
                                   clock_scale=clock_scale)  # fmt: skip
        except TrajectoryRejected as exc:  # planned from where the arm is now, and refused
            if before != mode:
                self.sim.set_mode(before)
            with self._lock:
                self._running = previous
            raise RequestError(f"trajectory rejected at its start: {exc}",
                               field="trajectory") from None  # fmt: skip
        self._log_text(f"execute {job.motion_id} of {job.owner} ({ref.duration_s:.2f} s)")
        return ref.duration_s

    def on_stop(self, req: StopRequest) -> StopReply:
        """Always wins: cancels every accepted request that has not started (at once, under
        the lock), then decelerates the running motion to a hold."""
        why = f"stop ({req.reason or 'requested'})"
        cancelled = self._cancel_where(lambda _job: True, why)
        self._finish_cancelled(cancelled, why)

        def stop() -> tuple[str | None, str | None]:
            ref = self.sim.reference
            with self._lock:
                started = self._running
            if ref is None or not self.sim.stop(why):
                return None, None
            self._log_text(why, "WARN")
            # a motion started but waiting for the one it pre-empts to come to rest is
            # cancelled by the simulator's stop: it never moved
            waiting = started.execution_id if started is not None else None
            return ref.execution_id, None if waiting == ref.execution_id else waiting

        running, handover = self._call(stop)
        ids = tuple(j.motion_id for j in cancelled if j.motion_id is not None)
        if handover is not None:
            ids += (handover,)
        return StopReply(stopped=running is not None or bool(ids), execution_id=running,
                         cancelled=ids)  # fmt: skip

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

    def on_script(self, req: OperatorScript) -> OperatorScriptReply | Future[Any]:
        """Give the simulated operator a path to teach or to correct toward (or cancel).

        The hand never moves the arm behind a motion's back: ``place`` is a motion (owner
        :data:`OPERATOR_OWNER`, refused ``busy`` while another is accepted) and ``teach``
        is refused while any motion is accepted. ``correct`` pushes only while the robot
        is in impedance mode, which the motion's owner chooses; ``cancel`` (let go) is
        always allowed."""
        config = OperatorConfig(max_force_n=req.max_force_n, delay_s=req.delay_s, seed=req.seed,
                                max_torque_nm=req.max_torque_nm)  # fmt: skip
        if req.kind == "cancel" or req.path is None:

            def let_go() -> OperatorScriptReply:
                self._release_hand()
                self._log_text(f"operator script {req.script_id}: cancelled")
                return OperatorScriptReply(script_id=req.script_id, starts_at_s=self.sim.time)

            reply: OperatorScriptReply = self._call(let_go)
            return reply
        path = req.path.trajectory
        if path.dims != 3:
            raise RequestError(f"the path must be 3-D, got {path.dims} columns", field="path")
        bound_duration(path, 1.0, "path")
        if req.kind == "place":
            return self._place(req.script_id, path)

        def check() -> Start:  # checker thread: the hand takes the arm along it
            try:
                self.sim.check_trajectory(path.t, path.y, q_start=self._q_now, approach=False,
                                          orientation=path.orientation)  # fmt: skip
            except TrajectoryRejected as exc:
                raise RequestError(f"path rejected: {exc}", field="path") from None
            return install

        def install() -> OperatorScriptReply | None:  # stepping thread
            with self._lock:
                if job.exclusive and (busy := self._accepted()):
                    motion_id, owner, stage, _ = busy[0]
                    raise RequestError(
                        f"busy: execution {motion_id!r} of owner {owner!r} is {stage}",
                        code=ErrorCode.BUSY,
                    )
                if not self._take(job):
                    return None
            self._release_hand()
            now = self.sim.time
            quat, frame = path.orientation, self.sim.controller.tcp.R
            if req.kind == "teach":
                t0 = now + req.start_in_s
                end = t0 + path.duration_s
                turn = None if quat is None else orientation_target(path.t, quat, t0)
                hand: WrenchSource = SimulatedOperator(
                    path_target(path.t, path.y, t0), now, end + config.onset_s, config, turn, frame
                ).wrench
                out = OperatorScriptReply(script_id=req.script_id, starts_at_s=t0, ends_at_s=end)
            else:
                target = path_target(path.t, path.y)
                turn = None if quat is None else orientation_target(path.t, quat)
                hand = CorrectingHand(self.sim, lambda s: target(s), config, turn)  # type: ignore[arg-type, return-value]
                out = OperatorScriptReply(script_id=req.script_id, starts_at_s=now)
            self._script = hand
            self.sim.wrench_sources.append(hand)
            self._log_text(f"operator script {req.script_id}: {req.kind}")
            return out

        job = Job(f"operator script {req.script_id!r}", check, exclusive=req.kind == "teach")
        return self._admit(job)

    def _place(self, script_id: str, path: Trajectory) -> Future[Any]:
        """The operator puts the tool at ``path``'s first point: an approach in position
        mode (the hand guiding the arm there), then a short hold, as execution
        ``script_id`` of owner :data:`OPERATOR_OWNER`."""
        hold_t = np.linspace(0.0, 0.5, 26)
        hold_y = np.repeat(path.y[:1], hold_t.size, axis=0)
        quat = path.orientation
        hold_q = None if quat is None else np.repeat(quat[:1], hold_t.size, axis=0)

        def check() -> Start:  # checker thread
            try:
                t, y = self.sim.check_trajectory(hold_t, hold_y, q_start=self._q_now,
                                                 orientation=hold_q)  # fmt: skip
            except TrajectoryRejected as exc:
                raise RequestError(f"cannot place the tool there: {exc}", field="path") from None

            def start() -> OperatorScriptReply | None:  # stepping thread
                now = self.sim.time
                duration = self._start_motion(job, t, y, Mode.POSITION, hand_off=True,
                                              orientation=hold_q)  # fmt: skip
                if duration is None:
                    return None
                return OperatorScriptReply(script_id=script_id, starts_at_s=now,
                                           ends_at_s=now + duration)  # fmt: skip

            return start

        job = Job(f"execution {script_id!r}", check, motion_id=script_id, owner=OPERATOR_OWNER)
        return self._admit(job)

    def _release_hand(self) -> None:
        """The simulated operator lets go (stepping thread)."""
        if self._script is not None:
            self.sim.wrench_sources.remove(self._script)
            self._script = None

    def on_wrench(self, msg: OperatorWrench, _key: str) -> None:
        self.wrench.update(msg)

    def _on_alive(self, name: str, alive: bool) -> None:  # zenoh thread: never block
        if alive:
            with self._lock:
                self._alive.add(name)
            return
        with self._lock:
            self._alive.discard(name)
        why = f"owner {name!r} went away (crashed or lost its connection)"
        # from here on none of its accepted motions can start
        gone = self._cancel_where(lambda job: job.owner == name, why)

        def stop_what_it_owns() -> None:  # stepping thread
            self._finish_cancelled(gone, why)
            with self._lock:
                running = self._running
            if running is None or running.owner != name:
                return
            if not self.sim.stop(f"{why}: stopped and holding"):
                return
            log.warning("execution %s: %s", running.execution_id, why)
            self._log_text(f"stop: {why}", "WARN")

        self._commands.append((stop_what_it_owns, Future()))

    # ----------------------------------------------------------- stepping

    def _loop(self) -> None:
        try:
            self._step_loop()
        except BaseException as exc:  # a fault of the control loop: the process must end
            log.critical("robot-sim's stepping thread failed; ending the process", exc_info=exc)
            self.fault = exc
            self.svc.stop()
        finally:
            self._drain_commands()

    def _step_loop(self) -> None:
        sim, opts = self.sim, self.options
        state_every = max(1, round(1.0 / (opts.state_hz * sim.dt)))
        rerun_every = max(1, round(1.0 / (opts.rerun_hz * sim.dt)))
        batch = 4  # steps between command checks and pacing (4 ms)
        start_wall = time.monotonic()
        start_sim = sim.time
        was_rate: float | None = 1.0
        steps = 0
        while not self.svc.stopping:
            self._run_commands()
            for _ in range(batch):
                sim.step()
                steps += 1
                if steps % state_every == 0:
                    self._publish_state()
                if steps % rerun_every == 0 and self._rec is not None:
                    self._buffer_rerun()
            self._q_now = sim.data.qpos[:7].copy()
            self._watchdog()
            self._publish_results()
            if self.viewer is not None and steps % 16 == 0:
                self.viewer.sync()
            # simulated seconds per wall second: 1 in real time and while idle, else the
            # cap (None: unpaced)
            rate = 1.0 if opts.realtime or self._idle() else opts.max_rate
            if rate != was_rate:  # pace from here on, at the new rate
                start_wall, start_sim = time.monotonic(), sim.time
            was_rate = rate
            if rate is not None:
                ahead = (sim.time - start_sim) / rate - (time.monotonic() - start_wall)
                if ahead > 0:
                    time.sleep(ahead)
                elif ahead < -0.5:  # fell behind (loaded machine): do not try to catch up
                    start_wall = time.monotonic() - (sim.time - start_sim) / rate

    def _idle(self) -> bool:
        """Nothing moves or is about to: no motion (running, handed over, or accepted and
        being checked), no recording, no simulated or streamed hand (stepping thread)."""
        sim = self.sim
        with self._lock:
            waiting = self._running is not None or bool(self._jobs)
        return (
            not waiting
            and sim.reference is None
            and sim._pending is None
            and not sim.recording
            and self._script is None
            and not self.wrench.fresh()
        )

    def _run_commands(self) -> None:
        """Run what the handlers handed over. A RequestError is the caller's answer; any
        other exception is a fault of the robot: the caller is told, and it ends the loop."""
        commands = self._commands
        while commands:
            fn, fut = commands.popleft()
            if not fut.set_running_or_notify_cancel():
                continue  # withdrawn by a caller that gave up: never run late
            try:
                fut.set_result(fn())
            except RequestError as exc:
                fut.set_exception(exc)
            except BaseException as exc:
                fut.set_exception(exc)
                raise

    def _drain_commands(self) -> None:
        """The loop has ended: what is still queued is answered, not run."""
        commands = self._commands
        while commands:
            _, fut = commands.popleft()
            if fut.set_running_or_notify_cancel():
                fut.set_exception(RequestError("robot-sim is shutting down; nothing was done",
                                               code=ErrorCode.BUSY))  # fmt: skip

    def _watchdog(self) -> None:
        """Note when a wrench stream that guided the arm in free-drive goes quiet.

        Nothing needs switching: free-drive holds the arm by itself once nobody pushes
        (the enabling-switch rule, :data:`~services.robot_sim.control.FREEDRIVE_RELEASE_S`
        after the last push), so a quiet stream leaves the arm where it was and a stream
        that starts again moves it again.

        The input is one of the simulator's wrench sources only while a stream is fresh
        (it starts acting within a batch, 4 ms, of its first message): an arm nobody
        pushes spends nothing per step on it."""
        fresh = self.wrench.fresh()
        sources = self.sim.wrench_sources
        if fresh != (self.wrench in sources):
            if fresh:
                sources.append(self.wrench)
            else:
                sources.remove(self.wrench)
        if fresh:
            self.wrench.active = self.sim.mode == Mode.FREEDRIVE
        elif self.wrench.active:
            self.wrench.active = False
            log.warning("operator wrench stream went quiet in free-drive: holding")
            self._log_text("wrench stream quiet: holding", "WARN")

    def _publish_state(self) -> None:
        # every value comes from the simulator: serialised without building the model
        self._state.put_fields(state_fields(self.sim, self._seq, time.time()))
        self._seq += 1

    def _publish_results(self) -> None:
        while self.sim.finished:
            done = self.sim.finished.pop(0)
            executed = to_msg(done.executed) if done.executed.t.size >= 2 else None
            with self._lock:
                if self._running is not None and self._running.execution_id == done.execution_id:
                    self._running = None
            self._publish_result(
                ExecutionResult(
                    execution_id=done.execution_id,
                    status=done.status,
                    message=done.message,
                    executed=executed,
                )
            )

    def _publish_result(self, result: ExecutionResult) -> None:
        self.svc.put(keys.robot_execution(result.execution_id), result)
        self._log_text(f"execution {result.execution_id} {result.status}")

    # ----------------------------------------------------------- rerun

    def _log_text(self, text: str, level: str = "INFO") -> None:
        log.info("%s", text)
        if self._rec is not None:
            self._rec.set_time(recording.TIME, duration=self.sim.time)
            recording.log_command(self._rec, f"robot-sim: {text}", level)

    def _buffer_rerun(self) -> None:
        n = self._robot_log.sample()
        # a second of robot time at least, half a second of wall time at least (unpaced,
        # the loop runs many times faster: each flush costs about a millisecond)
        if n >= 50 and (n >= RERUN_BATCH_MAX or time.monotonic() - self._rerun_flushed >= 0.5):
            self._flush_rerun()

    def _flush_rerun(self) -> None:
        self._rerun_flushed = time.monotonic()
        if self._rec is None:
            return
        log = self._robot_log
        drawn = [(t, x) for t, x, drawing in log.pending_tcp() if drawing]
        log.flush(self._rec)
        if drawn:
            self._rec.set_time(recording.TIME, duration=drawn[-1][0])
            self._rec.log(
                recording.entity("path3d", "pen trace"),
                rr.Points3D([x for _, x in drawn], radii=0.0005),
            )
