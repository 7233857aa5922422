"""A client of the robot driver contract (docs/robot-driver.md), for the contract suite.

Everything here speaks only the ``lap/<cell>/robot/*`` keys and the messages of
:mod:`lap_common.bus.messages`: nothing knows which driver answers (robot-sim, or a
bridge to a real iiwa). Timing is read from the driver's own clock (``sim_time_s`` of
the state stream) wherever the contract bounds it, so that a simulator running faster
than real time (``--fast``) and a loaded machine change nothing; the wall-clock
timeouts below only keep a broken driver from hanging the suite.
"""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh
from pydantic import ValidationError

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import RemoteError, request
from lap_common.core.examples import EightSpec, eight_demo
from lap_common.core.trajectory import Trajectory

#: Environment variable naming an endpoint where a driver already runs (else robot-sim).
CONNECT_ENV = "LAP_CONTRACT_CONNECT"

# ------------------------------------------------------------- the contract's figures
#: The state stream's rate on the robot's clock, at least, Hz.
STATE_RATE_MIN_HZ = 100.0
#: A stop brings the arm to a hold within this, robot time, s.
STOP_HOLD_S = 0.1
#: The arm "holds" when its tool moves slower than this, m/s.
HOLD_SPEED_M_S = 0.005
#: A holding arm drifts less than this, m.
HOLD_DRIFT_M = 0.001
#: At most this much motion in one request, s (the robot layer's work cycle).
MAX_EXECUTION_S = 300.0
#: The reference path of the suite: the eight, 10 s (and 20 s) at 500 Hz.
EIGHT_RATE_HZ = 500.0

#: The owners of motion the tests command as (their tokens are held by the test session).
OWNER_A = "contract-a"
OWNER_B = "contract-b"

#: Wall-clock patience for a driver's reply or for robot time to pass (not a bound of
#: the contract: only so that a broken driver fails the test instead of hanging it).
PATIENCE_S = 120.0


def eight(duration_s: float = 10.0, rate_hz: float = EIGHT_RATE_HZ) -> Trajectory:
    """The paper's eight on the plate (rest to rest), ``duration_s`` long."""
    return eight_demo(EightSpec(duration_s=duration_s, rate_hz=rate_hz))


def msg(traj: Trajectory) -> m.TrajectoryMsg:
    return m.TrajectoryMsg.from_trajectory(traj)


class StateLog:
    """Every ``lap/<cell>/robot/state`` sample received, decoded strictly (a sample that does not
    decode is a contract violation, kept in :attr:`undecodable`)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.items: list[m.RobotState] = []
        self.undecodable: list[str] = []
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(keys.ROBOT_STATE, self._on)

    def _on(self, sample: zenoh.Sample) -> None:  # zenoh thread: decode and append only
        try:
            state = m.decode(m.RobotState, sample.payload.to_bytes())
        except ValidationError as exc:
            with self._cond:
                self.undecodable.append(str(exc)[:300])
            return
        with self._cond:
            self.items.append(state)
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self.items)

    def since(self, index: int) -> list[m.RobotState]:
        with self._cond:
            return self.items[index:]

    def latest(self) -> m.RobotState:
        return self.wait(lambda s: True)

    def wait(
        self, pred: Callable[[m.RobotState], bool], start: int | None = None, what: str = ""
    ) -> m.RobotState:
        """The first state from index ``start`` (default: the next one to arrive) on that
        satisfies ``pred``; AssertionError if none comes within :data:`PATIENCE_S`."""
        deadline = time.monotonic() + PATIENCE_S
        with self._cond:
            i = len(self.items) if start is None else start
            while True:
                while i < len(self.items):
                    if pred(self.items[i]):
                        return self.items[i]
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0:
                    last = self.items[-1] if self.items else None
                    raise AssertionError(f"no robot state {what or 'as expected'} within "
                                         f"{PATIENCE_S:g} s; the last: {last!r}")  # fmt: skip
                self._cond.wait(min(left, 0.5))

    def wait_robot_time(self, dt_s: float) -> m.RobotState:
        """Let ``dt_s`` of the robot's clock pass (from the latest state); the state then."""
        t0 = self.latest().sim_time_s
        return self.wait(lambda s: s.sim_time_s >= t0 + dt_s, what=f"{dt_s:g} s later")

    def close(self) -> None:
        self._sub.undeclare()


class ResultLog:
    """Every ExecutionResult on ``lap/<cell>/robot/execution/*``, by execution id."""

    def __init__(self, session: zenoh.Session) -> None:
        self.by_id: dict[str, list[m.ExecutionResult]] = {}
        self.undecodable: list[str] = []
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(keys.ROBOT_EXECUTION_ALL, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            res = m.decode(m.ExecutionResult, sample.payload.to_bytes())
        except ValidationError as exc:
            with self._cond:
                self.undecodable.append(str(exc)[:300])
            return
        with self._cond:
            if str(sample.key_expr) != keys.robot_execution(res.execution_id):
                self.undecodable.append(f"{res.execution_id} published on {sample.key_expr}")
            self.by_id.setdefault(res.execution_id, []).append(res)
            self._cond.notify_all()

    def get(self, execution_id: str) -> list[m.ExecutionResult]:
        with self._cond:
            return list(self.by_id.get(execution_id, []))

    def wait(self, execution_id: str, timeout_s: float = PATIENCE_S) -> m.ExecutionResult:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while execution_id not in self.by_id:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no ExecutionResult for {execution_id} within "
                                         f"{timeout_s:g} s")  # fmt: skip
                self._cond.wait(min(left, 0.5))
            return self.by_id[execution_id][0]

    def close(self) -> None:
        self._sub.undeclare()


