"""Fault scenarios against a running stack (``lap up``): kill -9, router restarts, lost owners.

Each scenario takes the router endpoint of a stack that ``lap up`` supervises (so a
killed process comes back by itself), does one kind of damage, and returns what it
measured. ``tests/reliability`` asserts on the results; ``lap bench reliability``
prints them.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError, request
from lap_common.bus.zenoh_config import client_config
from lap_common.core.examples import EightSpec, eight_correction, eight_demo
from lap_common.tools.reliability import SERVICE_NAMES
from lap_common.tools.supervisor import port_open


@contextlib.contextmanager
def client(endpoint: str) -> Iterator[zenoh.Session]:
    """A client session on ``endpoint`` (no LAP_* environment), closed at the end."""
    session = zenoh.open(client_config([endpoint], env={}))
    try:
        yield session
    finally:
        session.close()  # type: ignore[no-untyped-call]


def status(session: zenoh.Session, name: str, timeout: float = 2.0) -> m.StatusInfo | None:
    """``lap/<cell>/status/<name>``, or None when nobody answers."""
    try:
        return request(session, keys.status(name), None, m.StatusInfo, timeout=timeout)
    except (NoReplyError, RemoteError):
        return None


def alive(session: zenoh.Session, timeout: float = 0.5) -> set[str]:
    """Names of the liveliness tokens ``lap/<cell>/alive/*`` visible now."""
    replies = session.liveliness().get(keys.ALIVE_ALL, timeout=timeout)
    return {keys.last_chunk(str(r.ok.key_expr)) for r in replies if r.ok is not None}


def wait_new_pid(session: zenoh.Session, name: str, old_pid: int, timeout: float) -> m.StatusInfo:
    """Wait until ``name`` answers its status query from a process other than ``old_pid``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = status(session, name, timeout=0.5)
        if st is not None and st.pid != old_pid:
            return st
        time.sleep(0.05)
    raise TimeoutError(f"{name} did not come back within {timeout:g} s of being killed")


# ------------------------------------------------------------------ kill -9


@dataclass
class KillResult:
    service: str
    old_pid: int
    new_pid: int
    #: kill -9 → the new process answers its status query, s
    restart_s: float


def kill_service(session: zenoh.Session, name: str, timeout: float = 60.0) -> KillResult:
    """kill -9 the process serving ``name``; wait for ``lap up`` to restart it."""
    st = status(session, name)
    if st is None:
        raise RuntimeError(f"{name} does not answer lap/<cell>/status/{name}")
    t0 = time.monotonic()
    os.kill(st.pid, signal.SIGKILL)
    new = wait_new_pid(session, name, st.pid, timeout)
    return KillResult(name, st.pid, new.pid, time.monotonic() - t0)


@dataclass
class StoreAudit:
    """kill -9 of the learning service while it stores versions, then an audit."""

    kills: int
    #: versions the service acknowledged (replied to) before it was killed
    acknowledged: int
    #: acknowledged versions missing after the restarts
    lost: int
    #: every version of every skill loads, and version numbers are 1..current
    consistent: bool
    #: requests in flight when the service died (no reply: the client may retry)
    unanswered: int
    problems: list[str] = field(default_factory=list)


def _adapt_payloads(rate_hz: float = 250.0) -> tuple[m.LearningCommand, m.LearningCommand]:
    spec = EightSpec(duration_s=6.0, rate_hz=rate_hz)
    d2, _ = eight_correction(spec)
    learn = m.LearningCommand(
        m.LearnRequest(
            skill="reliability", demonstration=m.TrajectoryMsg.from_trajectory(eight_demo(spec))
        )
    )
    adapt = m.LearningCommand(
        m.AdaptRequest(skill="reliability", correction=m.TrajectoryMsg.from_trajectory(d2))
    )
    return learn, adapt


def learning_kills(
    session: zenoh.Session, *, kills: int = 3, per_kill_s: float = 1.5, timeout: float = 60.0
) -> StoreAudit:
    """Adapt back to back while the learning service is killed ``kills`` times; audit.

    Every version the service acknowledged must be in the store after the restarts.
    """
    learn, adapt = _adapt_payloads()
    first = request(session, keys.LEARNING_COMMAND, learn, m.LearningReply, timeout=30)
    acked: set[int] = {first.skills[0].version}
    unanswered = 0
    stop = threading.Event()

    def storm() -> None:
        nonlocal unanswered
        while not stop.is_set():
            try:
                rep = request(session, keys.LEARNING_COMMAND, adapt, m.LearningReply, timeout=5)
            except NoReplyError:
                unanswered += 1
                time.sleep(0.05)
                continue
            except RemoteError:
                time.sleep(0.05)  # e.g. "busy" while restarting
                continue
            acked.add(rep.skills[0].versions[-1].version)

    worker = threading.Thread(target=storm, name="adapt-storm", daemon=True)
    worker.start()
    try:
        for _ in range(kills):
            time.sleep(per_kill_s)
            kill_service(session, "learning", timeout=timeout)
        time.sleep(per_kill_s)
    finally:
        stop.set()
        worker.join(30.0)
    return audit_skill(session, "reliability", acked, kills, unanswered)


def _list_when_back(session: zenoh.Session, timeout: float = 120.0) -> m.LearningReply:
    """The learning service's skill list, once it serves its command again.

    Its status answers before its command queryable is declared (the store loads in
    between): a list sent right after a restart gets no reply at all, at once, and on a
    loaded machine that window is seconds long. No reply is retried until ``timeout``."""
    deadline = time.monotonic() + timeout
    cmd = m.LearningCommand(m.ListSkillsRequest())
    while True:
        try:
            reply: m.LearningReply = request(
                session, keys.LEARNING_COMMAND, cmd, m.LearningReply, timeout=30
            )
            return reply
        except NoReplyError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def audit_skill(
    session: zenoh.Session, skill: str, acked: set[int], kills: int, unanswered: int
) -> StoreAudit:
    problems: list[str] = []
    listed = _list_when_back(session)
    info = next((s for s in listed.skills if s.skill == skill), None)
    present: set[int] = set()
    if info is None:
        problems.append(f"skill {skill!r} is missing")
    else:
        numbers = [v.version for v in info.versions]
        present = set(numbers)
        if numbers != list(range(1, len(numbers) + 1)):
            problems.append(f"versions are not 1..n: {numbers[:5]}...")
        for n in numbers:
            get = m.LearningCommand(m.GetSkillRequest(skill=skill, version=n))
            try:
                rep = request(session, keys.LEARNING_COMMAND, get, m.LearningReply, timeout=30)
            except (RemoteError, NoReplyError) as exc:
                problems.append(f"version {n} does not load: {exc}")
                continue
            if rep.trajectory is None or rep.trajectory.trajectory.n < 2:
                problems.append(f"version {n} has no trajectory")
    lost = acked - present
    if lost:
        problems.append(f"acknowledged versions lost: {sorted(lost)}")
    return StoreAudit(kills, len(acked), len(lost), not problems, unanswered, problems)


# ------------------------------------------------------------------ lost owner


@dataclass
class OwnerLoss:
    """A motion commanded by a process that is then killed -9."""

    #: kill → the robot reported the execution stopped, s
    stop_latency_s: float
    status: str
    message: str
    #: how much of the trajectory ran, s (of ``duration_s``)
    executed_s: float
    duration_s: float


_COMMANDER = """
import sys, time, zenoh
from lap_common.bus import keys, messages as m
from lap_common.core.examples import EightSpec, eight_demo
from lap_common.bus.runtime import request
from lap_common.bus.zenoh_config import client_config
ep, name = sys.argv[1], sys.argv[2]
s = zenoh.open(client_config([ep], env={}))
token = s.liveliness().declare_token(keys.alive(name))
traj = m.TrajectoryMsg.from_trajectory(eight_demo(EightSpec(duration_s=60.0, rate_hz=100.0)))
req = m.ExecuteRequest(execution_id=name, trajectory=traj, owner=name)
request(s, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=30)
print("executing", flush=True)
time.sleep(600)
"""


def owner_loss(endpoint: str, *, run_s: float = 1.0, timeout: float = 30.0) -> OwnerLoss:
    """A separate process commands a 60 s eight as its owner and is killed -9 mid-motion."""
    name = f"commander-{os.getpid()}"
    got: list[m.ExecutionResult] = []
    done = threading.Event()

    def on_result(sample: zenoh.Sample) -> None:
        got.append(m.decode(m.ExecutionResult, sample.payload.to_bytes()))
        done.set()

    with client(endpoint) as session:
        sub = session.declare_subscriber(keys.robot_execution(name), on_result)
        proc = subprocess.Popen(
            [sys.executable, "-c", _COMMANDER, endpoint, name],
            stdout=subprocess.PIPE,
            start_new_session=True,
        )
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()
            if b"executing" not in line:
                raise RuntimeError(f"the commander did not start its motion: {line!r}")
            time.sleep(run_s)
            t0 = time.monotonic()
            os.killpg(proc.pid, signal.SIGKILL)
            if not done.wait(timeout):
                raise TimeoutError(f"no execution result within {timeout:g} s of the kill")
            latency = time.monotonic() - t0
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            sub.undeclare()  # type: ignore[no-untyped-call]
    res = got[0]
    executed = res.executed.trajectory.duration_s if res.executed is not None else 0.0
    return OwnerLoss(latency, res.status, res.message, executed, 60.0)


# ------------------------------------------------------------------ router restart


@dataclass
class RouterRestart:
    #: kill -9 of the router → lap up's new router listens, s
    router_back_s: float
    #: router listening again → each service's token visible and its status answered, s
    reconnect_s: dict[str, float]
    #: robot state flows again to a client and into the learning service
    state_resumed: bool


def _router_pid(endpoint: str) -> int:
    with client(endpoint) as session:
        st = status(session, "router")
    if st is None:
        raise RuntimeError(f"the router on {endpoint} does not answer lap/<cell>/status/router")
    return st.pid


def restart_router(
    endpoint: str, services: Sequence[str] = SERVICE_NAMES, timeout: float = 30.0
) -> RouterRestart:
    """kill -9 the router that ``lap up`` supervises; time every service's return."""
    port = int(endpoint.rsplit(":", 1)[1])
    pid = _router_pid(endpoint)
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    deadline = t0 + timeout
    while port_open(port) and time.monotonic() < deadline:  # the old one is gone
        time.sleep(0.01)
    while not port_open(port):
        if time.monotonic() > deadline:
            raise TimeoutError(f"the router did not come back within {timeout:g} s")
        time.sleep(0.01)
    back = time.monotonic()
    seen: dict[str, float] = {}
    with client(endpoint) as session:
        while len(seen) < len(services):
            if time.monotonic() > deadline:
                missing = sorted(set(services) - set(seen))
                raise TimeoutError(f"not back within {timeout:g} s of the router: {missing}")
            for name in set(alive(session, timeout=0.3)) & set(services) - set(seen):
                if status(session, name, timeout=1.0) is not None:
                    seen[name] = time.monotonic() - back
            time.sleep(0.02)
        resumed = _state_resumed(session)
    return RouterRestart(back - t0, seen, resumed)


def _state_resumed(session: zenoh.Session, timeout: float = 5.0) -> bool:
    """Robot state reaches this client, and the learning service's count of it grows."""
    got = threading.Event()
    sub = session.declare_subscriber(keys.ROBOT_STATE, lambda s: got.set())
    try:
        if not got.wait(timeout):
            return False
        before = status(session, "learning")
        time.sleep(0.5)
        after = status(session, "learning")
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
    if before is None or after is None:
        return False
    key = f"{keys.ROBOT_STATE}:received"
    return after.counters.get(key, 0) > before.counters.get(key, 0)
