"""The fuzz case generators, without a stack: coverage, determinism, one problem per case."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.tools.reliability import fuzz

TARGETS = fuzz.targets()


def _ids(t: fuzz.Target) -> str:
    return t.key


def test_every_key_a_service_serves_or_consumes_has_a_target() -> None:
    assert fuzz.uncovered(TARGETS) == []  # the library's keys too (lap/library)
    served = {t.name for t in TARGETS if t.kind == "query"}
    assert served == {s.key for s in keys.KEYS if s.kind == "query"}
    status = [t.key for t in TARGETS if t.name == "status/<service>"]
    assert status == [keys.status(s) for s in (*fuzz.SERVICE_NAMES, "library")]
    consumed = {t.name: t.consumers for t in TARGETS if t.kind == "pubsub"}
    assert consumed[keys.ROBOT_STATE] == ("learning", "executor")  # a forged state: both
    assert consumed[keys.LEARNING_EVENT] == ("speech",)  # the tones; clients and Rerun too
    assert consumed[keys.SPEECH_FEEDBACK] == ()  # lap speaker only
    assert consumed[keys.PRODUCTION_EVENT] == ()


def test_targets_follow_the_services_asked_for() -> None:
    only = fuzz.targets(["learning"])
    assert {t.key for t in only} == {keys.LEARNING_COMMAND, keys.status("learning"),
                                     keys.ROBOT_STATE, keys.SPEECH_COMMAND,
                                     keys.robot_execution("fuzz"), keys.SPEECH_FEEDBACK,
                                     keys.PRODUCTION_EVENT}  # fmt: skip
    assert all(t.consumers in ((), ("learning",)) for t in only)


def test_the_library_keys_are_in_its_space_and_only_with_it() -> None:
    """The library's keys (and its status) are sent in the space lap/library; a stack
    without the library (``services`` without it) leaves exactly them uncovered."""
    lib = [t for t in TARGETS if t.space == keys.LIBRARY]
    assert {t.name for t in lib} == {s.key for s in keys.KEYS if s.space == keys.LIBRARY} | {
        "status/<service>"}  # fmt: skip
    assert all(t.consumers == ("library",) for t in lib)
    assert {t.key for t in lib} == {keys.library_publish("fuzz", "fuzz-skill"),
                                    keys.library_skill("fuzz", "fuzz-none"), keys.LIBRARY_INDEX,
                                    keys.status("library")}  # fmt: skip
    cells = fuzz.targets(fuzz.SERVICE_NAMES)
    assert all(t.space == "cell" for t in cells)
    assert fuzz.uncovered(cells) == [s.key for s in keys.KEYS if s.space == keys.LIBRARY]


@pytest.mark.parametrize("target", TARGETS, ids=_ids)
def test_the_valid_examples_are_valid(target: fuzz.Target) -> None:
    """Each case changes one thing in a valid message: the message must be valid."""
    for msg in fuzz._examples(target, "fuzz"):
        valid, field, text = fuzz.local_verdict(target, m.encode(msg))
        assert valid, (type(msg).__name__, field, text)


@pytest.mark.parametrize("target", TARGETS, ids=_ids)
def test_cases_are_deterministic_and_cover_the_families(target: fuzz.Target) -> None:
    a = fuzz.cases_for(target, seed=3)
    b = fuzz.cases_for(target, seed=3)
    assert [c.description for c in a.cases] == [c.description for c in b.cases]
    small = [c for c in a.cases if c.family not in ("oversized", "trajectory", "huge_json")]
    assert [c.payload() for c in small] == [
        c.payload() for c in b.cases if c.family not in ("oversized", "trajectory", "huge_json")
    ]
    other = fuzz.cases_for(target, seed=4)
    noise = [c.payload() for c in a.cases if c.family == "random_bytes"]
    assert noise != [c.payload() for c in other.cases if c.family == "random_bytes"]
    families = Counter(c.family for c in a.cases)
    for fam in (
        "random_bytes",
        "empty",
        "json_scalar",
        "truncated",
        "non_utf8",
        "deep_nesting",
        "huge_json",
        "oversized",
        "schema_version",
        "extra_field",
    ):
        assert families[fam] >= 1, fam  # fmt: skip
    assert set(families) <= set(fuzz.FAMILIES)


@pytest.mark.parametrize("target", TARGETS, ids=_ids)
def test_generic_cases_each_break_the_schema_once(target: fuzz.Target) -> None:
    """Schema cases are invalid for the service's own model, and expect the field it names."""
    cs = fuzz.cases_for(target, seed=0)
    for case in cs.cases:
        if case.family in fuzz.CORE_FAMILIES or case.family in ("oversized", "huge_json"):
            continue
        data = case.payload()
        valid, field, text = fuzz.local_verdict(target, data)
        if case.accept_reason is not None:
            assert valid, case.description
            continue
        assert not valid, case.description
        if field is not None and case.family not in fuzz.FAMILIES[:8]:
            assert case.expect == (field,), (case.description, field, text)
    # after the schema fixes, every mutation the generator tries is refused
    assert cs.schema_valid == []