class Pending:
    """An execute sent, its reply not yet taken: the ExecuteReply, or the ErrorReply."""

    def __init__(self, execution_id: str, replies: zenoh.handlers.Handler[zenoh.Reply]) -> None:
        self.execution_id = execution_id
        self._replies = replies
        self._answer: m.ExecuteReply | m.ErrorReply | None = None

    @staticmethod
    def _decode(r: zenoh.Reply) -> m.ExecuteReply | m.ErrorReply:
        if r.ok is not None:
            return m.decode(m.ExecuteReply, r.ok.payload.to_bytes())
        assert r.err is not None
        return m.decode(m.ErrorReply, r.err.payload.to_bytes())

    def poll(self) -> m.ExecuteReply | m.ErrorReply | None:
        """The reply if it has come, else None (never waits)."""
        if self._answer is None:
            r = self._replies.try_recv()
            if r is not None:
                self._answer = self._decode(r)
        return self._answer

    def wait(self) -> m.ExecuteReply | m.ErrorReply:
        """The reply (AssertionError if none comes within PATIENCE_S)."""
        if self._answer is None:
            r = next(iter(self._replies), None)
            if r is None:
                raise AssertionError(f"no reply to execute {self.execution_id} within "
                                     f"{PATIENCE_S:g} s")  # fmt: skip
            self._answer = self._decode(r)
        return self._answer


@dataclass
class Driver:
    """The driver as its clients see it: queries, the state stream, the results."""

    session: zenoh.Session
    endpoint: str
    states: StateLog
    results: ResultLog
    #: a driver found at $LAP_CONTRACT_CONNECT (not robot-sim started by the suite)
    external: bool = False

    def execute(
        self,
        execution_id: str,
        traj: Trajectory | m.TrajectoryMsg,
        owner: str,
        *,
        preempt: bool = False,
        mode: m.RobotMode = m.RobotMode.POSITION,
        speed_scale: float = 1.0,
    ) -> m.ExecuteReply:
        req = m.ExecuteRequest(
            execution_id=execution_id,
            trajectory=traj if isinstance(traj, m.TrajectoryMsg) else msg(traj),
            owner=owner,
            preempt=preempt,
            mode=mode,
            speed_scale=speed_scale,
        )
        return request(self.session, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=PATIENCE_S)

    def send(self, execution_id: str, traj: m.TrajectoryMsg, owner: str) -> Pending:
        """Send an execute now (it is on its way when this returns), without waiting."""
        req = m.ExecuteRequest(execution_id=execution_id, trajectory=traj, owner=owner)
        qos = keys.qos_for(keys.ROBOT_EXECUTE)
        replies = self.session.get(
            keys.ROBOT_EXECUTE,
            payload=m.encode(req),
            encoding=m.encoding_of(m.ExecuteRequest),
            timeout=PATIENCE_S,
            congestion_control=qos.congestion,
            priority=qos.priority,
        )
        return Pending(execution_id, replies)

    def refused(self, execution_id: str, traj: Trajectory | m.TrajectoryMsg, owner: str,
                **kw: object) -> m.ErrorReply:  # fmt: skip
        """Execute what must be refused: the error reply (AssertionError if accepted, after
        stopping the motion it started)."""
        try:
            reply = self.execute(execution_id, traj, owner, **kw)  # type: ignore[arg-type]
        except RemoteError as exc:
            return exc.reply
        self.stop("contract: an execute that had to be refused was accepted")
        raise AssertionError(f"{execution_id} was accepted ({reply!r}); it had to be refused")

    def stop(self, reason: str = "contract test") -> m.StopReply:
        return request(self.session, keys.ROBOT_STOP, m.StopRequest(reason=reason), m.StopReply,
                       timeout=PATIENCE_S)  # fmt: skip

    def mode(self, mode: m.RobotMode, **kw: object) -> m.ModeReply:
        req = m.ModeRequest(mode=mode, **kw)  # type: ignore[arg-type]
        return request(self.session, keys.ROBOT_MODE, req, m.ModeReply, timeout=PATIENCE_S)

    def running(self, execution_id: str, progress: float = 0.0) -> m.RobotState:
        """Wait until the state stream shows ``execution_id`` at ``progress`` or beyond."""
        return self.states.wait(
            lambda s: s.execution_id == execution_id and s.progress >= progress,
            what=f"of {execution_id} at progress {progress:g}",
        )

    def idle(self) -> m.RobotState:
        """Stop whatever runs, back to position mode, wait for a state that shows no motion."""
        self.stop("contract: reset between tests")
        self.mode(m.RobotMode.POSITION)
        n = len(self.states)
        return self.states.wait(lambda s: s.execution_id is None, start=n, what="idle")


def speed(state: m.RobotState) -> float:
    return float(np.linalg.norm(state.ee_velocity))


def position(state: m.RobotState) -> np.ndarray:
    return np.array(state.ee_position)


def progress_rate(a: m.RobotState, b: m.RobotState) -> float:
    """d(progress)/d(robot time) between two states, 1/s."""
    return (b.progress - a.progress) / (b.sim_time_s - a.sim_time_s)


@dataclass
class OwnerProcess:
    """An owner of motion in its own process (tests/contract/owner.py), holding
    ``lap/<cell>/alive/<name>``."""

    name: str
    proc: subprocess.Popen[bytes]
