"""A small robot driver on the fake bus, for in-process tests of the learning service.

It serves ``lap/<cell>/robot/mode``, ``record``, ``execute`` and ``stop`` as the driver contract
says (one owner of motion: ``busy`` while another owner's motion runs), and the test
drives time: :meth:`FakeRobot.advance` publishes the robot states of the running motion
up to a progress (in impedance mode pushed ``push`` m off the path, as an operator's hand
would), :meth:`FakeRobot.finish` publishes its execution result.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.fake import FakeBus
from lap_common.bus.runtime import RequestError
from lap_common.core.trajectory import Trajectory
from lap_common.robot.iiwa14 import HOME_POSTURE

#: Robot states per second of trajectory time.
STATE_HZ = 100.0


@dataclass
class Motion:
    execution_id: str
    owner: str
    trajectory: Trajectory
    progress: float = 0.0
    t: list[float] = field(default_factory=list)
    y: list[tuple[float, float, float]] = field(default_factory=list)
    impedance: list[bool] = field(default_factory=list)


class FakeRobot:
    def __init__(self, bus: FakeBus, name: str = "robot-sim") -> None:
        self.svc = bus.service(name)
        self.bus = bus
        self.mode = m.RobotMode.POSITION
        self.recording = False
        #: what ``record stop`` returns (the test sets it: the operator's demonstration)
        self.taught: Trajectory | None = None
        self.motion: Motion | None = None
        self.calls: list[tuple[str, object]] = []
        self.push = np.array([0.0, -0.015, 0.0])
        self._lock = threading.Lock()
        self._seq = 0
        self._time = 10.0  # robot time, s
        self.svc.queryable(keys.ROBOT_MODE, m.ModeRequest, self._on_mode)
        self.svc.queryable(keys.ROBOT_RECORD, m.RecordRequest, self._on_record)
        self.svc.queryable(keys.ROBOT_EXECUTE, m.ExecuteRequest, self._on_execute)
        self.svc.queryable(keys.ROBOT_STOP, m.StopRequest, self._on_stop)

    def commands(self, key: str) -> list[object]:
        with self._lock:
            return [req for k, req in self.calls if k == key]

    # ------------------------------------------------------------ the driver's keys

    def _on_mode(self, req: m.ModeRequest) -> m.ModeReply:
        with self._lock:
            self.calls.append((keys.ROBOT_MODE, req))
            previous, self.mode = self.mode, req.mode
        return m.ModeReply(mode=req.mode, previous=previous)

    def _on_record(self, req: m.RecordRequest) -> m.RecordReply:
        with self._lock:
            self.calls.append((keys.ROBOT_RECORD, req))
            if req.action == "start":
                self.recording = True
                return m.RecordReply(samples=0)
            if not self.recording:
                raise RequestError("not recording")
            self.recording = False
            taught = self.taught
        if taught is None:
            return m.RecordReply(samples=0)
        rec = m.TrajectoryMsg.from_trajectory(taught)
        return m.RecordReply(recording=rec, samples=taught.n)

    def _on_execute(self, req: m.ExecuteRequest) -> m.ExecuteReply:
        with self._lock:
            self.calls.append((keys.ROBOT_EXECUTE, req))
            run = self.motion
            if run is not None and not (req.preempt and run.owner == req.owner):
                raise RequestError(
                    f"busy: execution {run.execution_id!r} of owner {run.owner!r} is running",
                    code=m.ErrorCode.BUSY,
                )
            traj = req.trajectory.trajectory
            self.motion = Motion(req.execution_id, req.owner, traj)
        return m.ExecuteReply(execution_id=req.execution_id,
                              result_key=keys.robot_execution(req.execution_id),
                              expected_duration_s=traj.duration_s)  # fmt: skip

    def _on_stop(self, req: m.StopRequest) -> m.StopReply:
        with self._lock:
            self.calls.append((keys.ROBOT_STOP, req))
            run = self.motion
        if run is not None:
            self.finish("stopped", f"stop: {req.reason}")
        return m.StopReply(stopped=run is not None,
                           execution_id=run.execution_id if run else None)  # fmt: skip

    # ------------------------------------------------------------ the test drives time

    def _state(self, y: np.ndarray, run: Motion | None) -> m.RobotState:
        self._seq += 1
        return m.RobotState(
            seq=self._seq, stamp_s=time.time(), mode=self.mode, q=tuple(HOME_POSTURE),
            dq=(0.0,) * 7, tau=(0.0,) * 7, ee_position=tuple(y),
            ee_orientation=(0.0, 0.0, 1.0, 0.0), ee_velocity=(0.0, 0.0, 0.0),
            external_force=(0.0, 0.0, 0.0), sim_time_s=self._time,
            execution_id=run.execution_id if run else None,
            progress=run.progress if run else 0.0,
        )  # fmt: skip

    def advance(self, progress: float) -> None:
        """Publish the running motion's states up to ``progress`` (0..1); waits until the
        subscribers have handled them."""
        run = self.motion
        assert run is not None, "nothing is running"
        traj = run.trajectory
        dt = 1.0 / STATE_HZ
        while run.progress < progress - 1e-12:
            run.progress = min(progress, run.progress + dt / traj.duration_s)
            s = run.progress * traj.duration_s
            y = np.array([np.interp(s, traj.t, traj.y[:, k]) for k in range(traj.dims)])
            impedance = self.mode == m.RobotMode.IMPEDANCE
            if impedance:
                y = y + self.push
            self._time += dt
            run.t.append(self._time)
            run.y.append((float(y[0]), float(y[1]), float(y[2])))
            run.impedance.append(impedance)
            self.svc.put(keys.ROBOT_STATE, self._state(y, run))
        self.bus.settle(timeout=120)

    def finish(self, status: str = "completed", message: str = "") -> None:
        """Publish the running motion's result (with what was executed)."""
        with self._lock:
            run, self.motion = self.motion, None
        assert run is not None, "nothing is running"
        executed = None
        if len(run.t) >= 2:
            traj = Trajectory(np.array(run.t) - run.t[0], np.array(run.y), np.array(run.impedance))
            executed = m.TrajectoryMsg.from_trajectory(traj)
        res = m.ExecutionResult(execution_id=run.execution_id, status=status,  # type: ignore[arg-type]
                                message=message, executed=executed)  # fmt: skip
        self.svc.put(keys.robot_execution(run.execution_id), res)
