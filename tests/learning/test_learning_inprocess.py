"""The learning service's logic in-process: the real ``Learning`` on the fake bus with a
small fake robot (tests/learning/fake_robot.py). The state table end to end (teach, run,
correct, adapt, accept / undo / redo, produce, halt), every refusal in every state
(changing nothing), the robot's ``busy``, the typed error codes, and the data defects of
issue 17 (V1, D1, D2, D4) over the bus."""

from __future__ import annotations

import base64
import errno
import io
import json
import os
import threading
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.fake import FakeBus, FakeService
from lap_common.bus.runtime import RemoteError
from lap_common.core.examples import EightSpec, eight_correction, eight_demo
from lap_common.core.trajectory import Trajectory
from services.learning import logic, states
from services.learning.service import Learning
from services.learning.store import SkillStore
from tests.learning.fake_robot import FakeRobot

REPO = Path(__file__).resolve().parents[2]
V = m.VoiceCommand
SPEC = EightSpec(duration_s=4.0, rate_hz=100.0, width_m=0.08, height_m=0.05)


def _demo() -> Trajectory:
    return eight_demo(SPEC)


@dataclass
class Rig:
    bus: FakeBus
    robot: FakeRobot
    learning: Learning
    client: FakeService
    store: SkillStore
    events: list[m.LearningEvent]
    root: Path

    def ask(self, req: Any, timeout: float = 60.0) -> m.LearningReply:
        return self.client.request(keys.LEARNING_COMMAND, m.LearningCommand(req),
                                   m.LearningReply, timeout=timeout)  # fmt: skip

    def refused(self, req: Any) -> m.ErrorReply:
        with pytest.raises(RemoteError) as info:
            self.ask(req)
        return info.value.reply

    def say(self, command: m.VoiceCommand) -> None:
        self.client.put(keys.SPEECH_COMMAND, m.SpeechCommand(
            command=command, phrase=command.value, confidence=1.0, language="en",
            t_start_s=0.0, t_end_s=0.5, source="test", stamp_s=1.7e9))  # fmt: skip
        self.bus.settle(timeout=120)

    def kinds(self) -> list[str]:
        self.bus.settle(timeout=120)  # the events published so far have arrived
        return [e.kind for e in self.events]

    def wait_kind(self, kind: str, timeout: float = 60.0) -> bool:
        """Whether an event of ``kind`` arrives within ``timeout`` (it may be published
        from a thread of the service's own, after the reply)."""
        deadline = time.monotonic() + timeout
        while kind not in self.kinds():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def disk(self) -> dict[str, Any]:
        """What a restart would load: the skills' indexes on disk."""
        return {s.skill: s for s in SkillStore(self.root).infos()}


def _rig(root: Path, robot_silence_s: float | None = None, watch: bool = True) -> Iterator[Rig]:
    """``robot_silence_s``: None by default, as the fake robot sends states only when a test
    advances it; ``watch``: the robot watch's own thread (False: the test calls
    ``check_robot``)."""
    bus = FakeBus()
    try:
        robot = FakeRobot(bus)
        store = SkillStore(root)
        learning = Learning(bus.service("learning"), store, rerun=False,
                            robot_silence_s=robot_silence_s, watch=watch)  # fmt: skip
        client = bus.service("client")
        events: list[m.LearningEvent] = []
        lock = threading.Lock()

        def on_event(ev: m.LearningEvent, _key: str) -> None:
            with lock:
                events.append(ev)

        client.subscribe(keys.LEARNING_EVENT, m.LearningEvent, on_event)
        yield Rig(bus, robot, learning, client, store, events, root)
    finally:
        bus.close()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    yield from _rig(tmp_path / "skills")


# ---------------------------------------------------------------- the state table


def _request(command: str) -> Any:
    """A request of each table command (valid in its own right)."""
    demo = m.TrajectoryMsg.from_trajectory(_demo())
    d2, _ = eight_correction(SPEC)
    return {
        "record": m.RecordCommand(skill="eight"),
        "learn": m.LearnRequest(skill="eight", demonstration=demo),
        "run": m.RunRequest(skill="eight"),
        "adapt": m.AdaptRequest(skill="eight", correction=m.TrajectoryMsg.from_trajectory(d2)),
        **{c: m.ActionRequest(command=c, skill="eight")  # type: ignore[arg-type]
           for c in ("stop-record", "impedance", "position", "accept", "undo", "redo",
                     "reset")},
    }[command]  # fmt: skip


