"""The production executor on the Zenoh backbone (phase 3).

``run``: fetch the skill's version from the learning service, plan the fastest
timing within the joint limits (:mod:`services.executor.scaling`), and execute it
feed-forward in position mode for the requested number of cycles (in a thread: the
reply comes at once with the plan; ``status`` returns the cycles done). ``halt``
(query or voice command) stops the robot at once; it needs neither the learning
service nor a run in progress.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError, RequestError, Service
from lap_common.core.trajectory import Trajectory
from lap_common.robot.iiwa14 import JOINT_SPEED, VELOCITY_MARGIN, implausible_state
from services.executor import scaling

log = logging.getLogger("lap.executor")

#: The path is run through the IK at this rate of its own (demonstration) time, Hz.
PLAN_RATE_HZ = 50.0
#: The trajectory sent to the robot, Hz.
EXEC_RATE_HZ = 500.0
RESULT_MARGIN_S = 30.0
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
    """Plan T for ``path`` (pure but for the IK callable).

    The joint limits are checked on the path sampled at :data:`PLAN_RATE_HZ` of its own
    time, and T is made from those very samples (linear between them), so that nothing
    between them (a wiggle the samples miss) runs faster than planned. The joint speeds
    stay below ``robot_speed`` of the datasheet's whatever ``margin`` asks (the robot
    refuses faster trajectories).
    """
    n = max(20, int(np.ceil(path.duration_s * PLAN_RATE_HZ)) + 1)
    s = np.linspace(0.0, path.duration_s, n)
    y = np.column_stack([np.interp(s, path.t, path.y[:, j]) for j in range(path.dims)])
    q = scaling.joint_path(y, seed, ik)
    vmax = JOINT_SPEED * min(1.0, 0.98 * robot_speed / margin)
    sc = scaling.time_scale(s, q, margin=margin, method=method, speed=speed, vmax=vmax)
    yt = sc.resample(y, s, EXEC_RATE_HZ)
    t = np.linspace(0.0, sc.duration_s, yt.shape[0])
    return Plan(skill, version, path, sc, Trajectory(t, yt))


def tracking_error_mm(executed: Trajectory, target: Trajectory) -> tuple[float, float]:
    """RMS and max distance of the executed path from T at the same times, mm."""
    inside = executed.t <= target.t[-1]
    te, ye = executed.t[inside], executed.y[inside]
    ref = np.column_stack([np.interp(te, target.t, target.y[:, j]) for j in range(target.dims)])
    err = np.linalg.norm(ye - ref, axis=1)
    return float(np.sqrt(np.mean(err**2)) * 1000.0), float(err.max() * 1000.0)


class Executor:
    def __init__(self, svc: Service, ik: Any, seed: np.ndarray) -> None:
        self.svc = svc
        self.ik = ik
        self.seed = seed
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self._events: deque[m.ProductionEvent] = deque(maxlen=100)
        self._q_now: np.ndarray | None = None
        self._runs = 0
        self._halted_at = -1.0
        svc.queryable(keys.PRODUCTION_COMMAND, m.ProductionCommand, self.on_command)
        svc.subscribe(keys.SPEECH_COMMAND, m.SpeechCommand, self.on_speech)
        svc.subscribe(keys.ROBOT_STATE, m.RobotState, self.on_state)
        #: set while robot-sim's liveliness token is gone (a cycle in progress fails at once)
        self._robot_lost = threading.Event()
        svc.watch_alive(keys.alive("robot-sim"), self._on_robot_alive)

    @property
    def running(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    def on_state(self, st: m.RobotState, _key: str) -> None:
        why = implausible_state(np.array(st.q), np.array(st.ee_position))
        if why is not None:
            raise RequestError(f"robot state refused: {why}")
        self._q_now = np.array(st.q)

    def _on_robot_alive(self, _name: str, alive: bool) -> None:  # zenoh thread: never block
        if alive:
            self._robot_lost.clear()
        else:
            log.warning("robot-sim went away")
            self._robot_lost.set()

    def on_speech(self, cmd: m.SpeechCommand, _key: str) -> None:
        if cmd.command == m.VoiceCommand.HALT:
            self.halt("voice command halt")

    def on_command(self, cmd: m.ProductionCommand) -> m.ProductionReply:
        if cmd.command == "halt":
            return self.halt("halt query")
        if cmd.command == "status":
            return m.ProductionReply(execution_id="status", result_key="", duration_s=0.0,
                                     speedup=1.0, running=self.running,
                                     events=tuple(self._events))  # fmt: skip
        return self.start(cmd)

    def halt(self, reason: str) -> m.ProductionReply:
        self._halted_at = time.monotonic()
        self._halt.set()
        try:
            stop = self.svc.request(keys.ROBOT_STOP, m.StopRequest(reason=reason), m.StopReply)
        except RemoteError as exc:
            raise RequestError(f"robot: {exc.reply.message}") from None
        except NoReplyError:
            raise RequestError("the robot does not answer (is robot-sim running?)") from None
        log.warning("halt (%s): robot was %s", reason, "moving" if stop.stopped else "still")
        return m.ProductionReply(execution_id=stop.execution_id or "none", result_key="",
                                 duration_s=0.0, speedup=1.0, halted=stop.stopped,
                                 running=self.running)  # fmt: skip

    def _stop_robot(self, reason: str) -> None:
        try:
            self.svc.request(keys.ROBOT_STOP, m.StopRequest(reason=reason), m.StopReply)
        except (RemoteError, NoReplyError) as exc:
            log.error("stopping the robot: %s", exc)

    def _fetch(self, skill: str, version: int | None) -> tuple[int, Trajectory]:
        try:
            get = m.LearningCommand(m.GetSkillRequest(skill=skill, version=version))
            rep = self.svc.request(keys.LEARNING_COMMAND, get, m.LearningReply, timeout=30)
        except RemoteError as exc:
            raise RequestError(f"skill: {exc.reply.message}", code=exc.reply.code,
                               field="skill") from None  # fmt: skip
        except NoReplyError:
            raise RequestError("the learning service does not answer") from None
        if rep.trajectory is None:
            raise RequestError(f"skill {skill!r} has no trajectory", field="skill")
        v = version if version is not None else rep.skills[0].version
        return v, rep.trajectory.trajectory

    def start(self, cmd: m.ProductionCommand) -> m.ProductionReply:
        if self.running:
            raise RequestError("a production run is in progress; halt it first",
                               code=m.ErrorCode.BUSY)  # fmt: skip
        assert cmd.skill is not None
        received = time.monotonic()
        version, path = self._fetch(cmd.skill, cmd.version)
        seed = self._q_now if self._q_now is not None else self.seed
        if cmd.optimize_speed:
            p = plan(cmd.skill, version, path, self.ik, seed, margin=cmd.margin,
                     method=cmd.scaling, speed=cmd.speed)  # fmt: skip
        else:
            p = plan(cmd.skill, version, path, self.ik, seed, margin=cmd.margin, speed=1.0)
        sc = p.scaling
        if not sc.within_limits:
            raise RequestError(f"the trajectory exceeds the joint limits at its own timing "
                               f"({sc.binding}); slow it down")  # fmt: skip
        if self._halted_at >= received:  # a halt came while planning: do not start
            raise RequestError("halted while planning; not started")
        self._runs += 1
        run_id = f"prod-{cmd.skill}-v{version}-{int(time.time())}-{self._runs}"
        self._halt.clear()
        self._thread = threading.Thread(target=self._cycles, args=(p, run_id, cmd.cycles),
                                        name="executor:run", daemon=True)  # fmt: skip
        self._thread.start()
        log.info("production %s: %.2f s per cycle, %.2fx, binding %s, %d cycle(s)",
                 run_id, sc.duration_s, sc.speedup, sc.binding, cmd.cycles)  # fmt: skip
        return m.ProductionReply(
            execution_id=run_id,
            result_key=keys.robot_execution(f"{run_id}-c1"),
            duration_s=sc.duration_s,
            speedup=sc.speedup,
            skill=cmd.skill,
            version=version,
            cycles=cmd.cycles,
            binding=sc.binding,
            peak_velocity_ratio=sc.peak_velocity,
            peak_acceleration_ratio=sc.peak_acceleration,
            within_limits=sc.within_limits,
            running=True,
        )

    def _cycles(self, p: Plan, run_id: str, cycles: int) -> None:
        traj = m.TrajectoryMsg.from_trajectory(p.trajectory)
        for c in range(1, cycles + 1):
            if self._halt.is_set():
                break
            ev = self._one_cycle(p, traj, f"{run_id}-c{c}", c, cycles)
            self._events.append(ev)
            log.info("cycle %d/%d %s: tracking RMS %s mm", c, cycles, ev.status,
                     ev.tracking_rms_mm)  # fmt: skip
            self._rerun(p, ev)
            if ev.status != "completed":
                break

    def _one_cycle(
        self, p: Plan, traj: m.TrajectoryMsg, execution_id: str, c: int, cycles: int
    ) -> m.ProductionEvent:
        got: list[m.ExecutionResult] = []
        done = threading.Event()

        def on_result(sample: zenoh.Sample) -> None:  # zenoh thread: decode and hand over
            try:
                got.append(m.decode(m.ExecutionResult, sample.payload.to_bytes()))
            except ValueError as exc:
                log.warning("bad execution result: %s", exc)
            done.set()

        sub = self.svc.session.declare_subscriber(keys.robot_execution(execution_id), on_result)
        base = {"execution_id": execution_id, "skill": p.skill, "version": p.version,
                "cycle": c, "cycles": cycles, "cycle_time_s": p.scaling.duration_s,
                "speedup": p.scaling.speedup, "binding": p.scaling.binding,
                "within_limits": p.scaling.within_limits}  # fmt: skip
        try:
            try:
                req = m.ExecuteRequest(execution_id=execution_id, trajectory=traj,
                                       owner=self.svc.name)  # fmt: skip
                rep = self.svc.request(keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=30)
            except (RemoteError, NoReplyError) as exc:
                return m.ProductionEvent(status="failed", message=str(exc), **base)
            if self._halt.is_set():  # a halt came while the robot was accepting the run
                self._stop_robot("halt during start")
            deadline = time.monotonic() + rep.expected_duration_s * 20 + RESULT_MARGIN_S
            while not done.wait(0.05):
                if self._robot_lost.is_set():
                    return m.ProductionEvent(status="failed", message="robot-sim went away "
                                             "during the cycle", **base)  # fmt: skip
                if time.monotonic() > deadline:
                    return m.ProductionEvent(status="failed", message="no execution result",
                                             **base)  # fmt: skip
        finally:
            sub.undeclare()  # type: ignore[no-untyped-call]
        res = got[0]
        rms = mx = None
        if res.executed is not None and res.executed.trajectory.n >= 2:
            rms, mx = tracking_error_mm(res.executed.trajectory, p.trajectory)
        return m.ProductionEvent(status=res.status, tracking_rms_mm=rms, tracking_max_mm=mx,
                                 message=res.message, **base)  # fmt: skip

    def _rerun(self, p: Plan, ev: m.ProductionEvent) -> None:
        try:
            rec = self.svc.recording
        except OSError as exc:
            log.warning("no Rerun recording: %s", exc)
            return
        from lap_common.bus import recording as r

        r.log_trajectory(rec, f"{p.skill} T", p.trajectory)
        text = (
            f"executor: {ev.execution_id} {ev.status}, {ev.cycle_time_s:.2f} s, "
            f"{ev.speedup:.2f}x ({ev.binding}), tracking RMS {ev.tracking_rms_mm} mm"
        )
        r.log_command(rec, text)
        r.flush(rec)