@pytest.mark.parametrize("target", TARGETS, ids=_ids)
def test_oversized_cases_are_one_byte_over_the_limit(target: fuzz.Target) -> None:
    sizes = [len(c.payload()) for c in fuzz.cases_for(target).cases if c.family == "oversized"]
    assert sizes == [target.max_bytes + 1] * 2


def test_a_sample_keeps_every_family_and_all_core_cases() -> None:
    target = next(t for t in TARGETS if t.name == keys.ROBOT_EXECUTE)
    full = fuzz.cases_for(target, seed=1)
    sample = fuzz.cases_for(target, seed=1, per_key=25)
    core = [c.description for c in full.cases if c.family in fuzz.CORE_FAMILIES]
    assert [c.description for c in sample.cases if c.family in fuzz.CORE_FAMILIES] == core
    generic = [c for c in sample.cases if c.family not in fuzz.CORE_FAMILIES]
    assert len(generic) == 25
    assert {c.family for c in generic} == {c.family for c in full.cases} - set(fuzz.CORE_FAMILIES)
    other = fuzz.cases_for(target, seed=2, per_key=25)
    assert [c.description for c in other.cases] != [c.description for c in sample.cases]


def test_robot_trajectory_cases_never_pass_the_robot() -> None:
    """Every execute case with a trajectory is refused: by the schema or by robot-sim's check
    (workspace, approach, joint ranges and speeds), in this process."""
    from services.robot_sim.sim import Simulator, TrajectoryRejected

    sim = Simulator()
    target = next(t for t in TARGETS if t.name == keys.ROBOT_EXECUTE)
    cases = [c for c in fuzz.cases_for(target).cases if c.family in ("trajectory", "semantic")]
    assert len(cases) >= 30
    checked = 0
    for case in cases:
        data = case.payload()
        try:
            req = m.ExecuteRequest.model_validate_json(data)
        except ValueError:
            continue  # the schema refuses it
        traj = req.trajectory.trajectory
        with pytest.raises(TrajectoryRejected):
            sim.check_trajectory(traj.t, traj.y, req.speed_scale)
        checked += 1
    assert checked >= 8  # workspace (far, below, through the base), speed, wiggle, length


def test_learning_trajectory_cases_never_make_a_skill() -> None:
    from services.learning import logic

    target = next(t for t in TARGETS if t.name == keys.LEARNING_COMMAND)
    for case in fuzz.cases_for(target).cases:
        if case.family != "trajectory":
            continue
        try:
            cmd = m.LearningCommand.model_validate_json(case.payload())
        except ValueError:
            continue
        req = cmd.root
        assert isinstance(req, m.LearnRequest | m.AdaptRequest)
        traj = req.demonstration if isinstance(req, m.LearnRequest) else req.correction

        def learn(traj: m.TrajectoryMsg = traj) -> None:
            logic.check_path(traj.trajectory, "demonstration")
            logic.learn_version(traj.trajectory, "x")

        with pytest.raises(logic.LearningError):
            learn()


