"""The Executor's logic in-process, on the fake bus (no router, no simulator): a small fake
robot driver and a fake learning service, a linear stand-in for the IK.

Covered: run answered before planning ends, plan and cycles as events, status while
planning, halt (query and voice) cancelling a run still being planned so that nothing is
sent to the robot, halt during a cycle, a busy robot (another owner's motion) failing the
cycle without pre-empting it, refusals with typed codes, a requested speed reached or
refused naming the limit, bad execution results, the robot going away, a missing result.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.fake import FakeBus, FakeService
from lap_common.bus.runtime import RemoteError, RequestError
from lap_common.core.examples import EightSpec, eight_demo
from services.executor.service import Executor
from tests.bus.examples import examples

DEMO = eight_demo(EightSpec(duration_s=4.0, rate_hz=100.0))
#: A linear stand-in for the IK (rad per m): the eight at 4 s allows ~3.8x time-optimal,
#: ~2x uniform (A1's acceleration binds) within 0.8 of the limits.
JAC = 0.2 * np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1],
                      [0.5, 0.5, 0.5]])  # fmt: skip
WAIT_S = 30.0  # generous deadlines: the machine may be loaded (never a timing assertion)


class GatedIK:
    """``ik(target, seed, iterations)``; while ``gate`` is clear, planning blocks in it."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()

    def __call__(self, target: np.ndarray, seed: np.ndarray, iterations: int) -> np.ndarray:
        self.entered.set()
        assert self.gate.wait(WAIT_S), "the test never opened the gate"
        return np.asarray(JAC @ (target - DEMO.y[0]), dtype=float)


@dataclass
class FakeRobot:
    """A robot driver on the fake bus: answers execute and stop, publishes results.

    mode: ``complete`` (result after ``run_s``), ``hold`` (runs until stopped), ``busy``
    (another owner's motion runs), ``silent`` (accepted, no result ever), ``bad`` (garbage
    and a mismatched result first, then the real one).
    """

    svc: FakeService
    mode: str = "complete"
    run_s: float = 0.02
    executes: list[m.ExecuteRequest] = field(default_factory=list)
    stops: list[m.StopRequest] = field(default_factory=list)
    running: str | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.svc.queryable(keys.ROBOT_EXECUTE, m.ExecuteRequest, self.on_execute)
        self.svc.queryable(keys.ROBOT_STOP, m.StopRequest, self.on_stop, allow_empty=True)

    def _result(self, eid: str, status: str, message: str = "", key: str | None = None) -> None:
        res = m.ExecutionResult(execution_id=eid, status=status, message=message,  # type: ignore[arg-type]
                                executed=m.TrajectoryMsg.from_trajectory(DEMO))  # fmt: skip
        self.svc.put(key or keys.robot_execution(eid), res)

    def on_execute(self, req: m.ExecuteRequest) -> m.ExecuteReply:
        with self._lock:
            self.executes.append(req)
            if self.mode == "busy":
                raise RequestError("busy: execution 'adapt-1' of owner 'learning' is running",
                                   code=m.ErrorCode.BUSY)  # fmt: skip
            eid = req.execution_id
            self.running = eid
        if self.mode == "bad":
            self.svc.put_raw(keys.robot_execution(eid), b"{not json")
            self._result("other-id", "completed", key=keys.robot_execution(eid))  # mismatched
            self.svc.put_raw(keys.robot_execution(eid), b'{"schema_version": 1}')
        if self.mode in ("complete", "bad"):
            threading.Timer(self.run_s, self._complete, args=(eid,)).start()
        expected_s = 0.0 if self.mode == "silent" else 1.0
        return m.ExecuteReply(execution_id=eid, result_key=keys.robot_execution(eid),
                              expected_duration_s=expected_s)  # fmt: skip

    def _complete(self, eid: str) -> None:
        with self._lock:
            if self.running != eid:
                return
            self.running = None
        self._result(eid, "completed")

    def on_stop(self, req: m.StopRequest) -> m.StopReply:
        with self._lock:
            self.stops.append(req)
            eid, self.running = self.running, None
        if eid is not None:
            self._result(eid, "stopped", f"stop: {req.reason}")
        return m.StopReply(stopped=eid is not None, execution_id=eid)


