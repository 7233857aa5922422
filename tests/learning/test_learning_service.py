"""The learning service over real processes on 127.0.0.1: router, robot-sim --fast,
learning, executor. Teach → adapt → accept → produce by queries and by voice commands,
wrong-state commands, kill -9 during an adaptation, the store over restarts."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from lap_common.bus import figures, keys
from lap_common.bus import messages as m
from lap_common.bus.recording import read_rrd
from lap_common.bus.runtime import RemoteError
from lap_common.core.examples import EightSpec, eight_correction, eight_demo
from lap_common.core.trajectory import Trajectory
from tests.learning.stack import CORRECTION_RATE, Collector, Stack, operator, stack

V = m.VoiceCommand


@pytest.fixture(scope="module")
def st(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with stack(tmp_path_factory.mktemp("learning"), robot_rate=CORRECTION_RATE) as s:
        yield s


@pytest.fixture
def events(st: Stack) -> Iterator[Collector]:
    c = Collector(st.session, keys.LEARNING_EVENT, m.LearningEvent)
    try:
        yield c
    finally:
        c.close()


@pytest.fixture
def states(st: Stack) -> Iterator[Collector]:
    c = Collector(st.session, keys.ROBOT_STATE, m.RobotState)
    try:
        yield c
    finally:
        c.close()


def _eight(duration_s: float = 8.0) -> Trajectory:
    """A small eight (8 x 5 cm) in 8 s: short runs well within the joint speed limits (in
    6 s, A4 reached 69-73°/s of the 67.5 robot-sim allows in some null-space postures)."""
    spec = EightSpec(duration_s=duration_s, rate_hz=500.0, width_m=0.08, height_m=0.05)
    return eight_demo(spec)


def _demo(duration_s: float = 8.0) -> m.TrajectoryMsg:
    return m.TrajectoryMsg.from_trajectory(_eight(duration_s))


def _wanted(traj: Trajectory) -> Trajectory:
    """Where the operator wants the pen: 15 mm to the right (-y) of the path."""
    return Trajectory(traj.t, traj.y + np.array([0.0, -0.015, 0.0]))


def _run(st: Stack, states: Collector, progress: float, skill: str | None = "eight") -> None:
    """Start an adaptation run and wait until the robot is ``progress`` along it."""
    n = len(states.items)
    st.learning(m.RunRequest(skill=skill))
    states.wait(lambda s: s.execution_id is not None and s.execution_id.startswith("adapt-")
                and s.progress >= progress, timeout=60, start=n)  # fmt: skip


def _idle(events: Collector, start: int = 0) -> m.LearningEvent:
    ev: m.LearningEvent = events.wait(
        lambda e: e.kind == "state" and e.message.startswith("run ") and e.state == "idle",
        timeout=60,
        start=start,
    )
    return ev


def _production_done(st: Stack, timeout: float = 60.0) -> m.ProductionReply:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = st.production(command="status")
        if not s.running and s.events:
            return s
        time.sleep(0.1)
    raise AssertionError("production did not finish")


def test_wrong_state_commands_over_zenoh(st: Stack, events: Collector) -> None:
    """The refusals over the real bus (every state and command: test_learning_inprocess)."""
    err = None
    try:
        st.learning(m.ActionRequest(command="position"))
    except RemoteError as exc:
        err = exc.reply
    assert err is not None and err.code == m.ErrorCode.INVALID_REQUEST
    assert err.message.startswith("position: not possible while idle (only when correcting)")
    with pytest.raises(RemoteError, match="no skill yet"):
        st.learning(m.RunRequest())
    st.say(V.PRODUCE)
    ev = events.wait(lambda e: e.kind == "rejected")
    assert ev.command == "produce" and "no skill yet" in ev.message
    assert st.learning(m.ListSkillsRequest()).skills == ()
    bad = st.session.get(keys.LEARNING_COMMAND, payload=b'{"command": "fly"}', timeout=5)
    err2 = next(iter(bad)).err
    assert err2 is not None and b"command" in err2.payload.to_bytes()


@pytest.mark.slow  # paced by the test (in-process: test_learning_inprocess)
def test_teach_adapt_accept_produce_by_queries(
    st: Stack, events: Collector, states: Collector
) -> None:
    learned = st.learning(m.LearnRequest(skill="eight", demonstration=_demo()))
    l1 = learned.trajectory
    assert l1 is not None
    operator(st, "correct", _wanted(l1.trajectory))
    assert learned.skills[0].version == 1
    assert learned.skills[0].versions[0].metrics.fit_rmse_mm is not None
    assert learned.skills[0].versions[0].metrics.fit_rmse_mm < 0.5
    n = len(states.items)
    st.learning(m.RunRequest(skill="eight"))
    with pytest.raises(RemoteError, match="run: not possible while running"):
        st.learning(m.RunRequest(skill="eight"))
    states.wait(lambda s: s.execution_id is not None and s.progress >= 0.3, start=n)
    st.learning(m.ActionRequest(command="impedance"))
    k = len(states.items)
    states.wait(lambda s: s.progress >= 0.6, start=k)
    n = len(events.items)
    t0 = time.monotonic()
    reply = st.learning(m.ActionRequest(command="position"))
    adapted = events.wait(lambda e: e.kind == "adapted", start=n)
    latency_ms = (time.monotonic() - t0) * 1000.0
    print(f"position -> L2 published: {latency_ms:.1f} ms ({reply.message})")
    print(f"position -> new version: {latency_ms:.0f} ms")  # a figure, not a test: the
    # 100 ms goal is measured by the slow latency test on an otherwise quiet stack
    v2 = adapted.version
    assert v2 is not None and v2.version == 2 and v2.parent == 1
    assert v2.splice == m.Splice.SMOOTH and v2.segment is not None
    mt = v2.metrics
    assert mt.mse_before_segment_mm2[1] > 10.0  # the operator pushed along -y
    assert mt.mse_after_segment_mm2[1] < 0.5 * mt.mse_before_segment_mm2[1]
    operator(st, "cancel")
    assert mt.outside_rms_mm is not None and mt.outside_rms_mm < 0.05
    with pytest.raises(RemoteError, match=r"impedance: not possible while (finishing|idle)"):
        st.learning(m.ActionRequest(command="impedance"))
    _idle(events, n)
    assert st.learning(m.ActionRequest(command="undo")).skills[0].version == 1
    assert st.learning(m.ActionRequest(command="redo")).skills[0].version == 2
    acc = st.learning(m.ActionRequest(command="accept"))
    assert acc.skills[0].versions[-1].accepted
    got = st.learning(m.GetSkillRequest(skill="eight"))
    assert got.trajectory is not None and got.message == "L2"
    prod = st.production(skill="eight")
    assert prod.version == 2 and prod.state == "planning"  # the plan follows as an event
    done = _production_done(st)
    assert done.speedup is not None and done.speedup >= 1.5 and done.within_limits
    ev = [e for e in done.events if e.kind == "cycle"][-1]
    assert ev.status == "completed" and ev.tracking_rms_mm is not None
    assert ev.tracking_rms_mm <= 1.0


@pytest.mark.slow  # a live stack for half a minute (the logic: test_learning_inprocess)
def test_kill_9_during_an_adaptation_loses_nothing(
    st: Stack, events: Collector, states: Collector
) -> None:
    before = st.learning(m.ListSkillsRequest())
    traj = st.learning(m.GetSkillRequest(skill="eight")).trajectory
    _run(st, states, 0.05)  # early: the robot runs faster than real time
    st.learning(m.ActionRequest(command="impedance"))
    st.kill("learning")  # kill -9 while correcting
    st.production(command="halt")
    st.start("learning", "services.learning")
    after = st.learning(m.ListSkillsRequest())
    assert after.skills == before.skills
    again = st.learning(m.GetSkillRequest(skill="eight")).trajectory
    assert again == traj
    # acknowledged = on disk: kill -9 right after the position reply
    _run(st, states, 0.05)
    st.learning(m.ActionRequest(command="impedance"))
    states.wait(lambda s: s.progress >= 0.3, start=len(states.items))
    reply = st.learning(m.ActionRequest(command="position"))
    new = reply.skills[0].version
    st.kill("learning")
    st.production(command="halt")
    st.start("learning", "services.learning")
    skill = st.learning(m.ListSkillsRequest()).skills[0]
    assert skill.version == new and len(skill.versions) == len(before.skills[0].versions) + 1
    assert st.learning(m.GetSkillRequest(skill="eight", version=new)).trajectory is not None


@pytest.mark.slow  # a live stack for half a minute (the logic: test_learning_inprocess)
def test_settings_export_import_delete_and_lap_skills(st: Stack, tmp_path: Path) -> None:
    conf = st.learning(m.ConfigureRequest(skill="eight", splice=m.Splice.HARD))
    assert conf.skills[0].splice == m.Splice.HARD
    exp = st.learning(m.ExportSkillRequest(skill="eight"))
    assert exp.archive
    imp = st.learning(m.ImportSkillRequest(archive=exp.archive, skill="eight-copy"))
    assert imp.skills[0].versions == conf.skills[0].versions
    with pytest.raises(RemoteError, match="exists"):
        st.learning(m.ImportSkillRequest(archive=exp.archive, skill="eight-copy"))
    lap = [sys.executable, "-m", "lap_common.tools.cli", "skills", "--connect", st.router.endpoint]
    out = subprocess.run([*lap, "--json"], capture_output=True, text=True, timeout=60, check=True)
    data = json.loads(out.stdout)
    names = [s["name"] for s in data["skills"]]
    assert names == ["eight", "eight-copy"]
    first = data["skills"][0]
    assert first["current"] == conf.skills[0].version
    assert {"version", "created", "splice", "metrics"} <= set(first["versions"][0])
    zipped = tmp_path / "e.zip"
    subprocess.run([*lap, "export", "eight", "--out", str(zipped)], check=True, timeout=60)
    subprocess.run([*lap, "delete", "eight-copy"], check=True, timeout=60, capture_output=True)
    subprocess.run([*lap, "import", str(zipped), "--name", "e2"], check=True, timeout=60,
                   capture_output=True)  # fmt: skip
    table = subprocess.run(lap, capture_output=True, text=True, timeout=60, check=True).stdout
    assert "e2" in table and "eight-copy" not in table
    bad = subprocess.run([*lap, "delete", "nope"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "no skill named 'nope'" in bad.stderr
    # V1 as the attack ran it: "name": "evil\n" in the exported archive's skill.json
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(zipped) as src, zipfile.ZipFile(evil, "w") as z:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == "skill.json":
                data = json.dumps({**json.loads(data), "name": "evil\n"}).encode()
            z.writestr(info.filename, data)
    bad = subprocess.run([*lap, "import", str(evil)], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "'evil\\n' is not a valid skill name" in bad.stderr
    assert sorted(p.name for p in (st.tmp / "data" / "skills").iterdir()) == ["e2", "eight"]
    out = subprocess.run([*lap, "--json"], capture_output=True, text=True, timeout=60, check=True)
    assert json.loads(out.stdout)["damaged"] == []
    assert st.procs["learning"].poll() is None
    # offline learn + adapt (D1, D2 in the requests), then a clean stop: the Rerun file
    spec = EightSpec(duration_s=6.0, rate_hz=250.0, width_m=0.08, height_m=0.05)
    d2, _ = eight_correction(spec)
    st.learning(m.LearnRequest(skill="offline", demonstration=m.TrajectoryMsg.from_trajectory(
        eight_demo(spec)), splice=m.Splice.HARD))  # fmt: skip
    adapted = st.learning(
        m.AdaptRequest(skill="offline", correction=m.TrajectoryMsg.from_trajectory(d2))
    )
    assert adapted.skills[0].versions[-1].splice == m.Splice.HARD  # the skill's setting
    assert [x.label for x in adapted.mse] == ["L1 vs D2", "L2 vs D2"]
    st.kill("learning", signal.SIGINT)
    # every file of the session: a service restarted earlier (kill -9) wrote learning.N.rrd
    rrd = read_rrd(sorted((st.tmp / "recordings" / "test-learning").glob("learning*.rrd")))
    for parts in (("fig5", "x", "L2"), ("fig6", "D2"), ("forcing", "y", "L2"),
                  ("fig5", "y", "segment start"), ("numbers",)):  # fmt: skip
        assert figures.path("offline", 2, *parts) in rrd.entities, parts
    st.start("learning", "services.learning")
    names = [s.skill for s in st.learning(m.ListSkillsRequest()).skills]
    assert names == ["e2", "eight", "offline"]


@pytest.mark.slow  # a live stack for half a minute (the logic: test_learning_inprocess)
def test_teach_adapt_accept_produce_by_voice(
    st: Stack, events: Collector, states: Collector
) -> None:
    here = np.array(states.wait(lambda s: True, start=len(states.items)).ee_position)
    # 10 s, not 8: taught by a hand in free-drive, the arm's null space ends wherever the
    # hand left it, and in some postures the 8 s eight asks A4 for 68°/s (over 90 % of its
    # limit: refused)
    taught = _eight(10.0)
    taught = Trajectory(taught.t, taught.y - taught.y[0] + here)  # from where the pen is
    st.say(V.RECORD)
    events.wait(lambda e: e.kind == "state" and e.state == "recording")
    hand = operator(st, "teach", taught, start_in_s=0.3)  # the operator guides the arm
    assert hand.ends_at_s is not None
    states.wait(lambda s: s.sim_time_s >= hand.ends_at_s + 0.2, start=len(states.items))
    st.say(V.STOP_RECORD)
    learned = events.wait(lambda e: e.kind == "learned")
    operator(st, "cancel")
    assert learned.skill is not None
    name = learned.skill.skill  # the active skill: the one changed last
    v1 = learned.version
    assert v1 is not None and v1.parent is None
    l1 = st.learning(m.GetSkillRequest(skill=name)).trajectory
    assert l1 is not None
    assert np.ptp(l1.trajectory.y[:, 1]) > 0.05  # the eight's 8 cm width, roughly
    # free-drive leaves the arm's null space wherever the hand left it; position mode
    # draws it back to the posture: give it 3 s of robot time before running
    t_now = states.wait(lambda s: True, start=len(states.items)).sim_time_s
    states.wait(lambda s: s.sim_time_s >= t_now + 3.0, start=len(states.items))
    operator(st, "correct", _wanted(l1.trajectory))
    _run(st, states, 0.3, skill=None)
    n = len(events.items)
    st.say(V.IMPEDANCE)
    events.wait(lambda e: e.kind == "state" and e.state == "correcting", start=n)
    # a good part of the run in impedance mode, however late the switch came (commands
    # take wall time, and the robot runs faster than the clock)
    # (and never near the path's end, where the DMP's goal holds L(n+1) to L(n)'s)
    p0 = states.wait(lambda s: True, start=len(states.items)).progress
    until = min(0.75, max(0.6, p0 + 0.25))
    states.wait(lambda s: s.progress >= until, start=len(states.items))
    st.say(V.POSITION)
    adapted = events.wait(lambda e: e.kind == "adapted", start=n)
    operator(st, "cancel")
    assert adapted.version is not None and adapted.version.parent == v1.version
    mt = adapted.version.metrics
    after, before = mt.mse_after_segment_mm2[1], mt.mse_before_segment_mm2[1]
    # (once an intermittent failure, ~1 run in 3: D2 was aligned by DTW, which slid along
    # the path right after the impedance segment; D2 now carries the robot's clock, ref_t)
    assert after < 0.8 * before, (after, before, adapted.message)
    st.say(V.ACCEPT)  # while the robot finishes the run
    accepted = events.wait(lambda e: e.kind == "accepted", start=n)
    assert accepted.version is not None and accepted.version.accepted
    _idle(events, n)
    st.say(V.PRODUCE)
    events.wait(lambda e: e.kind == "state" and e.command == "produce", start=n)
    done = _production_done(st)
    assert done.version == adapted.version.version
    assert done.state == "completed", done.message