def test_stream_cases_are_refused_by_the_schema_or_the_consumers_checks() -> None:
    from services.learning import logic

    state = next(t for t in TARGETS if t.name == keys.ROBOT_STATE)
    for case in fuzz.cases_for(state).cases:
        valid, _, _ = fuzz.local_verdict(state, case.payload())
        if valid:  # forged but well-formed: the consumers' plausibility check refuses it
            st = m.RobotState.model_validate_json(case.payload())
            assert logic.implausible_state(st) is not None, case.description


def test_the_report_is_json() -> None:
    res = fuzz.CaseResult("non_finite", "speed: NaN", 12, "error", 1.5, "invalid_payload",
                          "speed", "speed: Input should be a finite number", True)  # fmt: skip
    ok = fuzz.CaseResult("empty", "empty payload", 0, "accepted", 1.0, justified="by design")
    bad = fuzz.CaseResult("forged", "q1 at 10 rad", 300, "accepted", 3000.0,
                          consumers={"learning": "accepted"})  # fmt: skip
    k1 = fuzz.KeyReport("robot/mode", "robot/mode", "query", ("robot-sim",), [res, ok])
    k2 = fuzz.KeyReport("robot/state", "robot/state", "pubsub", ("learning",), [bad])
    health = fuzz.ServiceHealth("learning", 10, 10, 100 << 20, 120 << 20, 110 << 20, 130 << 20)
    report = fuzz.FuzzReport(0, 20, [k1, k2], [health], 3.0)
    d = json.loads(json.dumps(report.as_dict(cases=True)))
    assert d["cases"] == 3
    assert d["crashes"] == 0
    assert d["keys"][0]["errors"] == 1
    assert d["keys"][0]["justified"] == 1
    assert d["keys"][1]["accepted"] == 1
    assert d["services"][0]["rss_growth_bytes"] == 20 << 20
    assert d["services"][0]["new_high_bytes"] == 20 << 20  # peak 110 -> 130 MiB
    within = fuzz.ServiceHealth("executor", 1, 1, 258 << 20, 316 << 20, 440 << 20, 440 << 20)
    assert within.rss_growth_bytes == 58 << 20 and within.new_high_bytes == 0  # within the peak
    assert within.retained_bytes == 0
    peak = fuzz.ServiceHealth("robot-sim", 1, 1, 523 << 20, 560 << 20, 669 << 20, 721 << 20)
    assert peak.new_high_bytes == 52 << 20 and peak.retained_bytes == 37 << 20  # a transient
    leak = fuzz.ServiceHealth("speech", 1, 1, 400 << 20, 480 << 20, 450 << 20, 530 << 20)
    assert leak.retained_bytes == 80 << 20  # a leak raises both
    assert d["services"][0]["retained_bytes"] == 20 << 20
    problems = report.problems(rss_limit_bytes=10 << 20)
    assert any("q1 at 10 rad" in p for p in problems)
    assert any("resident memory grew 20.0 MiB" in p for p in problems)
    assert report.problems(rss_limit_bytes=50 << 20) == [p for p in problems if "memory" not in p]