def _refusals_change_nothing(rig: Rig, state: str) -> int:
    """Every query command the table refuses in ``state`` is refused, naming the state and
    what is possible, and changes nothing (state, store, robot). Returns how many."""
    assert rig.learning.state == state
    rig.bus.settle(timeout=120)  # the events of the steps before have arrived
    before = (rig.store.infos(), rig.disk(), len(rig.robot.calls), len(rig.events))
    n = 0
    for command, row in states.ROWS.items():
        if state in row.states or command not in _COMMANDS:
            continue
        err = rig.refused(_request(command))
        assert err.code == m.ErrorCode.INVALID_REQUEST and err.field == "command"
        assert err.message.startswith(f"{command}: not possible while {state} (only when "), err
        assert "possible now: " + ", ".join(states.possible(state)) in err.message  # type: ignore[arg-type]
        n += 1
    rig.bus.settle(timeout=120)
    assert rig.learning.state == state
    assert (rig.store.infos(), rig.disk(), len(rig.robot.calls), len(rig.events)) == before
    return n


_COMMANDS = ("record", "learn", "run", "adapt", "stop-record", "impedance", "position",
             "accept", "undo", "redo", "reset")  # fmt: skip


def test_the_state_table_end_to_end(rig: Rig) -> None:
    r = rig.robot
    refused = 0
    # idle, no skill yet
    assert rig.refused(m.RunRequest()).message.startswith("no skill yet")
    assert rig.refused(m.ActionRequest(command="accept")).field == "skill"
    assert rig.refused(m.GetSkillRequest(skill="nope")).code == m.ErrorCode.NOT_FOUND
    # learn (no robot): L1
    learned = rig.ask(_request("learn"))
    assert learned.skills[0].version == 1 and learned.state == "idle"
    refused += _refusals_change_nothing(rig, "idle")
    # record → recording: the robot in free-drive, recording
    r.taught = Trajectory(_demo().t, _demo().y + np.array([0.0, 0.0, 0.01]))
    assert rig.ask(m.RecordCommand(skill="eight")).state == "recording"
    assert r.mode == m.RobotMode.FREE_DRIVE and r.recording
    refused += _refusals_change_nothing(rig, "recording")
    # stop-record → idle: re-taught, L2 is a new learned version (parent None)
    again = rig.ask(m.ActionRequest(command="stop-record"))
    assert again.state == "idle" and r.mode == m.RobotMode.POSITION and not r.recording
    v2 = again.skills[0].versions[-1]
    assert v2.version == 2 and v2.parent is None and again.skills[0].version == 2
    # run → running (owner learning, position mode)
    running = rig.ask(m.RunRequest())  # the active skill
    assert running.state == "running"
    ex = r.commands(keys.ROBOT_EXECUTE)[-1]
    assert isinstance(ex, m.ExecuteRequest) and ex.owner == "learning"
    r.advance(0.3)
    refused += _refusals_change_nothing(rig, "running")
    # impedance → correcting (slowed)
    assert rig.ask(m.ActionRequest(command="impedance")).state == "correcting"
    mode = r.commands(keys.ROBOT_MODE)[-1]
    assert isinstance(mode, m.ModeRequest) and mode.speed_scale == 0.5
    r.advance(0.6)  # the operator pushes 15 mm toward -y meanwhile
    refused += _refusals_change_nothing(rig, "correcting")
    # position → finishing: L3 adapted from L2 and the run's D2
    adapted = rig.ask(m.ActionRequest(command="position"))
    assert adapted.state == "finishing" and r.mode == m.RobotMode.POSITION
    v3 = adapted.skills[0].versions[-1]
    assert v3.version == 3 and v3.parent == 2 and v3.segment is not None
    assert v3.metrics.mse_before_segment_mm2[1] > 10.0  # the push, 15 mm
    assert v3.metrics.mse_after_segment_mm2[1] < 0.5 * v3.metrics.mse_before_segment_mm2[1]
    assert rig.wait_kind("adapted")
    refused += _refusals_change_nothing(rig, "finishing")
    # accept / undo / redo while finishing
    assert rig.ask(m.ActionRequest(command="undo")).skills[0].version == 2
    assert rig.ask(m.ActionRequest(command="redo")).skills[0].version == 3
    assert rig.ask(m.ActionRequest(command="accept")).skills[0].versions[-1].accepted
    # the execution result → idle; the executed run is stored as a demonstration
    r.advance(1.0)
    r.finish()
    rig.bus.settle(timeout=120)
    assert rig.learning.state == "idle"
    done = [e for e in rig.events if e.kind == "state" and e.message.startswith("run ")]
    assert "completed; executed run stored as d0004" in done[-1].message
    assert rig.disk()["eight"].version == 3
    # undo at L... the learned L2 has no parent: nothing to undo after one undo
    assert rig.ask(m.ActionRequest(command="undo")).skills[0].version == 2
    err = rig.refused(m.ActionRequest(command="undo"))
    assert "nothing to undo" in err.message and err.field == "command"
    assert refused == 3 + 10 + 10 + 10 + 7  # every refusal of the table was tried


