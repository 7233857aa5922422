"""The production executor on the Zenoh backbone (phase 3).

``run`` is answered as soon as the skill's version is fetched from the learning service
(a few ms; an unknown skill or version is refused in the reply): ``accepted``, the run id,
state ``planning``. The reply is deferred (a Future), so the query worker is free at once
for ``halt`` and ``status``. The run's own thread then plans the fastest timing within
the joint limits (:mod:`services.executor.scaling`; or the requested speed-up, never
less) and executes it feed-forward in position mode for the requested number of cycles.
The plan, every cycle and the end of the run (or why it failed: a typed code and a
message) are published on ``lap/<cell>/production/event``;
``status`` answers at any time with the latest run. ``halt`` (query or voice command)
always wins: it cancels a run still being planned or waiting to start, and stops the
robot at once; it needs neither the learning service nor a run in progress.

Zenoh callbacks only hand items over: execution results arrive through one subscription
on ``lap/<cell>/robot/execution/*`` (decoded in the runtime's worker) and are dispatched by
execution id to the cycle waiting for them. The executor never pre-empts another owner's
motion: a robot that answers ``busy`` fails the cycle with a message naming it.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError, RequestError, Service
from lap_common.core.rotation import geodesic_deg, nlerp_resample
from lap_common.core.trajectory import Trajectory
from lap_common.robot.iiwa14 import JOINT_SPEED, VELOCITY_MARGIN, implausible_state
from lap_common.robot.silence import ROBOT_SILENCE_S, check_limit, overslept, robot_silence
from services.executor import scaling

log = logging.getLogger("lap.executor")

#: The path is run through the IK at this rate of its own (demonstration) time, Hz.
PLAN_RATE_HZ = 50.0
#: The trajectory sent to the robot, Hz.
EXEC_RATE_HZ = 500.0
#: How long a cycle waits for its result beyond 20x the motion's expected duration, s.
RESULT_MARGIN_S = 30.0
#: Timeout of the query to the learning service for the skill's trajectory, s (the run's
#: reply waits for it: below a client's usual 5 s).
FETCH_TIMEOUT_S = 4.0
#: Timeout of an execute query (the robot checks the trajectory before it replies), s.
EXECUTE_TIMEOUT_S = 30.0
#: The robot driver whose liveliness the executor watches.
ROBOT = "robot-sim"
#: Lines of a skill's production log in the recording (the latest).
MAX_PRODUCTION_LINES = 50
#: The robot refuses a trajectory whose joints would move faster than this fraction of
#: the datasheet speeds; plans stay 2 % below it.
ROBOT_SPEED_FRACTION = VELOCITY_MARGIN


@dataclass(frozen=True)
class Plan:
    skill: str
    version: int
    path: Trajectory  # the skill's trajectory in its own timing
    scaling: scaling.Scaling
    trajectory: Trajectory  # T: what the robot executes


def plan(
    skill: str,
    version: int,
    path: Trajectory,
    ik: Any,
    seed: np.ndarray,
    *,
    margin: float = 0.8,
    method: scaling.Method = "optimal",
    speed: float | None = None,
    robot_speed: float = ROBOT_SPEED_FRACTION,
) -> Plan:
    """Plan T for ``path`` (pure but for the IK callable; a full-pose path uses the robot
    layer's IK).

    ``speed`` (the speed-up over the path's own timing) with ``method`` as in
    :func:`scaling.time_scale`: reached exactly, or :class:`scaling.SpeedOutOfReachError`.

    The joint limits are checked on the path sampled at :data:`PLAN_RATE_HZ` of its own
    time, and T is made from those very samples (linear between them), so that nothing
    between them (a wiggle the samples miss) runs faster than planned. The joint speeds
    stay below ``robot_speed`` of the datasheet's whatever ``margin`` asks (the robot
    refuses faster trajectories).

    A full-pose skill (``path.orientation``) is planned and executed with its orientation:
    the joint path holds the tool in it, and T carries it.
    """
    n = max(20, int(np.ceil(path.duration_s * PLAN_RATE_HZ)) + 1)
    s = np.linspace(0.0, path.duration_s, n)
    y = np.column_stack([np.interp(s, path.t, path.y[:, j]) for j in range(path.dims)])
    quat = None if path.orientation is None else nlerp_resample(s, path.t, path.orientation)
    q = scaling.joint_path(y, seed, None if quat is not None else ik, orientation=quat)
    vmax = JOINT_SPEED * min(1.0, 0.98 * robot_speed / margin)
    sc = scaling.time_scale(s, q, margin=margin, method=method, speed=speed, vmax=vmax)
    yt = sc.resample(y, s, EXEC_RATE_HZ)
    t = np.linspace(0.0, sc.duration_s, yt.shape[0])
    qt = None
    if quat is not None:  # the same time map on the (sign-continuous) quaternions: nlerp
        qt = sc.resample(quat, s, EXEC_RATE_HZ)
        qt /= np.linalg.norm(qt, axis=1, keepdims=True)
    return Plan(skill, version, path, sc, Trajectory.from_arrays(t, yt, orientation=qt))


def tracking_error_deg(executed: Trajectory, target: Trajectory) -> tuple[float, float] | None:
    """RMS and max orientation error (geodesic) of the executed run from T, degrees, at
    the same times; None when T has no orientation (or the run recorded none)."""
    if target.orientation is None or executed.orientation is None:
        return None
    inside = executed.t <= target.t[-1]
    ref = nlerp_resample(executed.t[inside], target.t, target.orientation)
    err = geodesic_deg(executed.orientation[inside], ref)
    return float(np.sqrt(np.mean(err**2))), float(err.max())


def tracking_error_mm(executed: Trajectory, target: Trajectory) -> tuple[float, float]:
    """RMS and max distance of the executed path from T at the same times, mm."""
    inside = executed.t <= target.t[-1]
    te, ye = executed.t[inside], executed.y[inside]
    ref = np.column_stack([np.interp(te, target.t, target.y[:, j]) for j in range(target.dims)])
    err = np.linalg.norm(ye - ref, axis=1)
    return float(np.sqrt(np.mean(err**2)) * 1000.0), float(err.max() * 1000.0)


#: States in which a run holds the executor (a new ``run`` is refused as busy).
ACTIVE: frozenset[m.ProductionState] = frozenset({"planning", "running"})


@dataclass
class _Run:
    """One production run's bookkeeping (guarded by the executor's lock)."""

    run_id: str
    cmd: m.ProductionCommand
    skill: str
    state: m.ProductionState = "planning"
    version: int | None = None
    plan: Plan | None = None
    cycles_done: int = 0
    execution_id: str | None = None
    message: str = ""
    #: set by halt: nothing more is sent to the robot for this run
    cancel: threading.Event = field(default_factory=threading.Event)

    @property
    def active(self) -> bool:
        return self.state in ACTIVE


class _CancelledError(Exception):
    """The run was halted while it was being prepared (internal control flow)."""


class Executor:
    """Phase 3 on the bus: ``svc`` is a :class:`Service` (or anything with its API, e.g.
    the in-process fake bus's), ``ik(target (3,) m, seed (7,) rad, iterations) -> q (7,)``
    the robot's inverse kinematics, ``seed`` (7,) rad its posture when no state came yet;
    ``robot_silence_s``: a cycle whose robot sends no state this long fails and the robot
    is told to stop (:func:`~lap_common.robot.silence.robot_silence`; None: not watched,
    for a test's robot that sends no states)."""

    def __init__(
        self,
        svc: Service,
        ik: Any,
        seed: np.ndarray,
        *,
        result_margin_s: float = RESULT_MARGIN_S,
        robot: str = ROBOT,
        robot_silence_s: float | None = ROBOT_SILENCE_S,
    ) -> None:
        self.svc = svc
        self.ik = ik
        self.seed = seed
        self.result_margin_s = result_margin_s
        self.robot_silence_s = check_limit(robot_silence_s)
        self._lock = threading.Lock()
        self._run: _Run | None = None
        self._runs = 0
        self._events: deque[m.ProductionEvent] = deque(maxlen=100)
        #: the production log of each skill version in the recording (its last lines)
        self._production_lines: dict[str, list[str]] = {}
        self._q_now: np.ndarray | None = None
        #: execution id -> the queue of the cycle waiting for its result
        self._waiting: dict[str, queue.SimpleQueue[m.ExecutionResult]] = {}
        #: set while the robot's liveliness token is gone (a cycle in progress fails at once)
        self._robot_lost = threading.Event()
        self._robot = robot
        # everything a run needs is declared before the command queryable serves a run
        self._pub = svc.publisher(keys.PRODUCTION_EVENT, m.ProductionEvent)
        svc.subscribe(keys.ROBOT_EXECUTION_ALL, m.ExecutionResult, self.on_result)
        svc.subscribe(keys.ROBOT_STATE, m.RobotState, self.on_state)
        svc.watch_alive(keys.alive(robot), self._on_robot_alive)
        svc.subscribe(keys.SPEECH_COMMAND, m.SpeechCommand, self.on_speech)
        svc.queryable(keys.PRODUCTION_COMMAND, m.ProductionCommand, self.on_command)

    @property
    def running(self) -> bool:
        with self._lock:
            return self._run is not None and self._run.active

    # ---------------------------------------------------------------- streams (workers)

    def on_state(self, st: m.RobotState, _key: str) -> None:
        why = implausible_state(np.array(st.q), np.array(st.ee_position))
        if why is not None:
            raise RequestError(f"robot state refused: {why}")
        self._q_now = np.array(st.q)

    def on_result(self, res: m.ExecutionResult, key: str) -> None:
        """Every execution result (decoded by the runtime's worker): to the cycle that
        waits for it, if any (other owners' results are not ours)."""
        if keys.last_chunk(key) != res.execution_id:
            raise RequestError(f"the result on {key} names execution {res.execution_id!r}")
        with self._lock:
            waiting = self._waiting.get(res.execution_id)
        if waiting is not None:
            waiting.put(res)

    def _on_robot_alive(self, _name: str, alive: bool) -> None:  # zenoh thread: never block
        if alive:
            self._robot_lost.clear()
        else:
            log.warning("%s went away", self._robot)
            self._robot_lost.set()

    def on_speech(self, cmd: m.SpeechCommand, _key: str) -> None:
        if cmd.command == m.VoiceCommand.HALT:
            self.halt("voice command halt")

    # ---------------------------------------------------------------- commands

    def on_command(self, cmd: m.ProductionCommand) -> m.ProductionReply | Future[m.ProductionReply]:
        if cmd.command == "halt":
            return self.halt("halt query")
        if cmd.command == "status":
            return self.status()
        return self.start(cmd)

    def status(self, **extra: Any) -> m.ProductionReply:
        """The latest run (its plan once planned) and the latest events."""
        with self._lock:
            run = self._run
            events = tuple(self._events)
            if run is None:
                return m.ProductionReply(events=events, **extra)
            fig = _figures(run)
            return m.ProductionReply(
                run_id=run.run_id,
                state=run.state,
                execution_id=run.execution_id,
                skill=run.skill,
                version=run.version,
                cycles=run.cmd.cycles,
                cycles_done=run.cycles_done,
                duration_s=fig.get("cycle_time_s"),
                speedup=fig.get("speedup"),
                max_speedup=fig.get("max_speedup"),
                binding=fig.get("binding", ""),
                peak_velocity_ratio=fig.get("peak_velocity_ratio"),
                peak_acceleration_ratio=fig.get("peak_acceleration_ratio"),
                within_limits=fig.get("within_limits"),
                running=run.active,
                events=events,
                **extra,
            )

    def start(self, cmd: m.ProductionCommand) -> Future[m.ProductionReply]:
        """Accept a run: the reply is deferred only until the skill's version is fetched
        (an unknown skill or version is refused in it); planning and the cycles go on in
        the run's own thread, the query worker is free at once (halt and status)."""
        if cmd.skill is None:  # the message's validator makes this unreachable
            raise RequestError("skill: required for run", field="skill")
        with self._lock:
            if self._run is not None and self._run.active:
                r = self._run
                raise RequestError(f"a production run is in progress (run {r.run_id} of skill "
                                   f"{r.skill!r}, {r.state}); halt it first",
                                   code=m.ErrorCode.BUSY)  # fmt: skip
            self._runs += 1
            run = _Run(f"prod-{cmd.skill}-{int(time.time())}-{self._runs}", cmd, cmd.skill)
            self._run = run
        reply: Future[m.ProductionReply] = Future()
        threading.Thread(target=self._work, args=(run, reply), name=f"executor:{run.run_id}",
                         daemon=True).start()  # fmt: skip
        return reply

    def halt(self, reason: str) -> m.ProductionReply:
        """Cancel the run (if one is planning or waiting to start, it never moves the robot)
        and stop the robot, whatever it is doing."""
        with self._lock:
            run = self._run
            was = run.state if run is not None else None
            if run is not None and run.active:
                run.cancel.set()
                if run.state == "planning":
                    run.state = "cancelled"
                    run.message = f"cancelled while planning ({reason})"
        if run is not None and was == "planning":
            self._publish(run, "finished")
            log.warning("halt (%s): run %s cancelled while planning", reason, run.run_id)
        try:
            stop = self.svc.request(keys.ROBOT_STOP, m.StopRequest(reason=reason), m.StopReply)
        except (RemoteError, NoReplyError) as exc:
            why = exc.reply.message if isinstance(exc, RemoteError) else "it does not answer"
            if was not in ACTIVE:
                raise RequestError(f"halt: could not stop the robot: {why}") from None
            log.error("halt (%s): could not stop the robot: %s", reason, why)
            return self.status(halted=True, message=f"{run.message if run else ''}; the robot "
                               f"could not be stopped: {why}")  # fmt: skip
        log.warning("halt (%s): robot was %s", reason, "moving" if stop.stopped else "still")
        if was == "planning":
            text = "cancelled while planning"
        elif was == "running":
            text = "stopped the run" + (f" (execution {stop.execution_id})"
                                        if stop.execution_id else " between cycles")  # fmt: skip
        else:
            text = "the robot was moving: stopped" if stop.stopped else "nothing was moving"
        return self.status(halted=stop.stopped or was in ACTIVE, message=text)

    def _stop_robot(self, reason: str) -> None:
        try:
            self.svc.request(keys.ROBOT_STOP, m.StopRequest(reason=reason), m.StopReply)
        except (RemoteError, NoReplyError) as exc:
            log.error("stopping the robot: %s", exc)

    # ---------------------------------------------------------------- the run's thread

    def _work(self, run: _Run, reply: Future[m.ProductionReply]) -> None:
        try:
            try:
                version, path = self._fetch(run.skill, run.cmd.version)
            except RequestError as exc:
                with self._lock:
                    if run.active:  # (a halt may have cancelled it meanwhile)
                        run.state, run.message = "failed", str(exc)
                reply.set_exception(exc)  # refused in the reply: no event, nothing started
                return
            with self._lock:
                run.version = version
            log.info("production %s of %s L%d accepted: planning", run.run_id, run.skill, version)
            reply.set_result(self.status(message=f"accepted: run {run.run_id} is planning; the "
                                         f"plan and cycles follow on {keys.PRODUCTION_EVENT}"
                                         if run.active else run.message))  # fmt: skip
            self._plan(run, path)
            self._cycles(run)
        except _CancelledError:
            log.info("run %s: halted before it started; nothing sent to the robot", run.run_id)
        except RequestError as exc:
            self._finish(run, "failed", str(exc), exc.code)
        except Exception as exc:  # a bug: logged with its traceback, reported as internal
            log.exception("run %s failed", run.run_id)
            if not reply.done():
                reply.set_exception(exc)
            self._finish(run, "failed", f"internal error: {exc}", m.ErrorCode.INTERNAL)

    def _plan(self, run: _Run, path: Trajectory) -> None:
        cmd = run.cmd
        assert run.version is not None
        with self._lock:
            if run.cancel.is_set():
                raise _CancelledError
        seed = self._q_now if self._q_now is not None else self.seed
        method: scaling.Method = cmd.scaling if cmd.optimize_speed else "uniform"
        speed = cmd.speed if cmd.optimize_speed else 1.0
        try:
            p = plan(run.skill, run.version, path, self.ik, seed, margin=cmd.margin,
                     method=method, speed=speed)  # fmt: skip
        except scaling.SpeedOutOfReachError as exc:
            if not cmd.optimize_speed:
                raise RequestError(f"the demonstration's own timing exceeds the joint limits "
                                   f"({exc.binding} binds; the fastest is {exc.fastest:.2f}x)",
                                   field="optimize_speed") from None  # fmt: skip
            raise RequestError(str(exc), field="speed") from None
        sc = p.scaling
        if not sc.within_limits:
            raise RequestError(
                f"no timing within the joint limits was found ({sc.binding}: "
                f"peaks v {sc.peak_velocity:.2f}, a {sc.peak_acceleration:.2f})"
            )
        with self._lock:
            if run.cancel.is_set():
                raise _CancelledError
            run.plan = p
            run.state = "running"
        log.info("production %s: %.2f s per cycle, %.2fx (fastest %.2fx), binding %s, %d "
                 "cycle(s)", run.run_id, sc.duration_s, sc.speedup, sc.max_speedup, sc.binding,
                 cmd.cycles)  # fmt: skip
        self._rerun_plan(run, p)  # before the robot moves: rerun's first use costs a second
        self._publish(run, "planned")

    def _fetch(self, skill: str, version: int | None) -> tuple[int, Trajectory]:
        try:
            get = m.LearningCommand(m.GetSkillRequest(skill=skill, version=version))
            rep = self.svc.request(keys.LEARNING_COMMAND, get, m.LearningReply,
                                   timeout=FETCH_TIMEOUT_S)  # fmt: skip
        except RemoteError as exc:
            raise RequestError(f"skill: {exc.reply.message}", code=exc.reply.code,
                               field="skill") from None  # fmt: skip
        except NoReplyError:
            raise RequestError("the learning service does not answer") from None
        if rep.trajectory is None or not rep.skills:
            raise RequestError(f"skill {skill!r} has no trajectory", field="skill")
        v = version if version is not None else rep.skills[0].version
        return v, rep.trajectory.trajectory

    def _cycles(self, run: _Run) -> None:
        p = run.plan
        assert p is not None
        traj = m.TrajectoryMsg.from_trajectory(p.trajectory)
        cycles = run.cmd.cycles
        for c in range(1, cycles + 1):
            ev = self._one_cycle(run, p, traj, f"{run.run_id}-c{c}", c)
            if ev is None:  # halted before this cycle was sent
                self._finish(run, "stopped" if run.cycles_done else "cancelled",
                             f"halted after {run.cycles_done} of {cycles} cycle(s)")  # fmt: skip
                return
            self._rerun(p, ev)
            if ev.status != "completed":
                state: m.ProductionState = (
                    "failed" if ev.status == "failed" else
                    "cancelled" if ev.status == "cancelled" and not run.cycles_done else "stopped"
                )  # fmt: skip
                self._finish(run, state, ev.message, ev.code)
                return
        self._finish(run, "completed", f"{cycles} cycle(s) completed")

    def _one_cycle(
        self, run: _Run, p: Plan, traj: m.TrajectoryMsg, execution_id: str, c: int
    ) -> m.ProductionEvent | None:
        """One cycle: execute T, wait for its result; the cycle's event (also published),
        or None when the run was halted before anything was sent."""
        results: queue.SimpleQueue[m.ExecutionResult] = queue.SimpleQueue()
        with self._lock:
            if run.cancel.is_set():
                return None
            self._waiting[execution_id] = results
            run.execution_id = execution_id
        try:
            req = m.ExecuteRequest(
                execution_id=execution_id, trajectory=traj, owner=self.svc.name
            )  # never pre-empts: preempt stays False
            try:
                rep = self.svc.request(keys.ROBOT_EXECUTE, req, m.ExecuteReply,
                                       timeout=EXECUTE_TIMEOUT_S)  # fmt: skip
            except RemoteError as exc:
                if exc.reply.code == m.ErrorCode.BUSY:
                    why = (f"the robot is busy with another motion ({exc.reply.message}); "
                           "production does not pre-empt another owner's motion")  # fmt: skip
                else:
                    why = f"the robot refused the cycle: {exc.reply.message}"
                return self._cycle_event(run, c, execution_id, "failed", why, exc.reply.code)
            except NoReplyError:
                return self._cycle_event(run, c, execution_id, "failed",
                                         f"{self._robot} does not answer")  # fmt: skip
            if run.cancel.is_set():  # a halt came while the robot was accepting the cycle
                self._stop_robot("halt during start")
            since = before = time.monotonic()
            deadline = since + rep.expected_duration_s * 20 + self.result_margin_s
            while True:
                try:
                    res = results.get(timeout=0.05)
                    break
                except queue.Empty:
                    pass
                if self._robot_lost.is_set():
                    return self._cycle_event(
                        run, c, execution_id, "failed", f"{self._robot} went away during the cycle"
                    )
                now = time.monotonic()
                late, before = overslept(before, now, 0.05), now  # held up: states may be due
                if self.robot_silence_s is not None and not late:
                    last = self.svc.last_arrival(keys.ROBOT_STATE)
                    silent = robot_silence(since, last, now, self.robot_silence_s)
                    if silent is not None:  # its token stayed, its states did not
                        why = f"{self._robot} sent no state for {silent:.1f} s during the cycle"
                        self._stop_robot(why)
                        return self._cycle_event(run, c, execution_id, "failed", why)
                if now > deadline:
                    return self._cycle_event(
                        run,
                        c,
                        execution_id,
                        "failed",
                        f"no execution result on {keys.robot_execution(execution_id)}",
                    )
        finally:
            with self._lock:
                self._waiting.pop(execution_id, None)
        rms = mx = None
        if res.executed is not None and res.executed.trajectory.n >= 2:
            rms, mx = tracking_error_mm(res.executed.trajectory, p.trajectory)
        if res.status == "completed":
            with self._lock:
                run.cycles_done += 1
        deg = None
        if res.executed is not None and res.executed.trajectory.n >= 2:
            deg = tracking_error_deg(res.executed.trajectory, p.trajectory)
        log.info("run %s cycle %d/%d %s: tracking RMS %s mm, orientation RMS/max %s deg",
                 run.run_id, c, run.cmd.cycles, res.status, rms, deg)  # fmt: skip
        return self._cycle_event(run, c, execution_id, res.status, res.message, None, rms, mx)

    def _cycle_event(
        self,
        run: _Run,
        c: int,
        execution_id: str,
        status: Any,
        message: str,
        code: m.ErrorCode | None = None,
        rms: float | None = None,
        mx: float | None = None,
    ) -> m.ProductionEvent:
        return self._publish(run, "cycle", cycle=c, execution_id=execution_id, status=status,
                             message=message, code=code, tracking_rms_mm=rms,
                             tracking_max_mm=mx)  # fmt: skip

    def _finish(
        self,
        run: _Run,
        state: m.ProductionState,
        message: str,
        code: m.ErrorCode | None = None,
    ) -> None:
        with self._lock:
            if not run.active:  # already ended (halted while planning)
                return
            run.state = state
            run.message = message
        level = logging.WARNING if state == "failed" else logging.INFO
        log.log(level, "run %s %s: %s", run.run_id, state, message)
        self._publish(run, "finished", code=code, message=message)

    def _publish(self, run: _Run, kind: Any, **fields: Any) -> m.ProductionEvent:
        with self._lock:
            fields.setdefault("message", run.message)
            ev = m.ProductionEvent(run_id=run.run_id, kind=kind, state=run.state,
                                   skill=run.skill, version=run.version, cycles=run.cmd.cycles,
                                   cycles_done=run.cycles_done, stamp_s=time.time(),
                                   **_figures(run), **fields)  # fmt: skip
            self._events.append(ev)
        self._pub.put(ev)
        return ev

    def _rerun_plan(self, run: _Run, p: Plan) -> None:
        """T in the version's Fig. 6 beside D2 and L(n), one entity per production run
        (runs at other speeds do not overlay on one), and the plan's figures."""
        try:
            rec = self.svc.recording
        except OSError as exc:
            log.warning("no Rerun recording: %s", exc)
            return
        from lap_common.bus import figures as fg
        from lap_common.bus import recording as r

        t, sc = p.trajectory, p.scaling
        fg.log_fig6(rec, p.skill, p.version, [fg.Curve(f"T {run.run_id}", "production", t.t, t.y)])
        self._production_line(rec, p, f"{run.run_id} planned: {sc.speedup:.2f}x the "
                              f"demonstration, cycle {sc.duration_s:.2f} s, binding "
                              f"{sc.binding}, {run.cmd.cycles} cycle(s)")  # fmt: skip
        r.flush(rec)

    def _production_line(self, rec: Any, p: Plan, line: str) -> None:
        from lap_common.bus import figures as fg

        lines = self._production_lines.setdefault(p.skill, [])
        lines.append(f"L{p.version}: {line}")
        del lines[:-MAX_PRODUCTION_LINES]
        fg.log_production(rec, p.skill, lines)

    def _rerun(self, p: Plan, ev: m.ProductionEvent) -> None:
        try:
            rec = self.svc.recording
        except OSError as exc:
            log.warning("no Rerun recording: %s", exc)
            return
        from lap_common.bus import recording as r

        text = (
            f"executor: {ev.execution_id} {ev.status}, {ev.cycle_time_s:.2f} s, "
            f"{ev.speedup:.2f}x ({ev.binding}), tracking RMS {ev.tracking_rms_mm} mm"
        )
        self._production_line(rec, p, text)
        r.log_command(rec, text)
        r.flush(rec)


def _figures(run: _Run) -> dict[str, Any]:
    """The plan's figures for an event or reply (empty before it is planned)."""
    if run.plan is None:
        return {}
    sc = run.plan.scaling
    return {
        "cycle_time_s": sc.duration_s,
        "speedup": sc.speedup,
        "max_speedup": sc.max_speedup,
        "scaling": sc.method,
        "binding": sc.binding,
        "peak_velocity_ratio": sc.peak_velocity,
        "peak_acceleration_ratio": sc.peak_acceleration,
        "within_limits": sc.within_limits,
    }
