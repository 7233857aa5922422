"""robot-sim as a real process on a real router: queries, streams, the operator's wrench."""

from __future__ import annotations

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
from lap_common.bus.runtime import RemoteError, request
from lap_common.bus.zenoh_config import client_config
from lap_common.core.examples import EightSpec, eight_demo
from lap_common.tools.supervisor import Router, spawn, stop, wait_for_token

#: robot-sim as a process, paced by wall-clock steps of the test: the slow pass (the
#: default run checks the same behaviour in robot time: tests/contract, tests/robot/test_motion)
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]


#: The owner this test's motions name; the test session holds its liveliness token.
OWNER = "test-robot-client"


@pytest.fixture(scope="module")
def session(router: Router) -> Iterator[zenoh.Session]:
    s = zenoh.open(client_config([router.endpoint], env={}))
    token = s.liveliness().declare_token(keys.alive(OWNER))
    try:
        yield s
    finally:
        token.undeclare()  # type: ignore[no-untyped-call]
        s.close()  # type: ignore[no-untyped-call]


@pytest.fixture(scope="module")
def robot(
    router: Router, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[subprocess.Popen[bytes]]:
    tmp = tmp_path_factory.mktemp("robot")
    env = {
        "LAP_ZENOH_CONNECT": router.endpoint,
        "LAP_SESSION": "test-robot",
        "LAP_RECORDINGS_DIR": str(tmp / "recordings"),
        "LAP_DATA_DIR": str(tmp / "data"),
    }
    # at most 4x the clock: the operator test switches modes at 30 % and 60 % of a run, and
    # unpaced (20x) a loaded machine's client saw 60 % before its impedance switch took
    # (CI: 0.02 % of the run flagged, between switches 52 ms apart)
    proc = spawn([sys.executable, "-m", "services.robot_sim", "--fast", "--max-rate", "4"], env)
    proc.recordings = tmp / "recordings" / "test-robot"  # type: ignore[attr-defined]
    try:
        wait_for_token(router.endpoint, keys.alive("robot-sim"), timeout=60.0, proc=proc)
        yield proc
    finally:
        stop(proc)


class States:
    """Collects the state stream."""

    def __init__(self, session: zenoh.Session) -> None:
        self.items: list[m.RobotState] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.ROBOT_STATE, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append(m.decode(m.RobotState, sample.payload.to_bytes()))

    def latest(self) -> m.RobotState:
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            with self._lock:
                if self.items:
                    return self.items[-1]
            time.sleep(0.01)
        raise AssertionError("no robot state within 5 s")

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture
def states(session: zenoh.Session) -> Iterator[States]:
    s = States(session)
    try:
        yield s
    finally:
        s.close()


def _mode(session: zenoh.Session, mode: m.RobotMode) -> m.ModeReply:
    return request(session, keys.ROBOT_MODE, m.ModeRequest(mode=mode), m.ModeReply)


class Results:
    """Every execution result of the module, subscribed before any motion (a result that
    comes right after its stop cannot slip by)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.items: dict[str, m.ExecutionResult] = {}
        self._sub = session.declare_subscriber(keys.ROBOT_EXECUTION_ALL, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        res = m.decode(m.ExecutionResult, sample.payload.to_bytes())
        self.items.setdefault(str(sample.key_expr), res)

    def wait(self, key: str, timeout: float) -> m.ExecutionResult:
        deadline = time.monotonic() + timeout
        while key not in self.items and time.monotonic() < deadline:
            time.sleep(0.02)
        assert key in self.items, f"no result on {key} within {timeout} s"
        return self.items[key]


@pytest.fixture(scope="module")
def results(session: zenoh.Session) -> Iterator[Results]:
    r = Results(session)
    try:
        yield r
    finally:
        r._sub.undeclare()  # type: ignore[no-untyped-call]


def test_state_stream_and_modes(
    robot: subprocess.Popen[bytes], session: zenoh.Session, states: States
) -> None:
    first = states.latest()
    assert first.mode == m.RobotMode.POSITION
    assert len(first.q) == 7
    reply = _mode(session, m.RobotMode.IMPEDANCE)
    assert reply.previous == m.RobotMode.POSITION
    time.sleep(0.2)
    assert states.latest().mode == m.RobotMode.IMPEDANCE
    assert _mode(session, m.RobotMode.POSITION).previous == m.RobotMode.IMPEDANCE
    seqs = [s.seq for s in states.items[-50:]]
    assert seqs == sorted(seqs)
    assert len(set(seqs)) == len(seqs)


def test_execute_the_eight_and_receive_what_the_robot_did(
    robot: subprocess.Popen[bytes], session: zenoh.Session, results: Results
) -> None:
    demo = eight_demo(EightSpec(duration_s=10.0, rate_hz=200.0))
    req = m.ExecuteRequest(
        execution_id="eight-1", trajectory=m.TrajectoryMsg.from_trajectory(demo), owner=OWNER
    )
    reply = request(session, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=30)
    assert reply.result_key == keys.robot_execution("eight-1")
    result = results.wait(reply.result_key, timeout=60)
    assert result.status == "completed"
    assert result.executed is not None
    done = result.executed.trajectory
    assert done.duration_s == pytest.approx(10.0, abs=0.02)
    assert 1.0 / np.median(np.diff(done.t)) >= 499
    err = np.linalg.norm(
        done.y - np.column_stack([np.interp(done.t, demo.t, demo.y[:, j]) for j in range(3)]),
        axis=1,
    )
    assert np.sqrt(np.mean(err**2)) < 1e-3


@pytest.mark.parametrize(
    ("payload", "field_or_text"),
    [
        (b"\x00\xffgarbage", "payload"),
        (b'{"schema_version": 1}', "execution_id"),
        (b'{"schema_version": 9, "execution_id": "x"}', "schema_version"),
    ],
)
def test_bad_payloads_get_error_replies_and_the_service_stays_up(
    robot: subprocess.Popen[bytes], session: zenoh.Session, payload: bytes, field_or_text: str
) -> None:
    for key in (keys.ROBOT_EXECUTE, keys.ROBOT_MODE, keys.ROBOT_RECORD):
        replies = list(session.get(key, payload=payload, timeout=5.0))
        assert replies, key
        err = replies[0].err
        assert err is not None, key
        error = m.decode(m.ErrorReply, err.payload.to_bytes())
        assert error.key == key
        assert error.message
    assert robot.poll() is None
    assert _mode(session, m.RobotMode.POSITION).mode == m.RobotMode.POSITION


def test_trajectories_outside_the_workspace_are_rejected_with_the_reason(
    robot: subprocess.Popen[bytes], session: zenoh.Session
) -> None:
    demo = eight_demo(EightSpec(duration_s=10.0, rate_hz=100.0))
    y = demo.y.copy()
    y[300] = [1.4, 0.0, 0.2]
    from lap_common.core.trajectory import Trajectory

    bad = m.TrajectoryMsg.from_trajectory(Trajectory(demo.t, y))
    with pytest.raises(RemoteError, match="outside the reachable workspace"):
        request(
            session,
            keys.ROBOT_EXECUTE,
            m.ExecuteRequest(execution_id="far", trajectory=bad, owner=OWNER),
            m.ExecuteReply,
            timeout=30,
        )
    fast = m.ExecuteRequest(
        execution_id="fast",
        trajectory=m.TrajectoryMsg.from_trajectory(demo),
        speed_scale=4.0,
        owner=OWNER,
    )
    with pytest.raises(RemoteError, match="would move at"):
        request(session, keys.ROBOT_EXECUTE, fast, m.ExecuteReply, timeout=30)


def test_a_wrench_from_another_process_moves_the_arm_in_impedance_mode(
    robot: subprocess.Popen[bytes], session: zenoh.Session, states: States
) -> None:
    _mode(session, m.RobotMode.IMPEDANCE)
    before = np.array(states.latest().ee_position)
    pub = session.declare_publisher(keys.OPERATOR_WRENCH)
    try:
        for seq in range(150):  # 10 N along +y at 100 Hz for 1.5 s
            pub.put(
                m.encode(m.OperatorWrench(seq=seq, stamp_s=time.time(), force=(0.0, 10.0, 0.0)))
            )
            time.sleep(0.01)
        moved = np.array(states.latest().ee_position) - before
    finally:
        pub.undeclare()
        _mode(session, m.RobotMode.POSITION)
    assert moved[1] > 0.01  # about 10 N / 300 N/m
    assert abs(moved[0]) < 0.01


def test_stop_decelerates_and_reports_a_stopped_execution(
    robot: subprocess.Popen[bytes], session: zenoh.Session, results: Results
) -> None:
    # long enough that it still runs when the stop comes, however fast the robot runs
    demo = eight_demo(EightSpec(duration_s=200.0, rate_hz=10.0))
    req = m.ExecuteRequest(
        execution_id="to-stop", trajectory=m.TrajectoryMsg.from_trajectory(demo), owner=OWNER
    )
    reply = request(session, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=30)
    time.sleep(0.3)
    stop = request(session, keys.ROBOT_STOP, m.StopRequest(reason="test"), m.StopReply)
    assert stop.stopped
    assert stop.execution_id == "to-stop"
    assert stop.cancelled == ()
    result = results.wait(reply.result_key, timeout=10)
    assert result.status == "stopped"
    assert result.message == "stop (test)"


def test_the_operator_places_the_tool_at_a_path_s_start(
    robot: subprocess.Popen[bytes], session: zenoh.Session, states: States
) -> None:
    demo = eight_demo(EightSpec(duration_s=10.0, rate_hz=100.0))
    start = demo.y[len(demo.t) // 4]  # somewhere else on the plate than where it is
    from lap_common.core.trajectory import Trajectory

    path = m.TrajectoryMsg.from_trajectory(Trajectory(demo.t[:25], np.tile(start, (25, 1))))
    script = m.OperatorScript(script_id="place-1", kind="place", path=path)
    key = keys.robot_execution("place-1")
    got: list[m.ExecutionResult] = []
    sub = session.declare_subscriber(
        key, lambda s: got.append(m.decode(m.ExecutionResult, s.payload.to_bytes()))
    )
    try:
        reply = request(session, keys.OPERATOR_SCRIPT, script, m.OperatorScriptReply)
        assert reply.ends_at_s is not None and reply.ends_at_s > reply.starts_at_s
        deadline = time.monotonic() + 30
        while not got and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        sub.undeclare()
    assert got and got[0].status == "completed"
    time.sleep(0.1)
    assert np.linalg.norm(np.array(states.latest().ee_position) - start) < 1e-3
    assert states.latest().mode == m.RobotMode.POSITION
    # executing in free-drive would do nothing: refused, naming the field
    free = m.ExecuteRequest(
        execution_id="free", trajectory=path, mode=m.RobotMode.FREE_DRIVE, owner=OWNER
    )
    with pytest.raises(RemoteError, match="free-drive") as err:
        request(session, keys.ROBOT_EXECUTE, free, m.ExecuteReply)
    assert err.value.reply.field == "mode"
    # a place far outside the workspace is refused before any motion
    far = m.TrajectoryMsg.from_trajectory(Trajectory(demo.t[:25], np.tile([3.0, 0, 0.1], (25, 1))))
    with pytest.raises(RemoteError, match="cannot place the tool there"):
        request(session, keys.OPERATOR_SCRIPT,
                m.OperatorScript(script_id="place-far", kind="place", path=far),
                m.OperatorScriptReply)  # fmt: skip


def test_recording_a_demonstration_by_query(
    robot: subprocess.Popen[bytes], session: zenoh.Session
) -> None:
    start = request(session, keys.ROBOT_RECORD, m.RecordRequest(action="start"), m.RecordReply)
    assert start.samples == 0
    with pytest.raises(RemoteError, match="already recording"):
        request(session, keys.ROBOT_RECORD, m.RecordRequest(action="start"), m.RecordReply)
    time.sleep(0.3)
    stop = request(session, keys.ROBOT_RECORD, m.RecordRequest(action="stop"), m.RecordReply)
    assert stop.recording is not None
    assert stop.samples >= 20
    with pytest.raises(RemoteError, match="not recording"):
        request(session, keys.ROBOT_RECORD, m.RecordRequest(action="stop"), m.RecordReply)


def test_robot_holds_when_the_wrench_stream_goes_quiet_in_free_drive(
    robot: subprocess.Popen[bytes], session: zenoh.Session, states: States
) -> None:
    """A haptic stream guides the arm in free-drive (here with no force), then stops: the
    arm stays where the stream left it (free-drive holds once nobody pushes)."""
    _mode(session, m.RobotMode.FREE_DRIVE)
    pub = session.declare_publisher(keys.OPERATOR_WRENCH)
    try:
        for seq in range(30):
            wrench = m.OperatorWrench(seq=seq, stamp_s=time.time(), force=(0.0, 0.0, 0.0))
            pub.put(m.encode(wrench))
            time.sleep(0.01)
    finally:
        pub.undeclare()
    time.sleep(0.5)  # the stream has gone quiet (0.25 s) and the arm came to rest
    t0 = states.latest().sim_time_s
    _wait_sim_time(states, t0 + 0.5)
    a = states.latest()
    _wait_sim_time(states, a.sim_time_s + 5.0)
    b = states.latest()
    assert b.mode == m.RobotMode.FREE_DRIVE
    assert np.linalg.norm(np.subtract(b.ee_position, a.ee_position)) < 1e-3  # holds
    info = request(session, keys.status("robot-sim"), m.StatusRequest(), m.StatusInfo)
    assert info.counters[f"{keys.OPERATOR_WRENCH}:handled"] >= 30
    _mode(session, m.RobotMode.POSITION)


def _wait_sim_time(states: States, t: float, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while states.latest().sim_time_s < t:
        assert time.monotonic() < deadline, f"robot time did not reach {t} s"
        time.sleep(0.01)


def test_the_simulated_operator_teaches_in_free_drive_by_script(
    robot: subprocess.Popen[bytes], session: zenoh.Session, states: States
) -> None:
    start = np.array(states.latest().ee_position)
    t = np.linspace(0.0, 2.0, 201)
    s = 0.5 - 0.5 * np.cos(np.pi * t / 2.0)
    path = start + s[:, None] * np.array([0.0, 0.06, 0.0])
    from lap_common.core.trajectory import Trajectory

    script = m.OperatorScript(
        script_id="teach-line",
        kind="teach",
        path=m.TrajectoryMsg.from_trajectory(Trajectory(t, path)),
        start_in_s=0.5,
    )
    _mode(session, m.RobotMode.FREE_DRIVE)
    # recording first: the robot runs faster than real time, and the hand starts 0.5 s of
    # robot time after the script is installed
    request(session, keys.ROBOT_RECORD, m.RecordRequest(action="start"), m.RecordReply)
    reply = request(session, keys.OPERATOR_SCRIPT, script, m.OperatorScriptReply)
    assert reply.ends_at_s is not None
    _wait_sim_time(states, reply.ends_at_s + 0.5)
    rec = request(session, keys.ROBOT_RECORD, m.RecordRequest(action="stop"), m.RecordReply)
    cancel = m.OperatorScript(script_id="teach-line", kind="cancel")
    request(session, keys.OPERATOR_SCRIPT, cancel, m.OperatorScriptReply)
    _mode(session, m.RobotMode.POSITION)
    assert rec.recording is not None
    y = rec.recording.trajectory.y
    # the hand took the arm along the line (a person's lag and a little tremor)
    assert y[-1, 1] - y[0, 1] > 0.05
    assert np.abs(y[:, 0] - start[0]).max() < 0.01
    with pytest.raises(RemoteError, match="needs a path"):
        request(
            session,
            keys.OPERATOR_SCRIPT,
            b'{"schema_version": 1, "script_id": "x", "kind": "teach"}',
            m.OperatorScriptReply,
        )


def test_the_simulated_operator_corrects_an_execution_by_script(
    robot: subprocess.Popen[bytes], session: zenoh.Session, states: States
) -> None:
    # 20 s: robot-sim runs as fast as it can here; the window between the two switches
    # must stay wide enough in wall time for a client on a loaded machine
    demo = eight_demo(EightSpec(duration_s=20.0, rate_hz=200.0))
    from lap_common.core.trajectory import Trajectory

    wanted = Trajectory(demo.t, demo.y + np.array([0.0, 0.02, 0.0]))  # 2 cm to the left
    script = m.OperatorScript(
        script_id="shift", kind="correct", path=m.TrajectoryMsg.from_trajectory(wanted)
    )
    request(session, keys.OPERATOR_SCRIPT, script, m.OperatorScriptReply, timeout=30)
    req = m.ExecuteRequest(
        execution_id="corrected", trajectory=m.TrajectoryMsg.from_trajectory(demo), owner=OWNER
    )
    got: list[m.ExecutionResult] = []
    sub = session.declare_subscriber(
        keys.robot_execution("corrected"),
        lambda smp: got.append(m.decode(m.ExecutionResult, smp.payload.to_bytes())),
    )
    try:
        request(session, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=30)
        seen = False
        for mode, at in ((m.RobotMode.IMPEDANCE, 0.3), (m.RobotMode.POSITION, 0.6)):
            deadline = time.monotonic() + 60
            while (st := states.latest()).execution_id != "corrected" or st.progress < at:
                seen = seen or st.execution_id == "corrected"
                assert not (seen and st.execution_id is None), "it ended before the switch"
                assert time.monotonic() < deadline, (mode, st)
                time.sleep(0.002)
            _mode(session, mode)
        deadline = time.monotonic() + 60
        while not got and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        sub.undeclare()
        request(
            session,
            keys.OPERATOR_SCRIPT,
            m.OperatorScript(script_id="shift", kind="cancel"),
            m.OperatorScriptReply,
        )
    executed = got[0].executed.trajectory  # type: ignore[union-attr]
    assert executed.impedance is not None
    flagged = executed.impedance
    assert 0.1 < flagged.mean() < 0.6  # the corrected part, slowed down
    planned = np.column_stack([np.interp(executed.t, demo.t, demo.y[:, j]) for j in range(3)])
    assert executed.y[~flagged][:, 1].mean() - planned[~flagged][:, 1].mean() < 0.005
    mid = np.flatnonzero(flagged)
    core = executed.y[mid[len(mid) // 3 : 2 * len(mid) // 3]]
    # pushed to the left of the planned path: compare with the nearest planned point
    # (the robot ran slower there, so its own clock says nothing)
    nearest = demo.y[np.argmin(np.linalg.norm(demo.y[None] - core[:, None], axis=2), axis=1)]
    assert np.median(core[:, 1] - nearest[:, 1]) > 0.005


def test_garbage_on_the_wrench_stream_is_counted_and_ignored(
    robot: subprocess.Popen[bytes], session: zenoh.Session
) -> None:
    pub = session.declare_publisher(keys.OPERATOR_WRENCH)
    try:
        for payload in (b"\x00\x01", b"{}", b'{"schema_version": 1, "seq": -1}'):
            pub.put(payload)
        time.sleep(0.3)
    finally:
        pub.undeclare()
    info = request(session, keys.status("robot-sim"), m.StatusRequest(), m.StatusInfo)
    assert info.counters[f"{keys.OPERATOR_WRENCH}:rejected"] >= 3
    assert robot.poll() is None


def test_zz_the_recording_holds_the_robot(
    robot: subprocess.Popen[bytes], session: zenoh.Session
) -> None:
    """Last in the module: stops the service and reads its .rrd back."""
    assert stop(robot, timeout=20) == 0
    from lap_common.bus.recording import read_rrd

    data = read_rrd(sorted(robot.recordings.glob("*.rrd")))  # type: ignore[attr-defined]
    for axis in "xyz":
        ee = data.scalars(f"/robot/ee/{axis}")
        assert ee.values.size > 10
    assert data.scalars("/robot/joints/a4").values.size > 10
    assert data.scalars("/robot/pen_force").values.max() > 0.5
    assert any("/path3d/" in e for e in data.entities)  # the pen trace
    texts = " ".join(data.texts())
    assert "mode position -> impedance" in texts
    assert "execution eight-1 completed" in texts