def test_voice_commands_follow_the_same_table(rig: Rig) -> None:
    rig.say(V.PRODUCE)
    ev = rig.events[-1]
    assert ev.kind == "rejected" and ev.command == "produce" and "no skill yet" in ev.message
    rig.ask(_request("learn"))
    rig.say(V.POSITION)
    ev = rig.events[-1]
    assert ev.kind == "rejected" and ev.message.startswith("position: not possible while idle")
    rig.say(V.RUN)  # the adaptation run by voice: the active skill's current version
    assert rig.learning.state == "running"
    ex = rig.robot.commands(keys.ROBOT_EXECUTE)[-1]
    assert isinstance(ex, m.ExecuteRequest) and ex.owner == "learning"
    assert ex.execution_id.startswith("adapt-eight-v1-")
    rig.say(V.RUN)  # a second run while one runs: refused, and said why
    assert rig.events[-1].kind == "rejected"
    assert rig.events[-1].message.startswith("run: not possible while running")
    rig.say(V.PRODUCE)  # production while an adaptation runs: refused by the table
    assert rig.events[-1].message.startswith("produce: not possible while running")
    rig.say(V.IMPEDANCE)
    assert rig.learning.state == "correcting"
    rig.say(V.HALT)  # robot stop, the run dropped, nothing stored
    assert rig.learning.state == "idle"
    assert rig.robot.motion is None and rig.robot.mode == m.RobotMode.POSITION
    assert [s.version for s in rig.disk()["eight"].versions] == [1]
    rig.say(V.PRODUCE)  # allowed now; nobody serves the executor's key
    assert rig.events[-1].kind == "rejected"
    assert rig.events[-1].message == "produce: the executor does not answer"


def test_status_new_skill_and_reset_by_voice(rig: Rig) -> None:
    """Never touching a keyboard: which skill and where (status, in every state), a new
    skill (the next free name), starting over (reset to L1; redo returns), each refused
    in the wrong state with the reason."""
    rig.say(V.STATUS)  # nothing taught yet
    ev = rig.events[-1]
    assert (ev.kind, ev.command, ev.active, ev.state) == ("status", "status", None, "idle")
    assert ev.message.startswith("no skill yet; idle; say now: record, new-skill, run")
    rig.say(V.NEW_SKILL)  # → recording the first free name
    ev = rig.events[-1]
    assert (ev.kind, ev.command, ev.active, ev.state) == ("state", "new-skill", "skill",
                                                          "recording")  # fmt: skip
    assert rig.robot.mode == m.RobotMode.FREE_DRIVE and rig.robot.recording
    rig.say(V.STATUS)  # while recording: the skill being taught, not learned yet
    ev = rig.events[-1]
    assert ev.kind == "status" and ev.active == "skill" and ev.skill is None
    assert ev.message == "skill (not learned yet); recording; say now: stop-record, status, halt"
    rig.say(V.NEW_SKILL)  # refused while recording, and said why
    ev = rig.events[-1]
    assert ev.kind == "rejected" and ev.command == "new-skill" and ev.active == "skill"
    assert ev.message.startswith("new-skill: not possible while recording (only when idle)")
    rig.robot.taught = _demo()
    rig.say(V.STOP_RECORD)
    assert rig.disk()["skill"].version == 1
    # L2, L3 adapted offline; reset → L1; redo → L3 again
    d2, _ = eight_correction(SPEC)
    for _ in range(2):
        rig.ask(m.AdaptRequest(skill="skill", correction=m.TrajectoryMsg.from_trajectory(d2)))
    assert rig.disk()["skill"].version == 3
    rig.say(V.STATUS)
    ev = rig.events[-1]
    assert ev.active == "skill" and ev.skill is not None and ev.skill.version == 3
    assert ev.message.startswith("skill: L3, 3 version(s); idle; say now: record, ")
    rig.say(V.RESET)
    ev = rig.events[-1]
    assert (ev.kind, ev.command) == ("reset", "reset") and ev.version is not None
    assert ev.version.version == 1 and rig.disk()["skill"].version == 1
    assert [v.version for v in rig.disk()["skill"].versions] == [1, 2, 3]  # history kept
    rig.say(V.RESET)  # at L1: nothing to reset
    assert rig.events[-1].kind == "rejected" and "nothing to reset" in rig.events[-1].message
    assert rig.ask(m.ActionRequest(command="redo")).skills[0].version == 3
    # a second new skill: the next free name; the first stays as it was
    rig.say(V.NEW_SKILL)
    assert rig.events[-1].active == "skill-2"
    rig.say(V.STOP_RECORD)
    assert set(rig.disk()) == {"skill", "skill-2"} and rig.disk()["skill"].version == 3
    rig.say(V.RUN)  # the new skill is the active one
    assert rig.robot.commands(keys.ROBOT_EXECUTE)[-1].execution_id.startswith(  # type: ignore[union-attr]
        "adapt-skill-2-v1-"
    )
    rig.say(V.RESET)  # refused while running
    assert rig.events[-1].message.startswith("reset: not possible while running")
    rig.say(V.STATUS)  # possible in every state
    assert rig.events[-1].kind == "status" and rig.events[-1].state == "running"
    assert rig.events[-1].message.endswith("say now: impedance, status, halt")
    # status by query too: the same answer
    reply = rig.ask(m.ActionRequest(command="status"))
    assert reply.state == "running"
    assert reply.message == "skill-2: L1, 1 version(s); running; say now: impedance, status, halt"


