"""One owner of motion, in-process: robot-sim's logic on a real router, real MuJoCo and a
trajectory check that waits at a gate (so a request stays "being checked" as long as a
test needs: the window in which issue 17's S1 found stops and dead owners missed).

Asserted: an owner needs a liveliness token (one alive before robot-sim started counts);
while a motion is accepted another is refused ``busy`` naming it and its owner; only the
same owner pre-empts; a stop and an owner's death cancel what has not started (the stop
answered while the check runs), and nothing starts afterwards; the simulated operator
never moves the arm behind a motion; a request longer than a work cycle is refused at
once; the check queue is bounded.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import zenoh
from pydantic import BaseModel

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError, Service, request
from lap_common.bus.zenoh_config import client_config
from lap_common.core.trajectory import Trajectory
from lap_common.robot.iiwa14 import MAX_EXECUTION_S
from lap_common.tools.supervisor import Router
from services.robot_sim.service import CHECK_QUEUE, Options, RobotSim
from services.robot_sim.sim import Simulator

#: a real router and MuJoCo with gated checks, timed against the test: the slow pass (the
#: default run checks the same rules against a robot-sim process: tests/contract)
pytestmark = pytest.mark.slow

OWNER = "arb-owner"
OTHER = "arb-other"
#: declared before robot-sim starts: its token is reported by the watch's history
EARLY = "arb-early"


class GatedSim(Simulator):
    """The real simulator, whose trajectory check first waits until ``gate`` is set."""

    def __init__(self) -> None:
        super().__init__()
        self.gate = threading.Event()
        self.gate.set()
        self.waiting = threading.Semaphore(0)  # released once per check held at the gate

    def check_trajectory(self, *args: Any, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
        if not self.gate.is_set():
            self.waiting.release()
        if not self.gate.wait(60.0):
            raise AssertionError("the test left the check gate closed")
        return super().check_trajectory(*args, **kwargs)

    def wait_in_check(self) -> None:
        assert self.waiting.acquire(timeout=30.0), "no check reached the gate"


@dataclass
class Watch:
    """Everything robot-sim published: results by execution id, executions seen running."""

    results: dict[str, list[m.ExecutionResult]] = field(default_factory=dict)
    running: set[str] = field(default_factory=set)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_result(self, sample: zenoh.Sample) -> None:
        res = m.decode(m.ExecutionResult, sample.payload.to_bytes())
        with self.lock:
            self.results.setdefault(res.execution_id, []).append(res)

    def on_state(self, sample: zenoh.Sample) -> None:
        st = m.decode(m.RobotState, sample.payload.to_bytes())
        if st.execution_id is not None:
            with self.lock:
                self.running.add(st.execution_id)

    def result(self, eid: str, timeout: float = 30.0) -> m.ExecutionResult:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                got = self.results.get(eid)
                if got:
                    return got[0]
            time.sleep(0.01)
        raise AssertionError(f"no result for {eid} within {timeout} s")

    def ran(self, eid: str) -> bool:
        with self.lock:
            return eid in self.running


@dataclass
class Rig:
    sim: GatedSim
    robot: RobotSim
    client: zenoh.Session
    watch: Watch
    router: Router


@pytest.fixture(scope="module")
def rig(router: Router) -> Iterator[Rig]:
    client = zenoh.open(client_config([router.endpoint], env={}))
    tokens = [client.liveliness().declare_token(keys.alive(n)) for n in (OWNER, OTHER, EARLY)]
    watch = Watch()
    subs = [
        client.declare_subscriber(keys.ROBOT_EXECUTION_ALL, watch.on_result),
        client.declare_subscriber(keys.ROBOT_STATE, watch.on_state),
    ]
    time.sleep(0.2)  # the tokens reach the router before robot-sim subscribes
    sim = GatedSim()
    svc = Service("robot-sim", config=client_config([router.endpoint], env={}))
    svc.open()
    robot = RobotSim(svc, sim, Options(), record=False)
    robot.start()
    try:
        yield Rig(sim, robot, client, watch, router)
    finally:
        sim.gate.set()
        svc.stop()
        robot.join()
        svc.close()
        for s in subs:
            s.undeclare()  # type: ignore[no-untyped-call]
        for t in tokens:
            t.undeclare()  # type: ignore[no-untyped-call]
        client.close()  # type: ignore[no-untyped-call]


@pytest.fixture
def idle(rig: Rig) -> Iterator[Rig]:
    """The robot idle before and after the test (gate open, nothing accepted)."""
    rig.sim.gate.set()
    yield rig
    rig.sim.gate.set()
    request(rig.client, keys.ROBOT_STOP, m.StopRequest(reason="test cleanup"), m.StopReply)
    _settle_checks(rig)
    deadline = time.monotonic() + 10
    while rig.sim.reference is not None:
        assert time.monotonic() < deadline
        time.sleep(0.01)


class Pending:
    """A query sent without waiting for its reply."""

    def __init__(self, session: zenoh.Session, key: str, msg: BaseModel, timeout: float = 60.0):
        self.key = key
        self._replies = session.get(
            key, payload=m.encode(msg), encoding=m.encoding_of(type(msg)), timeout=timeout
        )

    def reply(self, model: type[Any]) -> Any:
        for r in self._replies:
            if r.ok is not None:
                return model.model_validate_json(r.ok.payload.to_bytes())
            if r.err is not None:
                data = r.err.payload.to_bytes()
                if data == b"Timeout":  # Zenoh's own: nobody answered in time
                    break
                raise RemoteError(m.decode(m.ErrorReply, data))
        raise NoReplyError(f"no reply on {self.key}")


def _line(start: np.ndarray, seconds: float, dy: float = 0.04, rate_hz: float = 100.0) -> Any:
    t = np.linspace(0.0, seconds, max(int(seconds * rate_hz), 2))
    s = 0.5 - 0.5 * np.cos(np.pi * t / seconds)
    return m.TrajectoryMsg.from_trajectory(Trajectory(t, start + s[:, None] * [0.0, dy, 0.0]))


def _here(rig: Rig) -> np.ndarray:
    return np.asarray(rig.robot._call(rig.sim.tcp_position))


def _execute(
    rig: Rig, eid: str, owner: str, seconds: float = 1.0, preempt: bool = False, dy: float = 0.04
) -> m.ExecuteRequest:
    path = _line(_here(rig), seconds, dy, rate_hz=min(100.0, 20_000 / seconds))
    return m.ExecuteRequest(execution_id=eid, trajectory=path, owner=owner, preempt=preempt)


def _wait_token(rig: Rig, name: str) -> None:
    """Until robot-sim has seen ``lap/<cell>/alive/<name>`` (its owner check passes)."""
    deadline = time.monotonic() + 10
    while name not in rig.robot._alive:
        assert time.monotonic() < deadline, f"robot-sim did not see lap/<cell>/alive/{name}"
        time.sleep(0.01)


def _settle_checks(rig: Rig) -> None:
    """Wait until the checker has gone through everything queued before now: a probe motion
    is checked after them (one at a time, in order) and runs to its end."""
    eid = f"probe-{time.monotonic_ns()}"
    probe = _execute(rig, eid, OWNER, 0.5, dy=0.005)
    request(rig.client, keys.ROBOT_EXECUTE, probe, m.ExecuteReply, timeout=60)
    assert rig.watch.result(eid).status == "completed"


def _refused(rig: Rig, msg: BaseModel, key: str = keys.ROBOT_EXECUTE) -> m.ErrorReply:
    reply = m.ExecuteReply if key == keys.ROBOT_EXECUTE else m.OperatorScriptReply
    with pytest.raises(RemoteError) as err:
        request(rig.client, key, msg, reply, timeout=30)
    return err.value.reply


# ------------------------------------------------------------------ owners


def test_an_owner_without_a_liveliness_token_is_refused_naming_it(idle: Rig) -> None:
    err = _refused(idle, _execute(idle, "nobody-1", "nobody"))
    assert err.code == m.ErrorCode.INVALID_REQUEST
    assert err.message == "owner 'nobody' holds no liveliness token lap/default/alive/nobody"
    assert err.field == "owner"
    assert not idle.watch.ran("nobody-1")


def test_a_token_alive_before_robot_sim_started_counts(idle: Rig) -> None:
    req = _execute(idle, "early-1", EARLY, 0.3)
    reply = request(idle.client, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=30)
    assert reply.expected_duration_s > 0.0
    assert idle.watch.result("early-1").status == "completed"


# ------------------------------------------------------------------ one owner of motion


def test_busy_names_the_accepted_motion_and_its_owner(idle: Rig) -> None:
    idle.sim.gate.clear()
    a = Pending(idle.client, keys.ROBOT_EXECUTE, _execute(idle, "busy-a", OWNER))
    idle.sim.wait_in_check()
    checking = "busy: execution 'busy-a' of owner 'arb-owner' is being checked"
    for eid, owner, preempt in (("busy-b", OTHER, False), ("busy-c", OTHER, True),
                                ("busy-d", OWNER, False)):  # fmt: skip
        err = _refused(idle, _execute(idle, eid, owner, preempt=preempt))
        assert (err.code, err.message) == (m.ErrorCode.BUSY, checking)
    err = _refused(idle, _execute(idle, "busy-a", OWNER, preempt=True))
    assert "already being checked" in err.message and err.field == "execution_id"
    idle.sim.gate.set()
    a.reply(m.ExecuteReply)
    err = _refused(idle, _execute(idle, "busy-e", OTHER, preempt=True))
    assert err.message == "busy: execution 'busy-a' of owner 'arb-owner' is running"
    assert idle.watch.result("busy-a").status == "completed"
    for eid in ("busy-b", "busy-c", "busy-d", "busy-e"):
        assert not idle.watch.ran(eid)


def test_the_same_owner_pre_empts_its_own_motion(idle: Rig) -> None:
    request(idle.client, keys.ROBOT_EXECUTE, _execute(idle, "pre-a", OWNER, 20.0),
            m.ExecuteReply, timeout=30)  # fmt: skip
    time.sleep(0.3)
    b = _execute(idle, "pre-b", OWNER, 0.5, preempt=True)
    request(idle.client, keys.ROBOT_EXECUTE, b, m.ExecuteReply, timeout=30)
    first = idle.watch.result("pre-a")
    assert first.status == "stopped"
    assert first.message == "pre-empted by pre-b"
    assert idle.watch.result("pre-b").status == "completed"


# ------------------------------------------------------------------ S1: stop and owner death


def test_a_stop_while_a_motion_is_checked_cancels_it_and_nothing_starts(idle: Rig) -> None:
    """Issue 17 S1, first attack: a long path, a client that gives up, a stop."""
    idle.sim.gate.clear()
    req = _execute(idle, "s1-long", OWNER, 60.0)
    with pytest.raises((NoReplyError, RemoteError), match=r"Timeout|no reply"):  # gives up
        request(idle.client, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=0.3)
    idle.sim.wait_in_check()
    # a status query and the stop are answered while the check still runs
    info = request(idle.client, keys.status("robot-sim"), m.StatusRequest(), m.StatusInfo)
    assert info.name == "robot-sim"
    stop = request(idle.client, keys.ROBOT_STOP, m.StopRequest(reason="s1"), m.StopReply)
    assert stop.stopped
    assert stop.execution_id is None
    assert stop.cancelled == ("s1-long",)
    res = idle.watch.result("s1-long")
    assert (res.status, res.message) == ("cancelled", "stop (s1)")
    idle.sim.gate.set()  # the check completes: its motion must not start
    _settle_checks(idle)
    assert not idle.watch.ran("s1-long")
    assert [r.status for r in idle.watch.results["s1-long"]] == ["cancelled"]


def test_the_cancelled_request_is_answered_with_why(idle: Rig) -> None:
    idle.sim.gate.clear()
    a = Pending(idle.client, keys.ROBOT_EXECUTE, _execute(idle, "s1-why", OWNER, 5.0))
    idle.sim.wait_in_check()
    request(idle.client, keys.ROBOT_STOP, m.StopRequest(reason="why"), m.StopReply)
    with pytest.raises(RemoteError) as err:
        a.reply(m.ExecuteReply)
    assert (
        err.value.reply.message == "execution 's1-why' was cancelled before it started: stop (why)"
    )


def test_an_owner_dying_while_its_motion_is_checked_cancels_it(idle: Rig, router: Router) -> None:
    """Issue 17 S1, second attack (in-process: the owner's session closes; the process
    version with kill -9 is in test_service_attacks)."""
    doomed = zenoh.open(client_config([router.endpoint], env={}))
    try:
        token = doomed.liveliness().declare_token(keys.alive("arb-doomed"))  # noqa: F841 - held
        _wait_token(idle, "arb-doomed")
        idle.sim.gate.clear()
        Pending(doomed, keys.ROBOT_EXECUTE, _execute(idle, "s1-owner", "arb-doomed", 30.0))
        idle.sim.wait_in_check()
    finally:
        doomed.close()  # type: ignore[no-untyped-call]
    res = idle.watch.result("s1-owner")
    assert res.status == "cancelled"
    assert res.message == "owner 'arb-doomed' went away (crashed or lost its connection)"
    idle.sim.gate.set()
    _settle_checks(idle)
    assert not idle.watch.ran("s1-owner")
    err = _refused(idle, _execute(idle, "s1-owner-2", "arb-doomed"))
    assert "holds no liveliness token" in err.message


def test_an_owner_dying_stops_its_running_motion(idle: Rig, router: Router) -> None:
    doomed = zenoh.open(client_config([router.endpoint], env={}))
    try:
        token = doomed.liveliness().declare_token(keys.alive("arb-doomed-2"))  # noqa: F841 - held
        _wait_token(idle, "arb-doomed-2")
        req = _execute(idle, "owner-run", "arb-doomed-2", 20.0)
        request(doomed, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=30)
        time.sleep(0.3)
    finally:
        doomed.close()  # type: ignore[no-untyped-call]
    res = idle.watch.result("owner-run")
    assert res.status == "stopped"
    assert res.message.startswith("owner 'arb-doomed-2' went away")


# ------------------------------------------------------------------ V3: the operator's hand


def test_the_simulated_operator_never_moves_the_arm_behind_a_motion(idle: Rig) -> None:
    here = _here(idle)
    aside = _line(here + np.array([0.0, 0.03, 0.0]), 1.0)
    place = m.OperatorScript(script_id="v3-place", kind="place", path=aside)
    teach = m.OperatorScript(script_id="v3-teach", kind="teach", path=_line(here, 1.0))
    request(idle.client, keys.ROBOT_EXECUTE, _execute(idle, "v3-run", OWNER, 20.0),
            m.ExecuteReply, timeout=30)  # fmt: skip
    running = "busy: execution 'v3-run' of owner 'arb-owner' is running"
    for script in (place, teach):
        err = _refused(idle, script, keys.OPERATOR_SCRIPT)
        assert (err.code, err.message) == (m.ErrorCode.BUSY, running)
    # a correcting hand pushes only in impedance mode (the owner's choice); letting go is
    # always allowed
    correct = m.OperatorScript(script_id="v3-correct", kind="correct", path=_line(here, 20.0))
    request(idle.client, keys.OPERATOR_SCRIPT, correct, m.OperatorScriptReply, timeout=30)
    cancel = m.OperatorScript(script_id="v3-cancel", kind="cancel")
    request(idle.client, keys.OPERATOR_SCRIPT, cancel, m.OperatorScriptReply)
    request(idle.client, keys.ROBOT_STOP, m.StopRequest(reason="v3"), m.StopReply)
    assert idle.watch.result("v3-run").status == "stopped"
    assert not idle.watch.ran("v3-place")
    # place is a motion of owner "operator": it excludes the others while it runs
    deadline = time.monotonic() + 10
    while idle.sim.reference is not None:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    request(idle.client, keys.OPERATOR_SCRIPT, place, m.OperatorScriptReply, timeout=30)
    err = _refused(idle, _execute(idle, "v3-after", OWNER))
    assert err.message == "busy: execution 'v3-place' of owner 'operator' is running"
    assert idle.watch.result("v3-place").status == "completed"


# ------------------------------------------------------------------ V4: bounded requests


def test_a_request_longer_than_a_work_cycle_is_refused_at_once(idle: Rig) -> None:
    idle.sim.gate.clear()  # refused without a check: nothing reaches the gate
    seconds = 2 * MAX_EXECUTION_S
    err = _refused(idle, _execute(idle, "v4-long", OWNER, seconds))
    assert err.field == "trajectory" and "too long" in err.message and "work cycle" in err.message
    long_path = _line(_here(idle), seconds, rate_hz=2.0)
    teach = m.OperatorScript(script_id="v4-teach", kind="teach", path=long_path)
    assert "too long" in _refused(idle, teach, keys.OPERATOR_SCRIPT).message
    assert not idle.sim.waiting.acquire(timeout=0.1)


def test_the_check_queue_is_bounded_and_a_stop_empties_it(idle: Rig) -> None:
    idle.sim.gate.clear()
    here = _here(idle)

    def correct(i: int) -> m.OperatorScript:
        return m.OperatorScript(script_id=f"v4-c{i}", kind="correct", path=_line(here, 1.0))

    waiting = [Pending(idle.client, keys.OPERATOR_SCRIPT, correct(i)) for i in range(CHECK_QUEUE)]
    idle.sim.wait_in_check()
    deadline = time.monotonic() + 30
    while len(idle.robot._jobs) < CHECK_QUEUE:  # every one admitted (in whatever order)
        assert time.monotonic() < deadline
        time.sleep(0.01)
    err = _refused(idle, correct(CHECK_QUEUE), keys.OPERATOR_SCRIPT)
    assert err.code == m.ErrorCode.BUSY and "waiting for their trajectory check" in err.message
    stop = request(idle.client, keys.ROBOT_STOP, m.StopRequest(reason="v4"), m.StopReply)
    assert stop.cancelled == ()  # scripts are not motions, but they are cancelled too
    for p in waiting:
        with pytest.raises(RemoteError, match="cancelled before it started: stop"):
            p.reply(m.OperatorScriptReply)
