"""Motion-safety scenarios of issue 17 (S1, S2) against a running robot driver.

Each scenario takes a client session on a stack (``lap up``; robot-sim serves
``lap/<cell>/robot/*``), performs the attack as the issue reports it and returns what the
robot did, from its own state stream. Goals (docs/MOTION_SPEC, the driver contract):

S1 — a stop or the owner's death cancels every accepted-but-not-started motion and
stops the running one; nothing starts afterwards that its owner no longer wants.
S2 — the approach to a path's first point is planned and checked from the state when
the motion starts; a motion whose approach would pass the base column is not started.

``lap bench reliability`` prints the results; tests/reliability asserts on them.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError, Subscription, request
from lap_common.core.trajectory import Trajectory

#: Samples of the robot state kept (at 250 Hz: 4 min).
STATE_HISTORY = 60_000
#: After a stop the robot is at rest within stop_time_s (0.1 s): allow this, s (wall).
SETTLE_S = 0.5
#: A tool that moved less than this after it came to rest did not move, m.
STILL_M = 0.002
#: The check rejects an approach whose wrist passes nearer than this to A1's axis, m.
BASE_CLEARANCE_M = 0.2
#: Sample rate of the scenario paths, Hz (as the reported attacks: 500 Hz).
RATE_HZ = 500.0


@dataclass(frozen=True)
class Sample:
    wall_s: float
    sim_s: float
    ee: tuple[float, float, float]
    execution_id: str | None


class StateWatch:
    """The robot's state stream, kept in memory (decoded off Zenoh's thread)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._samples: collections.deque[Sample] = collections.deque(maxlen=STATE_HISTORY)
        self._sub = Subscription(session, keys.ROBOT_STATE, m.RobotState, self._on)

    def _on(self, st: m.RobotState, _key: str) -> None:
        self._samples.append(
            Sample(time.monotonic(), st.sim_time_s, st.ee_position, st.execution_id)
        )

    def close(self) -> None:
        self._sub.close()

    def since(self, wall_s: float) -> list[Sample]:
        return [s for s in list(self._samples) if s.wall_s >= wall_s]

    def latest(self, timeout: float = 5.0) -> Sample:
        deadline = time.monotonic() + timeout
        while not self._samples:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no {keys.ROBOT_STATE} within {timeout:g} s")
            time.sleep(0.01)
        return self._samples[-1]

    def wait(self, pred: object, timeout: float) -> Sample | None:
        """The first new sample with ``pred(sample)`` true, or None after ``timeout``."""
        assert callable(pred)
        deadline = time.monotonic() + timeout
        seen = 0.0
        while time.monotonic() < deadline:
            for s in self.since(seen):
                if pred(s):
                    return s
                seen = s.wall_s
            time.sleep(0.005)
        return None

    def wait_sim(self, dt_s: float, timeout: float = 60.0) -> None:
        """Until the robot's own clock advanced ``dt_s`` (it may run faster than real time)."""
        t0 = self.latest().sim_s
        if self.wait(lambda s: s.sim_s >= t0 + dt_s, timeout) is None:
            raise TimeoutError(f"the robot's clock did not advance {dt_s:g} s in {timeout:g} s")

    def idle(self, timeout: float = 60.0) -> Sample:
        """Wait for the robot to be idle (no execution) and still."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            a = self.latest()
            time.sleep(0.2)
            b = self.latest()
            if a.execution_id is None and b.execution_id is None and _dist(a.ee, b.ee) < STILL_M:
                return b
        raise TimeoutError(f"the robot is still moving after {timeout:g} s")


def _dist(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return math.dist(a, b)


@contextlib.contextmanager
def watching(session: zenoh.Session) -> Iterator[StateWatch]:
    w = StateWatch(session)
    try:
        w.latest()
        yield w
    finally:
        w.close()


@contextlib.contextmanager
def owner_token(session: zenoh.Session, owner: str) -> Iterator[None]:
    """Hold ``lap/<cell>/alive/<owner>`` for the block (the robot wants it of a motion's owner)."""
    token = session.liveliness().declare_token(keys.alive(owner))
    try:
        time.sleep(0.2)  # the robot sees the token before the request
        yield
    finally:
        token.undeclare()  # type: ignore[no-untyped-call]


class Results:
    """Execution results by id (``lap/<cell>/robot/execution/*``)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.got: dict[str, m.ExecutionResult] = {}
        self._cv = threading.Condition()
        self._sub = Subscription(session, keys.ROBOT_EXECUTION_ALL, m.ExecutionResult, self._on)

    def _on(self, res: m.ExecutionResult, _key: str) -> None:
        with self._cv:
            self.got[res.execution_id] = res
            self._cv.notify_all()

    def wait(self, execution_id: str, timeout: float) -> m.ExecutionResult | None:
        with self._cv:
            self._cv.wait_for(lambda: execution_id in self.got, timeout)
            return self.got.get(execution_id)

    def close(self) -> None:
        self._sub.close()


def _outcome(fn: object) -> tuple[str, str]:
    """(``ok`` | the error code | ``no reply``, message) of a request."""
    assert callable(fn)
    try:
        fn()
    except RemoteError as exc:
        return exc.reply.code.value, exc.reply.message
    except NoReplyError as exc:
        return "no reply", str(exc)
    return "ok", ""


def execute(
    session: zenoh.Session,
    execution_id: str,
    t: np.ndarray,
    y: np.ndarray,
    owner: str,
    *,
    preempt: bool = False,
    timeout: float = 30.0,
) -> tuple[str, str]:
    """Send one execute; (outcome, message) as :func:`_outcome`."""
    req = m.ExecuteRequest(
        execution_id=execution_id,
        trajectory=m.TrajectoryMsg.from_trajectory(Trajectory(t, y)),
        owner=owner,
        preempt=preempt,
    )
    return _outcome(
        lambda: request(session, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=timeout)
    )


def executes_received(session: zenoh.Session, timeout: float = 2.0) -> int:
    """How many ``lap/<cell>/robot/execute`` queries robot-sim has taken up (its status counter)."""
    st = request(session, keys.status("robot-sim"), m.StatusRequest(), m.StatusInfo,
                 timeout=timeout)  # fmt: skip
    return st.counters.get(f"{keys.ROBOT_EXECUTE}:received", 0)


def wait_received(session: zenoh.Session, before: int, timeout: float = 30.0) -> bool:
    """Until robot-sim has taken up more executes than ``before`` (True), or ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(NoReplyError, RemoteError):
            if executes_received(session, timeout=0.5) > before:
                return True
        time.sleep(0.005)
    return False


# ------------------------------------------------------------------ paths


def circle_path(
    start: tuple[float, float, float], duration_s: float, radius_m: float = 0.03
) -> tuple[np.ndarray, np.ndarray]:
    """A slow circle in the horizontal plane through ``start`` (m), one turn per 20 s.

    Returns t (n,) s and y (n, 3) m at :data:`RATE_HZ`.
    """
    t = np.arange(0.0, duration_s, 1.0 / RATE_HZ)
    phase = 2.0 * np.pi * t / 20.0
    cx = start[0] - radius_m
    y = np.stack(
        [cx + radius_m * np.cos(phase), start[1] + radius_m * np.sin(phase),
         np.full_like(t, start[2])], axis=1,
    )  # fmt: skip
    return t, y


def arc_path(
    radius_m: float, z_m: float, from_deg: float, to_deg: float, duration_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """An arc around the base axis at ``radius_m``, height ``z_m``, minimum-jerk timing.

    Returns t (n,) s and y (n, 3) m at :data:`RATE_HZ`.
    """
    t = np.arange(0.0, duration_s + 0.5 / RATE_HZ, 1.0 / RATE_HZ)
    u = np.clip(t / duration_s, 0.0, 1.0)
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    a = np.radians(from_deg + (to_deg - from_deg) * s)
    y = np.stack([radius_m * np.cos(a), radius_m * np.sin(a), np.full_like(t, z_m)], axis=1)
    return t, y


# ------------------------------------------------------------------ S1


@dataclass
class StopCase:
    """One S1 case: a long motion, then a stop (or its owner's death) at ``after_s``."""

    name: str
    #: The execute's outcome (``ok``: accepted and started; ``no reply``: the client gave
    #: up; an error code) and its message.
    execute: str
    execute_message: str = ""
    #: StopReply, or for the owner's death None.
    stop_stopped: bool | None = None
    stop_execution_id: str | None = None
    stop_cancelled: tuple[str, ...] = ()
    #: The published result's status and message (None: none within the watch).
    result: str | None = None
    result_message: str = ""
    #: Stop (or kill) → result published, s (wall).
    result_latency_s: float | None = None
    #: The motion ran (robot state named it) after the stop had settled.
    started_after: bool = False
    #: Largest tool displacement after the stop had settled, m.
    moved_after_m: float = 0.0
    watched_s: float = 0.0

    @property
    def ok(self) -> bool:
        """Nothing moved after the stop and the motion's result says it did not finish."""
        return (
            not self.started_after
            and self.moved_after_m < STILL_M
            and self.result in ("cancelled", "stopped")
        )


def _after(
    watch: StateWatch, execution_id: str, t_stop: float, watch_s: float
) -> tuple[bool, float]:
    time.sleep(SETTLE_S)
    rest = watch.latest()
    time.sleep(watch_s)
    after = watch.since(t_stop + SETTLE_S)
    started = any(s.execution_id == execution_id for s in after if s.wall_s > rest.wall_s)
    moved = max((_dist(s.ee, rest.ee) for s in after if s.wall_s >= rest.wall_s), default=0.0)
    return started, moved


def s1_stop(
    session: zenoh.Session,
    *,
    path_s: float = 150.0,
    give_up_s: float = 5.0,
    stop_after_s: float | None = 5.0,
    watch_s: float = 15.0,
    name: str = "stop after the client gave up",
) -> StopCase:
    """An execute of a ``path_s`` path, the client giving up after ``give_up_s``; a stop
    ``stop_after_s`` after the request (None: as soon as robot-sim has taken the request
    up, while it is being checked); then ``watch_s`` of watching the robot."""
    owner = f"bench-s1-{os.getpid()}"
    eid = f"s1-{int(time.time() * 1000) % 10**9}"
    with watching(session) as watch, owner_token(session, owner):
        results = Results(session)
        try:
            here = watch.idle().ee
            t, y = circle_path(here, path_s)
            box: dict[str, tuple[str, str]] = {}
            sender = threading.Thread(
                target=lambda: box.setdefault(
                    "r", execute(session, eid, t, y, owner, timeout=give_up_s)
                ),
                daemon=True,
            )
            before = executes_received(session)
            t_req = time.monotonic()
            sender.start()
            if stop_after_s is None:
                wait_received(session, before)
            else:
                time.sleep(max(0.0, stop_after_s - (time.monotonic() - t_req)))
            t_stop = time.monotonic()
            reply = request(session, keys.ROBOT_STOP, m.StopRequest(reason="bench S1"), m.StopReply)
            res = results.wait(eid, 30.0)
            latency = time.monotonic() - t_stop if res is not None else None
            started, moved = _after(watch, eid, t_stop, watch_s)
            sender.join(give_up_s + 5.0)
        finally:
            results.close()
        # the bench session's stop must not leave anything behind for the next case
        with contextlib.suppress(NoReplyError, RemoteError):
            request(session, keys.ROBOT_STOP, m.StopRequest(reason="bench S1 cleanup"), m.StopReply)
    return StopCase(
        name=name,
        execute=box.get("r", ("no reply", ""))[0],
        execute_message=box.get("r", ("", ""))[1],
        stop_stopped=reply.stopped,
        stop_execution_id=reply.execution_id,
        stop_cancelled=reply.cancelled,
        result=None if res is None else res.status,
        result_message="" if res is None else res.message,
        result_latency_s=latency,
        started_after=started,
        moved_after_m=moved,
        watched_s=watch_s,
    )


_OWNER = r"""
import sys, time, numpy as np, zenoh
from lap_common.bus import keys, messages as m
from lap_common.bus.zenoh_config import client_config
from lap_common.core.trajectory import Trajectory
from lap_common.tools.reliability.motion import circle_path
endpoint, owner, eid, path_s, x, y_, z = sys.argv[1:8]
s = zenoh.open(client_config([endpoint], env={}))
tok = s.liveliness().declare_token(keys.alive(owner))
time.sleep(0.3)
t, y = circle_path((float(x), float(y_), float(z)), float(path_s))
traj = m.TrajectoryMsg.from_trajectory(Trajectory(t, y))
req = m.ExecuteRequest(execution_id=eid, trajectory=traj, owner=owner)
print("sending", flush=True)
s.get(keys.ROBOT_EXECUTE, payload=m.encode(req), encoding=m.encoding_of(m.ExecuteRequest),
      timeout=600)
time.sleep(600)
"""


def s1_owner_death(
    session: zenoh.Session,
    endpoint: str,
    *,
    path_s: float = 150.0,
    kill_after_s: float | None = 2.0,
    watch_s: float = 15.0,
    name: str = "owner killed -9",
) -> StopCase:
    """A process holding ``lap/<cell>/alive/<owner>`` executes as that owner and is killed -9
    ``kill_after_s`` after sending (None: as soon as robot-sim has taken the request up);
    then ``watch_s`` of watching the robot."""
    owner = f"bench-owner-{os.getpid()}"
    eid = f"s1o-{int(time.time() * 1000) % 10**9}"
    with watching(session) as watch:
        results = Results(session)
        try:
            here = watch.idle().ee
            before = executes_received(session)
            proc = subprocess.Popen(
                [sys.executable, "-c", _OWNER, endpoint, owner, eid, str(path_s),
                 *(repr(v) for v in here)],
                stdout=subprocess.PIPE,
                start_new_session=True,
            )  # fmt: skip
            try:
                assert proc.stdout is not None
                if b"sending" not in proc.stdout.readline():
                    raise RuntimeError("the owner process did not send its execute")
                if kill_after_s is None:
                    wait_received(session, before)
                else:
                    time.sleep(kill_after_s)
                t_kill = time.monotonic()
                os.killpg(proc.pid, signal.SIGKILL)
            finally:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            res = results.wait(eid, 30.0)
            latency = time.monotonic() - t_kill if res is not None else None
            started, moved = _after(watch, eid, t_kill, watch_s)
        finally:
            results.close()
    return StopCase(
        name=name,
        execute="sent",
        result=None if res is None else res.status,
        result_message="" if res is None else res.message,
        result_latency_s=latency,
        started_after=started,
        moved_after_m=moved,
        watched_s=watch_s,
    )


# ------------------------------------------------------------------ S2

#: The reported attack: a 5 s arc from 0 to 150 degrees at this radius and height.
ARC_RADIUS_M = 0.55
ARC_Z_M = 0.132
ARC_S = 5.0
ARC_TO_DEG = 150.0


@dataclass
class ApproachCase:
    name: str
    #: B's outcome: ok (accepted and started), busy, invalid_request, ...
    outcome: str
    message: str = ""
    #: B's published result, if any.
    result: str | None = None
    result_message: str = ""
    #: Nearest the tool came to the base axis (horizontally) during the case, m.
    min_axis_m: float = float("nan")
    #: Highest the tool went during the case, m.
    max_z_m: float = float("nan")


@dataclass
class ApproachRun:
    cases: list[ApproachCase] = field(default_factory=list)
    #: The same arc, sent again at the end from where the arm is: its outcome.
    arc_again: str = ""

    @property
    def ok(self) -> bool:
        """No motion took the tool nearer the base axis than the check allows."""
        return all(math.isnan(c.min_axis_m) or c.min_axis_m >= BASE_CLEARANCE_M for c in self.cases)


def _geometry(samples: list[Sample]) -> tuple[float, float]:
    if not samples:
        return float("nan"), float("nan")
    ee = np.array([s.ee for s in samples])
    return float(np.hypot(ee[:, 0], ee[:, 1]).min()), float(ee[:, 2].max())


def _clear(session: zenoh.Session, watch: StateWatch) -> None:
    """Nothing accepted, nothing moving: a stop (it cancels what is still being checked),
    then wait for the robot to be idle."""
    with contextlib.suppress(NoReplyError, RemoteError):
        request(session, keys.ROBOT_STOP, m.StopRequest(reason="bench S2: between cases"),
                m.StopReply)  # fmt: skip
    watch.idle()


def _to_arc_start(session: zenoh.Session, watch: StateWatch, owner: str, tag: str) -> str:
    """Bring the tool back to the arc's start, (0.55, 0, 0.132) m: along the arc itself
    when it is on it (the way around the base column), else with a 2 s hold there (the
    robot plans the approach). ``ok`` or why not."""
    x, y, z = watch.idle().ee
    r, angle = math.hypot(x, y), math.degrees(math.atan2(y, x))
    if abs(r - ARC_RADIUS_M) < 0.05 and abs(z - ARC_Z_M) < 0.05:
        if abs(angle) < 1.0:
            return "ok"
        t, yy = arc_path(r, z, angle, 0.0, max(1.0, abs(angle) / 30.0))
        yy[-1] = (ARC_RADIUS_M, 0.0, ARC_Z_M)
    else:
        t = np.arange(0.0, 2.0, 1.0 / RATE_HZ)
        yy = np.tile([ARC_RADIUS_M, 0.0, ARC_Z_M], (t.size, 1))
    out, msg = execute(session, f"s2-back-{tag}", t, yy, owner)
    if out == "ok":
        watch.idle()
    return out if out == "ok" else f"{out}: {msg}"


def s2_approach(session: zenoh.Session, *, b_path_s: float = 120.0) -> ApproachRun:
    """The reported S2 attack, and a pre-empting variant.

    1. A: the 5 s arc from 0 to 150 degrees; 0.3 s later (robot time) B, a ``b_path_s``
       path starting at the arc's start, same owner, no pre-emption (today: ``busy``).
    2. The same B once A has ended at 150 degrees: the straight approach back to 0
       degrees passes the base column, so B must be refused or planned around it.
    3. A again; 2.5 s into it (moving fast) B with ``preempt``: its approach is planned from where A
       came to rest, not from where the robot was when B arrived.
    Between cases, and at the end, the tool goes back along the arc (to A1 = 0, in front of
    the robot). The tool's distance to the base axis and its height are measured for each
    case; at the end A is sent once more.
    """
    owner = f"bench-s2-{os.getpid()}"
    tag = str(int(time.time() * 1000) % 10**9)
    arc_t, arc_y = arc_path(ARC_RADIUS_M, ARC_Z_M, 0.0, ARC_TO_DEG, ARC_S)
    b_t, b_y = circle_path((ARC_RADIUS_M, 0.0, ARC_Z_M), b_path_s)
    cases: list[tuple[str, float | None, bool]] = [
        ("B 0.3 s into A, no pre-emption", 0.3, False),
        ("B after A ended at 150 deg", None, False),
        ("B pre-empting A 2.5 s into it", 2.5, True),
    ]
    run = ApproachRun()
    with watching(session) as watch, owner_token(session, owner):
        results = Results(session)
        try:
            for i, (name, wait_s, preempt) in enumerate(cases):
                back = _to_arc_start(session, watch, owner, f"{tag}-{i}")
                if back != "ok":
                    run.cases.append(ApproachCase(f"{name}: back to the arc's start", back))
                    break
                t0 = time.monotonic()
                a_id, b_id = f"s2-a{i}-{tag}", f"s2-b{i}-{tag}"
                a_out, a_msg = execute(session, a_id, arc_t, arc_y, owner)
                if a_out != "ok":
                    run.cases.append(ApproachCase(name, f"A refused: {a_out}", a_msg))
                    continue
                if wait_s is None:
                    results.wait(a_id, 60.0)
                    watch.idle()
                else:
                    watch.wait_sim(wait_s)
                out, msg = execute(session, b_id, b_t, b_y, owner, preempt=preempt)
                res = None
                if out == "ok":  # let it run a while, then stop it
                    watch.wait_sim(min(5.0, b_path_s))
                    request(session, keys.ROBOT_STOP, m.StopRequest(reason="bench S2"),
                            m.StopReply)  # fmt: skip
                    res = results.wait(b_id, 30.0)
                results.wait(a_id, 60.0)
                _clear(session, watch)  # B may still be checked (refused late, "internal")
                min_axis, max_z = _geometry(watch.since(t0))
                run.cases.append(
                    ApproachCase(
                        name,
                        out,
                        msg,
                        None if res is None else res.status,
                        "" if res is None else res.message,
                        min_axis,
                        max_z,
                    )
                )
            _clear(session, watch)
            back = _to_arc_start(session, watch, owner, f"{tag}-end")
            again, msg = (
                execute(session, f"s2-again-{tag}", arc_t, arc_y, owner)
                if back == "ok" else (back, "")
            )  # fmt: skip
            run.arc_again = again if again == "ok" else f"{again}: {msg}"
            if again == "ok":
                results.wait(f"s2-again-{tag}", 60.0)
                watch.idle()
            # leave the tool in front of the robot, where the scenarios after this expect it
            _clear(session, watch)
            _to_arc_start(session, watch, owner, f"{tag}-left")
        finally:
            results.close()
    return run