def test_the_robot_refuses_busy_while_another_owner_moves(rig: Rig) -> None:
    rig.ask(_request("learn"))
    other = rig.bus.service("executor")
    other.request(keys.ROBOT_EXECUTE, m.ExecuteRequest(
        execution_id="prod-1", owner="executor",
        trajectory=m.TrajectoryMsg.from_trajectory(_demo())), m.ExecuteReply)  # fmt: skip
    err = rig.refused(m.RunRequest())
    assert err.code == m.ErrorCode.BUSY
    assert err.message == "robot: busy: execution 'prod-1' of owner 'executor' is running"
    assert rig.learning.state == "idle" and rig.learning.flow.run is None
    # the other owner's states and result are not the learning service's
    rig.robot.advance(0.5)
    rig.robot.finish()
    rig.bus.settle(timeout=120)
    assert rig.learning.state == "idle" and len(rig.disk()["eight"].versions) == 1
    assert rig.ask(m.RunRequest()).state == "running"  # free again


def _enter(rig: Rig, requests: list[Any]) -> m.LearningState:
    """Ask ``requests`` in turn (the robot moving 0.2 s after each that starts a motion):
    the learning service's state then."""
    for req in requests:
        rig.ask(req)
        if rig.robot.motion is not None:
            rig.robot.advance(0.2)
    return rig.learning.state


def test_abort_from_every_state_stores_nothing(rig: Rig) -> None:
    rig.ask(_request("learn"))
    for setup in ([], [m.RecordCommand()], [m.RunRequest()],
                  [m.RunRequest(), m.ActionRequest(command="impedance")]):  # fmt: skip
        state = _enter(rig, setup)
        reply = rig.ask(m.ActionRequest(command="abort"))
        assert reply.state == "idle" and reply.message == f"halted while {state}"
        assert not rig.robot.recording and rig.robot.motion is None
        assert rig.robot.mode == m.RobotMode.POSITION
    rig.bus.settle(timeout=120)
    assert [v.version for v in rig.disk()["eight"].versions] == [1]


def test_the_docs_show_the_state_table() -> None:
    table = states.markdown()
    for doc in ("docs/learning.md", "README.md"):
        assert table in (REPO / doc).read_text(), f"{doc}: paste states.markdown()"


# ---------------------------------------------------------------- issue 17: V1, D1, D2, D4


def _evil_archive(archive: str, name: str = "evil\n") -> str:
    """The attack of V1: the exported archive with ``"name": "evil\\n"`` in skill.json."""
    import base64

    src = zipfile.ZipFile(io.BytesIO(base64.b64decode(archive)))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == "skill.json":
                index = json.loads(data)
                index["name"] = name
                data = json.dumps(index).encode()
            z.writestr(info.filename, data)
    return base64.b64encode(out.getvalue()).decode()