class FakeLearning:
    """The learning service's ``get``: one skill, ``eight`` at version 3."""

    def __init__(self, svc: FakeService) -> None:
        svc.queryable(keys.LEARNING_COMMAND, m.LearningCommand, self.on_command)

    def on_command(self, cmd: m.LearningCommand) -> m.LearningReply:
        req = cmd.root
        assert isinstance(req, m.GetSkillRequest)
        if req.skill != "eight":
            raise RequestError(f"no skill named {req.skill!r}", code=m.ErrorCode.NOT_FOUND)
        if req.version not in (None, 1, 2, 3):
            raise RequestError(f"eight has no version {req.version}", code=m.ErrorCode.NOT_FOUND)
        info = m.SkillInfo(skill="eight", version=req.version or 3, duration_s=DEMO.duration_s,
                           created_s=1.7e9)  # fmt: skip
        return m.LearningReply(skills=(info,), trajectory=m.TrajectoryMsg.from_trajectory(DEMO))


class Events:
    """What a client sees on lap/<cell>/production/event."""

    def __init__(self, svc: FakeService) -> None:
        self.items: list[m.ProductionEvent] = []
        self._cv = threading.Condition()
        svc.subscribe(keys.PRODUCTION_EVENT, m.ProductionEvent, self._on)

    def _on(self, ev: m.ProductionEvent, _key: str) -> None:
        with self._cv:
            self.items.append(ev)
            self._cv.notify_all()

    def wait(self, pred: Callable[[m.ProductionEvent], bool]) -> m.ProductionEvent:
        deadline = time.monotonic() + WAIT_S
        with self._cv:
            while True:
                for ev in self.items:
                    if pred(ev):
                        return ev
                left = deadline - time.monotonic()
                assert left > 0, f"no such production event: {self.items}"
                self._cv.wait(left)

    def finished(self, run_id: str) -> m.ProductionEvent:
        return self.wait(lambda e: e.run_id == run_id and e.kind == "finished")

    def of(self, run_id: str) -> list[m.ProductionEvent]:
        with self._cv:
            return [e for e in self.items if e.run_id == run_id]


@dataclass
class Cell:
    bus: FakeBus
    executor: Executor
    robot: FakeRobot
    ik: GatedIK
    client: FakeService
    events: Events

    def command(self, **kw: Any) -> m.ProductionReply:
        return self.client.request(keys.PRODUCTION_COMMAND, m.ProductionCommand(**kw),
                                   m.ProductionReply, timeout=WAIT_S)  # fmt: skip

    def join(self, run_id: str) -> None:
        """Wait for the run's thread to end (it can do nothing more)."""
        for t in threading.enumerate():
            if t.name == f"executor:{run_id}":
                t.join(WAIT_S)
                assert not t.is_alive()


@pytest.fixture
def cell() -> Iterator[Cell]:
    with FakeBus() as bus:
        robot = FakeRobot(bus.service("robot-sim"))
        FakeLearning(bus.service("learning"))
        ik = GatedIK()
        # the fake robot sends no states: not watched (but in the silence test)
        ex = Executor(bus.service("executor"), ik, np.zeros(7), result_margin_s=0.5,
                      robot_silence_s=None)  # fmt: skip
        client = bus.service("client")
        c = Cell(bus, ex, robot, ik, client, Events(client))
        try:
            yield c
        finally:
            ik.gate.set()


