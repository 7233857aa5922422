"""Issue 17's S1 attacks against robot-sim as a real process, scaled down in duration, and
a fault of its control loop.

S1 as found: an execute with a 150 s path, the client giving up after 5 s: the stop
answered ``{"stopped": false}`` and the robot started the motion 14.5 s after the
request; a process holding ``lap/<cell>/alive/<owner>`` executed as that owner and was killed -9
while its motion was still being checked: the robot started it 12.6 s after the owner
died. Here: nothing starts after the stop or the owner's death (a probe motion checked
after the long one completes first), and the long motion's result says why.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError, request
from lap_common.bus.zenoh_config import client_config
from lap_common.core.trajectory import Trajectory
from lap_common.tools.supervisor import Router, spawn, stop, wait_for_token

#: the S1 attacks timed as reported (a client giving up after seconds): the slow pass
pytestmark = pytest.mark.slow

OWNER = "attack-client"
#: The long path (as in the issue): its check still runs when the client gives up.
LONG_S = 150.0
LONG_HZ = 500.0


def _env(router: Router, tmp: Path) -> dict[str, str]:
    return {
        "LAP_ZENOH_CONNECT": router.endpoint,
        "LAP_SESSION": "test-robot-attacks",
        "LAP_RECORDINGS_DIR": str(tmp / "recordings"),
        "LAP_DATA_DIR": str(tmp / "data"),
    }


@pytest.fixture(scope="module")
def robot(router: Router, tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    tmp = tmp_path_factory.mktemp("robot-attacks")
    proc = spawn([sys.executable, "-m", "services.robot_sim"], _env(router, tmp))
    try:
        wait_for_token(router.endpoint, keys.alive("robot-sim"), timeout=60.0, proc=proc)
        yield
    finally:
        stop(proc)


class Watch:
    """Results, and when each execution was last seen running on the state stream."""

    def __init__(self, session: zenoh.Session) -> None:
        self.results: dict[str, list[m.ExecutionResult]] = {}
        self.seen: dict[str, tuple[float, float]] = {}  # id -> (first, last) wall time
        self.here = np.zeros(3)
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(keys.ROBOT_EXECUTION_ALL, self._on_result),
            session.declare_subscriber(keys.ROBOT_STATE, self._on_state),
        ]

    def _on_result(self, sample: zenoh.Sample) -> None:
        res = m.decode(m.ExecutionResult, sample.payload.to_bytes())
        with self._lock:
            self.results.setdefault(res.execution_id, []).append(res)

    def _on_state(self, sample: zenoh.Sample) -> None:
        st = m.decode(m.RobotState, sample.payload.to_bytes())
        now = time.monotonic()
        with self._lock:
            self.here = np.array(st.ee_position)
            if st.execution_id is not None:
                first = self.seen.get(st.execution_id, (now, now))[0]
                self.seen[st.execution_id] = (first, now)

    def result(self, eid: str, timeout: float = 60.0) -> m.ExecutionResult:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if eid in self.results:
                    return self.results[eid][0]
            time.sleep(0.01)
        raise AssertionError(f"no result for {eid} within {timeout} s")

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()  # type: ignore[no-untyped-call]


@pytest.fixture
def client(router: Router, robot: None) -> Iterator[tuple[zenoh.Session, Watch]]:
    session = zenoh.open(client_config([router.endpoint], env={}))
    token = session.liveliness().declare_token(keys.alive(OWNER))
    watch = Watch(session)
    try:
        time.sleep(0.3)  # robot-sim sees the token
        yield session, watch
    finally:
        watch.close()
        token.undeclare()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]


def long_path(start: np.ndarray) -> m.TrajectoryMsg:
    """A slow circle of 2 cm radius on the plate, LONG_S at LONG_HZ, from ``start``."""
    t = np.arange(0.0, LONG_S, 1.0 / LONG_HZ)
    phase = 2 * np.pi * t / 20.0
    y = start + 0.02 * np.column_stack([np.sin(phase), 1 - np.cos(phase), 0 * t])
    return m.TrajectoryMsg.from_trajectory(Trajectory(t, y))


def _probe(session: zenoh.Session, watch: Watch, eid: str) -> None:
    """A short motion, checked after everything queued before it: when it has completed,
    the check of the long path is over too."""
    t = np.linspace(0.0, 0.5, 50)
    y = watch.here + np.outer(0.5 - 0.5 * np.cos(np.pi * t / 0.5), [0.0, 0.005, 0.0])
    req = m.ExecuteRequest(
        execution_id=eid, trajectory=m.TrajectoryMsg.from_trajectory(Trajectory(t, y)), owner=OWNER
    )
    request(session, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=120)
    assert watch.result(eid).status == "completed"


def _nothing_started_after(watch: Watch, eid: str, stopped_at: float) -> str:
    """The long motion never ran after ``stopped_at`` (beyond a stop's deceleration)."""
    res = watch.result(eid)
    seen = watch.seen.get(eid)
    if res.status == "cancelled":
        assert seen is None, f"{eid} was cancelled, yet it ran"
    else:
        assert res.status == "stopped", res
        assert seen is not None and seen[1] < stopped_at + 0.5, f"{eid} ran on after the stop"
    return res.status


def test_s1_a_stop_cancels_a_motion_whose_client_gave_up(
    client: tuple[zenoh.Session, Watch],
) -> None:
    session, watch = client
    req = m.ExecuteRequest(execution_id="s1-gave-up", trajectory=long_path(watch.here), owner=OWNER)
    t0 = time.monotonic()
    # the client gives up after 1 s (robot-sim has the request by then: a stop cannot
    # cancel what has not arrived); the check may or may not be over
    with contextlib.suppress(NoReplyError, RemoteError):
        request(session, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=1.0)
    reply = request(session, keys.ROBOT_STOP, m.StopRequest(reason="attack"), m.StopReply)
    stopped_at = time.monotonic()
    assert reply.stopped
    status = _nothing_started_after(watch, "s1-gave-up", stopped_at)
    if status == "cancelled":
        assert reply.cancelled == ("s1-gave-up",)
        assert watch.result("s1-gave-up").message == "stop (attack)"
    else:  # the check was over before the stop: the stop stopped it instead
        assert reply.execution_id == "s1-gave-up"
    _probe(session, watch, "s1-probe-1")
    _nothing_started_after(watch, "s1-gave-up", stopped_at)
    print(f"S1 (client gave up, stop after {stopped_at - t0:.2f} s): {status}")


_COMMANDER = """
import sys, time, zenoh, numpy as np
from lap_common.bus import keys, messages as m
from lap_common.bus.zenoh_config import client_config
ep, name = sys.argv[1], sys.argv[2]
s = zenoh.open(client_config([ep], env={}))
token = s.liveliness().declare_token(keys.alive(name))
time.sleep(0.5)
req = m.ExecuteRequest.model_validate_json(sys.stdin.buffer.read())
replies = s.get(keys.ROBOT_EXECUTE, payload=m.encode(req), timeout=600)
print("sent", flush=True)
time.sleep(600)
"""


def test_s1_an_owner_killed_while_its_motion_is_checked_never_gets_it_started(
    client: tuple[zenoh.Session, Watch], router: Router
) -> None:
    session, watch = client
    name = f"attack-commander-{os.getpid()}"
    req = m.ExecuteRequest(execution_id="s1-orphan", trajectory=long_path(watch.here), owner=name)
    proc = subprocess.Popen(
        [sys.executable, "-c", _COMMANDER, router.endpoint, name],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(m.encode(req))
        proc.stdin.close()
        assert b"sent" in proc.stdout.readline()
        time.sleep(0.3)
        os.killpg(proc.pid, signal.SIGKILL)
        killed_at = time.monotonic()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    res = watch.result("s1-orphan")
    status = _nothing_started_after(watch, "s1-orphan", killed_at)
    assert res.message.startswith(f"owner {name!r} went away"), res.message
    _probe(session, watch, "s1-probe-2")
    _nothing_started_after(watch, "s1-orphan", killed_at)
    print(f"S1 (owner killed -9 0.3 s after its execute): {status}: {res.message}")