def test_v1_an_import_named_evil_newline_writes_nothing_and_the_store_starts(
    rig: Rig, tmp_path: Path
) -> None:
    rig.ask(_request("learn"))
    archive = rig.ask(m.ExportSkillRequest(skill="eight")).archive
    assert archive is not None
    err = rig.refused(m.ImportSkillRequest(archive=_evil_archive(archive)))
    assert err.code == m.ErrorCode.INVALID_REQUEST
    assert err.message.startswith("'evil\\n' is not a valid skill name")
    assert sorted(p.name for p in rig.root.iterdir()) == ["eight"]  # nothing written
    assert [s.skill for s in rig.ask(m.ListSkillsRequest()).skills] == ["eight"]
    # the name is refused by the schema on every learning request
    with pytest.raises(RemoteError, match="invalid_payload"):
        rig.client.request_raw(keys.LEARNING_COMMAND, b'{"command": "delete", "skill": '
                               b'"evil\\n"}', m.LearningReply)  # fmt: skip
    # a folder such as the old bug left: the store starts, reports it, skips it
    (rig.root / "evil\n").mkdir()
    (rig.root / "evil\n" / "skill.json").write_text("{}")
    gen = _rig(rig.root)  # a restart
    again = next(gen)
    try:
        listed = again.ask(m.ListSkillsRequest())
        assert [s.skill for s in listed.skills] == ["eight"]
        assert [d.folder for d in listed.damaged] == ["'evil\\n'"]
        assert "not a valid skill name" in listed.damaged[0].problem
        status = again.client.request(keys.status("learning"), m.StatusRequest(), m.StatusInfo)
        assert status.counters["store:quarantined"] == 1
    finally:
        gen.close()


def test_d1_a_truncated_index_is_quarantined_never_overwritten(rig: Rig) -> None:
    rig.ask(_request("learn"))
    index = rig.root / "eight" / "skill.json"
    index.write_bytes(index.read_bytes()[:40])  # truncated
    v1 = (rig.root / "eight" / "v0001.npz").read_bytes()
    gen = _rig(rig.root)  # a restart
    again = next(gen)
    try:
        listed = again.ask(m.ListSkillsRequest())
        assert listed.skills == ()
        assert [d.folder for d in listed.damaged] == ["eight"]
        assert listed.damaged[0].problem.startswith("skill.json: not JSON")
        err = again.refused(_request("learn"))  # re-teaching the same name
        assert "skill 'eight' is damaged and quarantined" in err.message
        assert again.refused(m.GetSkillRequest(skill="eight")).message.startswith(
            "skill 'eight' is damaged and quarantined: skill.json: not JSON"
        )
        assert (rig.root / "eight" / "v0001.npz").read_bytes() == v1
        assert index.stat().st_size == 40
        again.ask(m.DeleteSkillRequest(skill="eight"))  # the operator's choice
        assert again.ask(_request("learn")).skills[0].version == 1
    finally:
        gen.close()