def test_run_is_answered_while_planning_and_the_plan_and_cycles_follow_as_events(
    cell: Cell,
) -> None:
    cell.ik.gate.clear()  # planning blocks until the test lets it go on
    rep = cell.command(skill="eight", cycles=2)
    assert rep.state == "planning" and rep.running and rep.run_id is not None
    assert rep.version == 3 and rep.speedup is None  # the plan is not there yet
    assert cell.ik.entered.wait(WAIT_S)
    status = cell.command(command="status")  # answered while planning runs
    assert status.state == "planning" and status.run_id == rep.run_id
    with pytest.raises(RemoteError) as busy:
        cell.command(skill="eight")
    assert busy.value.reply.code == m.ErrorCode.BUSY and rep.run_id in busy.value.reply.message
    cell.ik.gate.set()
    done = cell.events.finished(rep.run_id)
    assert done.state == "completed" and done.cycles_done == 2
    kinds = [(e.kind, e.cycle, e.status) for e in cell.events.of(rep.run_id)]
    assert kinds == [("planned", None, None), ("cycle", 1, "completed"),
                     ("cycle", 2, "completed"), ("finished", None, None)]  # fmt: skip
    planned = cell.events.of(rep.run_id)[0]
    assert planned.scaling == "optimal" and planned.within_limits
    assert planned.speedup is not None and planned.speedup > 3.0
    assert planned.speedup == pytest.approx(planned.max_speedup)
    assert "acceleration" in planned.binding or "velocity" in planned.binding
    cycle = cell.events.of(rep.run_id)[1]
    assert cycle.execution_id == f"{rep.run_id}-c1" and cycle.tracking_rms_mm is not None
    assert [(r.owner, r.preempt) for r in cell.robot.executes] == [("executor", False)] * 2
    status = cell.command(command="status")
    assert status.state == "completed" and not status.running
    assert status.speedup == planned.speedup and status.cycles_done == 2


@pytest.mark.parametrize("how", ["query", "voice"])
def test_a_halt_right_after_run_cancels_it_and_nothing_is_sent_to_the_robot(
    cell: Cell, how: str
) -> None:
    cell.ik.gate.clear()
    rep = cell.command(skill="eight", cycles=3)
    assert rep.run_id is not None
    if how == "query":
        halt = cell.command(command="halt")
        assert halt.halted and halt.state == "cancelled"
        assert "cancelled while planning" in halt.message
    else:
        cell.client.put(keys.SPEECH_COMMAND, m.SpeechCommand(
            command=m.VoiceCommand.HALT, phrase="halt halt", confidence=1.0, language="en",
            t_start_s=0.0, t_end_s=0.5, source="test", stamp_s=time.time()))  # fmt: skip
    done = cell.events.finished(rep.run_id)
    assert done.state == "cancelled" and "cancelled while planning" in done.message
    cell.ik.gate.set()  # planning finishes now, after the halt
    cell.join(rep.run_id)
    cell.bus.settle()
    assert cell.robot.executes == []  # nothing was sent to the robot
    assert len(cell.robot.stops) == 1  # the halt's stop, whatever the robot was doing
    assert [e.kind for e in cell.events.of(rep.run_id)] == ["finished"]
    assert cell.command(command="status").state == "cancelled"
    # the executor takes the next run as usual
    nxt = cell.command(skill="eight")
    assert nxt.run_id is not None
    assert cell.events.finished(nxt.run_id).state == "completed"


def test_a_halt_during_a_cycle_stops_it_and_ends_the_run(cell: Cell) -> None:
    cell.robot.mode = "hold"
    rep = cell.command(skill="eight", cycles=3)
    assert rep.run_id is not None
    cell.events.wait(lambda e: e.kind == "planned")
    deadline = time.monotonic() + WAIT_S
    while not cell.robot.executes:
        assert time.monotonic() < deadline, "the cycle never reached the robot"
        time.sleep(0.005)
    cell.bus.settle()
    halt = cell.command(command="halt")
    assert halt.halted and f"{rep.run_id}-c1" in halt.message
    done = cell.events.finished(rep.run_id)
    assert done.state == "stopped" and done.cycles_done == 0
    cycle = next(e for e in cell.events.of(rep.run_id) if e.kind == "cycle")
    assert cycle.status == "stopped" and "halt query" in cycle.message
    cell.join(rep.run_id)
    assert len(cell.robot.executes) == 1  # no later cycle