def test_the_strict_json_the_schemas_promise() -> None:
    """Found by the fuzzing: pydantic's lax mode took "0.5" and true for numbers."""
    bad = [
        (m.ModeRequest, b'{"mode": "impedance", "speed_scale": "0.5"}', "speed_scale"),
        (m.ModeRequest, b'{"mode": "impedance", "speed_scale": true}', "speed_scale"),
        (m.StopRequest, b'{"schema_version": true}', "schema_version"),
        (m.OperatorWrench, b'{"seq": "3", "stamp_s": 0, "force": [0, 0, 0]}', "seq"),
        (m.OperatorWrench, b'{"seq": 3, "stamp_s": 0, "force": [1e5, 0, 0]}', "force.0"),
        (m.ProductionCommand, b'{"command": "halt", "optimize_speed": 1}', "optimize_speed"),
    ]
    for model, data, field in bad:
        with pytest.raises(ValidationError) as err:
            model.model_validate_json(data)
        assert m.describe_error(err.value)[1] == field
    cmd = b'{"command": "list", "schema_version": true}'
    with pytest.raises(ValidationError, match="schema_version"):
        m.LearningCommand.model_validate_json(cmd)
    # built in Python, models stay lax (numpy numbers, lists for tuples)
    st = m.ModeRequest(mode="impedance", speed_scale=np.float64(0.5))  # type: ignore[arg-type]
    assert st.speed_scale == 0.5


def test_trajectory_limits() -> None:
    t = np.arange(m.MAX_SAMPLES + 1) / 1000.0
    y = np.zeros((t.size, 3))
    doc = {"t": fuzz._enc(t), "y": fuzz._enc(y)}
    with pytest.raises(ValueError, match="at most 500000"):
        m.TrajectoryMsg.model_validate_json(json.dumps(doc))
    t = np.linspace(0.0, m.MAX_DURATION_S + 1, 50)
    with pytest.raises(ValueError, match="duration"):
        m.TrajectoryMsg.model_validate_json(
            json.dumps({"t": fuzz._enc(t), "y": fuzz._enc(np.zeros((50, 3)))})
        )
    with pytest.raises(ValueError, match="not metres"):
        m.TrajectoryMsg.model_validate_json(
            json.dumps({"t": fuzz._enc(np.arange(50.0)), "y": fuzz._enc(np.full((50, 3), 550.0))})
        )


def test_library_cases_are_refused_by_the_library_naming_the_problem(tmp_path: Path) -> None:
    """Every case of the library's publish and fetch keys against the real ``Library`` on a
    fake bus (the runtime's size limits and schemas): an error naming the problem, or (a
    release a robot cannot run) stored, as documented; the valid example is stored."""
    from lap_common.bus.fake import FakeBus
    from lap_common.bus.runtime import RemoteError
    from services.library.service import Library
    from services.library.store import LibraryStore

    bus = FakeBus()
    try:
        store = LibraryStore(tmp_path / "library")
        Library(bus.service("library"), store)
        client = bus.service("fuzz")
        accepted: list[str] = []
        for target in TARGETS:
            if target.space != keys.LIBRARY or target.name == "status/<service>":
                continue
            for case in fuzz.cases_for(target, seed=0).cases:
                reply: m.ErrorReply | None = None
                try:
                    client.request_raw(case.key, case.payload(), m.LibraryReply, timeout=60)
                except RemoteError as err:
                    reply = err.reply
                if reply is None:
                    assert case.accept_reason is not None, case.description
                    accepted.append(f"{target.name}: {case.family}: {case.description}")
                    continue
                assert fuzz._matches(case.expect, reply), (case.description, reply)
                assert reply.code != m.ErrorCode.INTERNAL, case.description
        unrunnable = len(fuzz.ROBOT_ONLY_VARIANTS)
        assert len(accepted) == unrunnable + 1, accepted  # and the empty index query
        stored = store.releases()
        assert sorted(p.skill for p in stored) == [f"fuzz-unrunnable-{i}"
                                                   for i in range(1, unrunnable + 1)]  # fmt: skip
        # the valid example is a release the library stores, and sends back as it was
        target = next(t for t in TARGETS if t.name == "publish/<cell>/<skill>")
        (example,) = fuzz._examples(target, "fuzz")
        client.request(target.key, example, m.LibraryReply)
        got = client.request(keys.library_skill("fuzz", "fuzz-skill"), m.LibraryFetchRequest(),
                             m.LibraryReply)  # fmt: skip
        assert got.archive == example.archive  # type: ignore[attr-defined]
    finally:
        bus.close()