def _enospc(*_a: Any, **_k: Any) -> None:
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_d2_failed_writes_change_nothing_in_memory(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig.ask(_request("learn"))
    rig.ask(_request("adapt"))  # L2
    rig.ask(m.ActionRequest(command="undo"))  # current L1, redo [2]

    def full(commands: tuple[str, ...]) -> None:
        before = rig.ask(m.ListSkillsRequest()).skills
        with monkeypatch.context() as p:
            p.setattr(os, "replace", _enospc)  # 0 bytes free: every atomic write fails
            for command in commands:
                err = rig.refused(m.ActionRequest(command=command))  # type: ignore[arg-type]
                assert err.code == m.ErrorCode.INTERNAL
                assert err.message.startswith("disk full: cannot write the index of 'eight'")
            for req in (
                _request("adapt"),
                m.ConfigureRequest(skill="eight", splice="hard"),
                m.LearnRequest(skill="new", demonstration=_request("learn").demonstration),
            ):
                assert rig.refused(req).message.startswith("disk full: cannot write "), req
            assert rig.ask(m.ListSkillsRequest()).skills == before  # memory: as on disk
        assert tuple(rig.disk().values()) == before
        assert sorted(p.name for p in rig.root.iterdir()) == ["eight"]  # no staging left

    full(("redo", "accept", "redo"))
    assert rig.ask(m.ActionRequest(command="redo")).skills[0].version == 2  # the disk's redo
    full(("undo", "undo"))
    assert rig.ask(m.ActionRequest(command="undo")).skills[0].version == 1


def test_d4_missing_and_corrupt_files_are_named(rig: Rig) -> None:
    rig.ask(_request("learn"))
    d2, _ = eight_correction(SPEC)
    rig.ask(m.AdaptRequest(skill="eight", correction=m.TrajectoryMsg.from_trajectory(d2)))
    gen = _rig(rig.root)  # a restart: nothing cached
    again = next(gen)
    try:
        (rig.root / "eight" / "v0002.npz").unlink()
        err = again.refused(m.GetSkillRequest(skill="eight", version=2))
        assert err.code == m.ErrorCode.NOT_FOUND
        assert err.message == "skill 'eight': version 2's file is missing (v0002.npz)"
        buf = io.BytesIO()
        np.savez(buf, x=np.array([object()], dtype=object))  # pickled object data
        (rig.root / "eight" / "v0001.npz").write_bytes(buf.getvalue())
        err = again.refused(m.GetSkillRequest(skill="eight", version=1))
        assert err.message.startswith("not a LAP skill file: eight/v0001.npz")
        (rig.root / "eight" / "v0001.npz").write_bytes(b"garbage")
        assert again.refused(m.RunRequest()).message.startswith(
            "skill 'eight': version 2's file is missing"
        )
        again.ask(m.ActionRequest(command="undo"))
        assert again.refused(m.RunRequest()).message.startswith("not a LAP skill file: ")
    finally:
        gen.close()


def test_d3_a_big_export_imports_in_parts_over_the_bus(rig: Rig) -> None:
    """The attack: 96 versions exported to 67.7 MB, import refused by the 64 MiB key limit.
    An export over that limit (76 MiB zipped) goes back in parts, each request below the
    limit, through the fake bus's real size check."""
    from lap_common.tools.cli.skills import import_requests
    from tests.learning.test_learning_store import _big_skill

    rig.ask(_request("learn"))
    l1 = rig.store.get("eight", 1)
    learned = logic.Learned(l1.dmp, l1.trajectory, l1.info)
    adapted = logic.adapt_version(l1.dmp, 1, eight_correction(SPEC)[0], "d", m.Splice.SMOOTH)
    _big_skill(rig.store, (learned, adapted), 76)
    archive = rig.ask(m.ExportSkillRequest(skill="big"), timeout=600).archive
    assert archive is not None
    raw = base64.b64decode(archive)
    assert len(raw) > 64 << 20
    whole = m.encode(m.LearningCommand(m.ImportSkillRequest.model_construct(
        archive=archive, skill="copy", command="import")))  # fmt: skip
    limit = keys.qos_for(keys.LEARNING_COMMAND).max_bytes
    assert len(whole) > limit  # one request: refused by the key limit
    with pytest.raises(RemoteError, match="oversized"):
        rig.client.request_raw(keys.LEARNING_COMMAND, whole, m.LearningReply, timeout=600)
    reqs = import_requests(raw, "copy", False)
    assert len(reqs) == 3
    for req in reqs:
        assert len(m.encode(m.LearningCommand(req))) < limit
        reply = rig.ask(req, timeout=600)  # a loaded machine: 76 MiB checked and written
    assert reply.message == "imported copy"
    assert reply.skills[0].versions == rig.store.skill("big").versions
    np.testing.assert_array_equal(rig.store.demonstration("copy", "d0003").y,
                                  rig.store.demonstration("big", "d0003").y)  # fmt: skip
    assert sorted(p.name for p in rig.root.iterdir()) == ["big", "copy", "eight"]


# ---------------------------------------------------------------- full-pose skills


def test_a_full_pose_skill_is_learned_adapted_stored_and_reloaded(rig: Rig) -> None:
    from lap_common.core.examples import CorrectionSpec, TiltSpec
    from lap_common.core.rotation import geodesic_deg

    d1 = eight_demo(SPEC, TiltSpec())
    d2, intended = eight_correction(SPEC, CorrectionSpec(rate_hz=100.0), TiltSpec(), ref_t=True)
    learned = rig.ask(
        m.LearnRequest(skill="pen", demonstration=m.TrajectoryMsg.from_trajectory(d1))
    )
    v1 = learned.skills[0].versions[-1]
    assert v1.metrics.orientation and v1.metrics.fit_rmse_deg is not None
    assert v1.metrics.fit_rmse_deg < 0.5
    assert learned.trajectory is not None and learned.trajectory.orientation is not None
    adapted = rig.ask(m.AdaptRequest(skill="pen", correction=m.TrajectoryMsg.from_trajectory(d2)))
    o = adapted.skills[0].versions[-1].metrics.orientation_deg
    assert o is not None
    assert o["L1_vs_D2_segment"]["rms"] > 10.0 and o["L2_vs_D2_segment"]["rms"] < 0.3
    assert o["drift_outside"]["max"] < 1e-6
    # what a restart loads: the version rolls out with its orientation, the demo keeps ref_t
    store = SkillStore(rig.root)
    l2 = store.get("pen", 2)
    assert l2.trajectory.orientation is not None
    roll = l2.dmp.rollout()
    assert roll.orientation is not None
    err = geodesic_deg(roll.orientation, intended.orientation)  # type: ignore[arg-type]
    assert np.sqrt(np.mean(err**2)) < 0.3 and err.max() < 1.5  # (100 Hz: coarse at the cuts)
    info = store.skill("pen").info()
    demo_id = info.versions[-1].demonstration
    assert store.demonstration("pen", demo_id).ref_t is not None


def test_assemble_d2_carries_the_robots_clock_and_orientation() -> None:
    from lap_common.core.examples import TiltSpec

    ref = eight_demo(SPEC, TiltSpec())
    assert ref.orientation is not None
    samples = logic.RunSamples.empty()
    # the robot at half speed over the first half of the reference, then position mode
    for k in range(60):
        s = 0.5 * k * 0.02
        i = round(float(s / (ref.t[1] - ref.t[0])))
        x, y, z, w = ref.orientation[i]
        samples.append(10.0 + 0.02 * k, tuple(ref.y[i]), True, s / ref.duration_s, (w, x, y, z))  # type: ignore[arg-type]
    d2 = logic.assemble_d2(samples, ref)
    assert d2.ref_t is not None and d2.orientation is not None
    assert np.all(np.diff(d2.ref_t) >= 0) and d2.ref_t[-1] == pytest.approx(ref.duration_s)
    half = d2.t < 0.02 * 59
    assert np.allclose(np.diff(d2.ref_t[half]), 0.01, atol=1e-9)  # half speed: 10 ms per 20 ms
    assert np.allclose(d2.orientation[-1], ref.orientation[-1])


def test_the_robot_going_away_ends_a_run_or_recording_and_keeps_what_was_stored(
    rig: Rig,
) -> None:
    """robot-sim's token vanishing (a crash, its host cut off) ends what was in progress:
    its result cannot come. Idle again, nothing of the run stored, L1 kept; the robot
    coming back starts nothing."""
    rig.ask(_request("learn"))
    for setup in ([m.RecordCommand()], [m.RunRequest()],
                  [m.RunRequest(), m.ActionRequest(command="impedance")]):  # fmt: skip
        state = _enter(rig, setup)
        assert state != "idle"
        rig.bus.set_alive("robot-sim", False)
        said = f"robot-sim went away (crashed or lost its connection) while {state}"
        deadline = time.monotonic() + 30.0
        while not any(e.message and said in e.message for e in rig.events):
            assert time.monotonic() < deadline, [e.message for e in rig.events]
            time.sleep(0.01)
        assert rig.learning.state == "idle"
        calls = len(rig.robot.calls)
        rig.bus.set_alive("robot-sim", True)
        rig.bus.settle(timeout=120)
        assert len(rig.robot.calls) == calls  # nothing sent to the robot by itself
        rig.robot.motion, rig.robot.recording = None, False  # the robot stopped it
    assert [v.version for v in rig.disk()["eight"].versions] == [1]
    assert rig.ask(m.ActionRequest(command="abort")).state == "idle"


def _stops(rig: Rig) -> int:
    return len([c for c in rig.robot.calls if c[0] == keys.ROBOT_STOP])


def _dropped_for_silence(rig: Rig, state: str, timeout: float = 30.0) -> bool:
    said = "robot-sim sent no state for "
    deadline = time.monotonic() + timeout
    while not any(e.message and said in e.message and f"while {state}" in e.message
                  for e in rig.events):  # fmt: skip
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_a_run_whose_robot_sends_no_more_states_is_dropped_and_the_robot_stopped(
    tmp_path: Path,
) -> None:
    """A robot whose states stop while its token stays (a driver hung with its session
    alive, a token a router kept after a cut link) does not leave a run waiting for a
    result that cannot come: after ``robot_silence_s`` without a state the watch thread
    stops the robot and drops the run (idle, nothing of it stored, the operator told why).
    States that keep coming do not trip it; with no run, silence is no matter."""
    gen = _rig(tmp_path / "skills", robot_silence_s=1.5)
    rig = next(gen)
    try:
        rig.ask(_request("learn"))
        assert _enter(rig, [m.RunRequest()]) == "running"
        t0, progress = time.monotonic(), 0.2
        while time.monotonic() - t0 < 3.0:  # a state every ~0.1 s for twice the limit
            progress += 0.005
            rig.robot.advance(progress)
            time.sleep(0.1)
        assert rig.learning.state == "running"
        stops = _stops(rig)
        assert _dropped_for_silence(rig, "running"), [e.message for e in rig.events]
        assert rig.learning.state == "idle"
        assert _stops(rig) == stops + 1 and rig.robot.motion is None  # stopped, then dropped
        calls = len(rig.robot.calls)
        time.sleep(2.0)  # idle: the robot's silence is no matter
        assert len(rig.robot.calls) == calls and rig.learning.state == "idle"
        assert [v.version for v in rig.disk()["eight"].versions] == [1]
    finally:
        gen.close()


def test_the_robot_watch_on_made_up_times(tmp_path: Path) -> None:
    """``check_robot`` with its clock given (no watch thread): silence counts from the
    later of the run's first sight and the last state; a correction dropped for silence
    leaves the robot in position mode, not compliant; a run that ended is not touched."""
    gen = _rig(tmp_path / "skills", robot_silence_s=5.0, watch=False)
    rig = next(gen)
    robot, learning, bus = rig.robot, rig.learning, rig.bus
    try:
        rig.ask(_request("learn"))
        assert _enter(rig, [m.RunRequest(), m.ActionRequest(command="impedance")]) == "correcting"
        last = learning.svc.last_arrival(keys.ROBOT_STATE)
        assert last is not None
        learning.check_robot(last + 1.0)  # the run first seen 1 s after its last state
        learning.check_robot(last + 5.9)  # 4.9 s since it was seen: not yet
        assert learning.state == "correcting" and _stops(rig) == 0
        learning.check_robot(last + 6.1)
        assert learning.state == "idle" and _stops(rig) == 1
        assert robot.mode == m.RobotMode.POSITION  # not left compliant
        assert _dropped_for_silence(rig, "correcting", timeout=10.0)
        # a run that ends normally is not the watch's
        assert _enter(rig, [m.RunRequest()]) == "running"
        robot.finish()
        bus.settle(timeout=60)
        assert learning.state == "idle"
        learning.check_robot(time.monotonic() + 60.0)
        assert _stops(rig) == 1
        with pytest.raises(ValueError, match="robot_silence_s must be > 0"):
            Learning(bus.service("learning-2"), SkillStore(tmp_path / "s2"), rerun=False,
                     robot_silence_s=0.0)  # fmt: skip
    finally:
        gen.close()


def test_a_stretch_of_lost_robot_states_does_not_lock_the_run_out(rig: Rig) -> None:
    """Found by CI beside other suites (`lap demo --task tilt`): the learning service lost
    24 s of a fast robot's states, and then refused every later one as "24 s after the
    run's previous state", so the correction was never seen. One state far ahead is still
    held back (it would hide the rest of the run); when the stream goes on from it, the
    run goes on from there."""
    r = rig.robot
    rig.ask(_request("learn"))
    assert rig.ask(m.RunRequest()).state == "running"
    r.advance(0.2)
    run = rig.learning.flow.run
    assert run is not None
    # one stray state far ahead: held, then dropped when the next follows the run
    stray = r._state(np.zeros(3), r.motion)
    r.svc.put(keys.ROBOT_STATE, stray.model_copy(update={"sim_time_s": r._time + 100.0}))
    rig.bus.settle(timeout=120)
    r.advance(0.25)
    assert max(run.samples.t) < r._time + 1e-9  # the stray's time never entered the run
    # a stretch lost (5 s of robot time: no state arrived), then the stream goes on
    r._time += 5.0
    r.advance(0.3)
    assert run.samples.t[-1] == pytest.approx(r._time)
    assert rig.ask(m.ActionRequest(command="impedance")).state == "correcting"
    r.advance(0.6)  # the operator pushes 15 mm toward -y meanwhile
    adapted = rig.ask(m.ActionRequest(command="position"))
    v = adapted.skills[0].versions[-1]
    assert adapted.state == "finishing" and v.segment is not None
    assert v.metrics.mse_before_segment_mm2[1] > 10.0  # the push was seen
    r.advance(1.0)
    r.finish()
    rig.bus.settle(timeout=120)