def test_a_busy_robot_fails_the_cycle_naming_the_other_owner_and_is_not_preempted(
    cell: Cell,
) -> None:
    cell.robot.mode = "busy"
    rep = cell.command(skill="eight", cycles=2)
    assert rep.run_id is not None
    done = cell.events.finished(rep.run_id)
    assert done.state == "failed" and done.code == m.ErrorCode.BUSY
    assert "execution 'adapt-1' of owner 'learning'" in done.message
    assert "does not pre-empt" in done.message
    assert [r.preempt for r in cell.robot.executes] == [False]  # one try, no pre-emption
    assert cell.robot.stops == []  # the other owner's motion is left alone


def test_refusals_carry_typed_codes(cell: Cell) -> None:
    for kw, code, text in [
        ({"skill": "nope"}, m.ErrorCode.NOT_FOUND, "no skill named 'nope'"),
        ({"skill": "eight", "version": 9}, m.ErrorCode.NOT_FOUND, "no version 9"),
    ]:
        with pytest.raises(RemoteError) as err:
            cell.command(**kw)
        assert err.value.reply.code == code and text in err.value.reply.message
        assert err.value.reply.field == "skill"
    with pytest.raises(RemoteError) as err:
        cell.client.request_raw(keys.PRODUCTION_COMMAND, b'{"command": "run"}', m.ProductionReply)
    assert (
        err.value.reply.code == m.ErrorCode.INVALID_PAYLOAD and "skill" in err.value.reply.message
    )
    assert not cell.command(command="status").running
    assert cell.robot.executes == []
    assert cell.events.items == []  # a refused run never started: no events


def test_a_requested_speed_is_reached_with_the_optimal_law_or_refused_naming_the_limit(
    cell: Cell,
) -> None:
    def planned(**kw: Any) -> m.ProductionEvent:
        rep = cell.command(skill="eight", **kw)
        assert rep.run_id is not None
        done = cell.events.finished(rep.run_id)
        ev = cell.events.of(rep.run_id)[0]
        assert done.state == "completed" and ev.kind == "planned", done.message
        return ev

    fastest = planned()
    uniform = planned(scaling="uniform")
    assert fastest.speedup is not None and uniform.speedup is not None
    assert uniform.speedup < 3.0 < fastest.speedup  # 3x needs the time-optimal law
    three = planned(speed=3.0)  # was: uniform scaling capped at its own maximum (1.69x)
    assert three.speedup == pytest.approx(3.0) and three.scaling == "optimal"
    assert three.within_limits and three.max_speedup == pytest.approx(fastest.speedup)
    assert "requested speed" in three.binding
    assert planned(speed=1.5, scaling="uniform").speedup == pytest.approx(1.5)
    own = planned(optimize_speed=False)
    assert own.speedup == pytest.approx(1.0) and own.scaling == "uniform"
    for kw in ({"speed": 9.0}, {"speed": 3.0, "scaling": "uniform"}):
        rep = cell.command(skill="eight", **kw)
        assert rep.run_id is not None
        done = cell.events.finished(rep.run_id)
        assert done.state == "failed" and done.code == m.ErrorCode.INVALID_REQUEST
        assert "cannot be reached" in done.message and "binds" in done.message
        assert "A1 acceleration" in done.message
    assert len(cell.robot.executes) == 5  # the refused ones never reached the robot


def test_bad_execution_results_are_dropped_in_the_worker_and_the_cycle_completes(
    cell: Cell,
) -> None:
    cell.robot.mode = "bad"
    rep = cell.command(skill="eight")
    assert rep.run_id is not None
    assert cell.events.finished(rep.run_id).state == "completed"
    cell.bus.settle()
    counters = cell.executor.svc.counters
    assert counters.get("rejected", keys.ROBOT_EXECUTION_ALL) == 3  # 2 undecodable, 1 mismatched
    assert counters.get("errors", keys.ROBOT_EXECUTION_ALL) == 0
    assert cell.command(command="status").state == "completed"


def _run_until_executing(cell: Cell) -> m.ProductionReply:
    """A production run of ``eight``, once the robot has its first cycle's execute."""
    rep = cell.command(skill="eight")
    assert rep.run_id is not None
    deadline = time.monotonic() + WAIT_S
    while not cell.robot.executes:
        assert time.monotonic() < deadline
        time.sleep(0.005)
    return rep


def test_the_robot_going_away_or_no_result_fails_the_cycle(cell: Cell) -> None:
    cell.robot.mode = "hold"
    rep = _run_until_executing(cell)
    cell.bus.set_alive("robot-sim", False)
    done = cell.events.finished(rep.run_id)
    assert done.state == "failed" and "robot-sim went away" in done.message
    cell.bus.set_alive("robot-sim", True)
    cell.robot.mode = "silent"
    rep = cell.command(skill="eight")
    assert rep.run_id is not None
    done = cell.events.finished(rep.run_id)
    assert done.state == "failed" and "no execution result" in done.message


def test_a_cycle_whose_robot_sends_no_state_fails_and_the_robot_is_stopped(cell: Cell) -> None:
    """A robot whose token stays but whose states stop (a hung driver; a token a router
    kept after a cut link) does not keep a cycle waiting 20 times its length: after
    ``robot_silence_s`` without a state the cycle fails, saying so, and the robot is told
    to stop. States that keep coming do not trip it."""
    cell.executor.robot_silence_s = 1.0
    cell.robot.mode = "hold"
    stop_feed = threading.Event()
    state = examples()[m.RobotState]

    def feed() -> None:  # the robot's state stream, until the test cuts it
        while not stop_feed.wait(0.05):
            cell.robot.svc.put(keys.ROBOT_STATE, state)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        rep = _run_until_executing(cell)
        time.sleep(2.0)  # twice the limit with states coming: the cycle goes on
        assert cell.robot.running is not None and not cell.robot.stops
        stop_feed.set()
        done = cell.events.finished(rep.run_id)
        assert done.state == "failed" and "robot-sim sent no state for" in done.message, done
        assert [s.reason for s in cell.robot.stops][-1].startswith("robot-sim sent no state")
        assert cell.robot.running is None
    finally:
        stop_feed.set()
        feeder.join(5.0)
    with pytest.raises(ValueError, match="robot_silence_s must be > 0"):
        Executor(cell.bus.service("executor-2"), cell.ik, np.zeros(7), robot_silence_s=-1.0)


def test_a_full_pose_skill_is_planned_with_its_orientation() -> None:
    from lap_common.core.examples import TiltSpec
    from lap_common.core.rotation import geodesic_deg, matrix_to_quat
    from lap_common.robot.iiwa14 import HOME_POSTURE
    from lap_common.robot.kinematics import forward_kinematics
    from services.executor.service import plan

    path = eight_demo(EightSpec(duration_s=8.0, rate_hz=250.0), TiltSpec())
    p = plan("pen", 1, path, None, HOME_POSTURE)
    t = p.trajectory
    assert t.orientation is not None and path.orientation is not None
    assert np.abs(np.linalg.norm(t.orientation, axis=1) - 1.0).max() < 1e-12
    assert p.scaling.speedup > 1.0 and p.scaling.within_limits
    # T's orientation is the skill's along the path (the same time map as the positions)
    near = np.argmin(np.abs(path.y[:, None, :2] - t.y[None, ::50, :2]).sum(axis=2), axis=0)
    assert geodesic_deg(t.orientation[::50], path.orientation[near]).max() < 1.5
    # and the joint path holds the tool in it: FK of the planned joints
    from services.executor import scaling

    q = scaling.joint_path(path.y[::10], HOME_POSTURE, orientation=path.orientation[::10])
    x, R = forward_kinematics(q)
    assert np.linalg.norm(x - path.y[::10], axis=1).max() < 2e-3
    assert geodesic_deg(matrix_to_quat(R), path.orientation[::10]).max() < 0.5
