"""Bad input against the real stack (``lap up --library``: router, every service and the
skill library, on 127.0.0.1).

``-m slow``: a sample of every key (``FAST_PER_KEY`` generic cases per key, and every
trajectory, semantic and forged case), twice with two seeds: the first pass warms the
services up, the second measures their memory; and every case, three times. Default: the
same sample of the library's keys (``lap/library/...``: publish, skills, index, its
status), twice, then real work of the library with a cell's learning service.

Asserted: no service crashes (same pid, still answering); every query case gets an
error reply naming the problem, or is a documented acceptance; every stream case is
counted ``rejected`` by every consumer; a pass after the first retains at most
``RSS_WARM_LIMIT`` (``ServiceHealth.retained_bytes``: the smaller of the settled
growth and the rise above the earlier high-water mark; a leak raises both), and no pass
grows a service by more than ``RSS_COLD_LIMIT`` (zenoh keeps a buffer for the largest
message it received, 64 MiB, and allocators keep a high-water mark); the services still
do real work afterwards.

The library's documented acceptances: an empty index query (every release), and a
release whose trajectory a robot cannot run (beyond its reach, below its table, through
its base, shorter than its shortest motion): the library runs no robot, so it stores it,
and the cell that fetches it refuses it naming the reason (checked here after the fuzzing,
with the real learning service).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import RemoteError, request
from lap_common.core.examples import EightSpec, eight_demo
from lap_common.tools.reliability import fuzz
from lap_common.tools.supervisor import Up

FAST_PER_KEY = 20
#: What a service may retain over the last of several passes of bad input: a leak raises
#: both its settled memory and its peaks; either alone moves without one (RSS within the
#: high-water mark, e.g. 258 -> 316 MiB under a 440 MiB peak on a loaded machine; a peak
#: with the largest payload's transient, e.g. robot-sim 669 -> 721 MiB while it settled
#: 37 MiB higher).
RSS_WARM_LIMIT = 50 << 20
#: ... and over the first pass (warm-up: buffers, caches, the allocators' high water).
RSS_COLD_LIMIT = 256 << 20
#: Acceptances that are right by design (each documented in lap_common.tools.reliability.fuzz).
JUSTIFIED = {
    ("robot/stop", "empty"),
    ("status/<service>", "empty"),
    ("robot/execution/<id>", "forged"),
    ("index", "empty"),
    ("publish/<cell>/<skill>", "trajectory"),
}
#: The library's keys, for a pass over them alone.
LIBRARY_KEYS = ("publish/<cell>/<skill>", "skills/<source>/<skill>", keys.LIBRARY_INDEX,
                "status/<service>")  # fmt: skip


def _check(reports: list[fuzz.FuzzReport], out: Path | None = None) -> None:
    if out is not None:
        out.write_text(json.dumps([r.as_dict(cases=True) for r in reports], indent=1))
    for rep in reports:
        print(f"seed {rep.seed}, per key {rep.per_key}: {rep.cases} cases in {rep.seconds:.1f} s")
        for k in rep.keys:
            s = k.summary()
            print(f"  {k.concrete_key:28s} {s['cases']:4d} cases {s['errors']:4d} errors "
                  f"{s['rejected']:4d} rejected {s['accepted']} accepted {s['justified']} "
                  f"justified {s['silent']} silent {s['crashes']} crashes")  # fmt: skip
        for h in rep.services:
            print(f"  {h.name}: pid {h.pid_before} -> {h.pid_after}, RSS "
                  f"{(h.rss_before or 0) >> 20} -> {(h.rss_after or 0) >> 20} MiB, peak "
                  f"{(h.peak_rss_after or 0) >> 20} MiB, retained "
                  f"{(h.retained_bytes or 0) / 2**20:.0f} MiB")  # fmt: skip
    for rep in reports:
        assert rep.crashes == 0, [h.as_dict() for h in rep.services if h.crashed]
        assert all(not k.crashed for k in rep.keys)
        assert rep.problems() == []
        for k in rep.keys:
            assert k.schema_valid == [], (k.key, k.schema_valid)
            for r in k.justified:
                assert (k.key, r.family) in JUSTIFIED, (k.key, r.description)
            if k.kind == "query":
                assert k.count("error") + len(k.justified) == k.cases, k.key
            elif k.consumers:
                assert k.count("rejected") + len(k.justified) == k.cases, k.key
    # memory plateaus: every pass grows less than the cold limit, and the last rises less
    # than the warm one above the high-water mark of the passes before it (a middle pass
    # can still take a fresh high-water mark on a loaded machine)
    for rep in reports:
        for h in rep.services:
            assert (h.rss_growth_bytes or 0) < RSS_COLD_LIMIT, h.as_dict()
    if len(reports) > 1:
        for h in reports[-1].services:
            assert (h.retained_bytes or 0) < RSS_WARM_LIMIT, h.as_dict()


def _still_working(client: zenoh.Session, library: zenoh.Session | None = None) -> None:
    for name in fuzz.SERVICE_NAMES:
        info = request(client, keys.status(name), m.StatusRequest(), m.StatusInfo)
        assert info.name == name
    if library is not None:
        _library_still_working(client, library)
    listed = request(client, keys.LEARNING_COMMAND, m.LearningCommand(m.ListSkillsRequest()),
                     m.LearningReply, timeout=30)  # fmt: skip
    assert all(not s.skill.startswith("fuzz") for s in listed.skills)  # nothing slipped in
    mode = request(client, keys.ROBOT_MODE, m.ModeRequest(mode=m.RobotMode.POSITION),
                   m.ModeReply)  # fmt: skip
    assert mode.mode == m.RobotMode.POSITION
    prod = request(client, keys.PRODUCTION_COMMAND, m.ProductionCommand(command="status"),
                   m.ProductionReply)  # fmt: skip
    assert not prod.running


def _library_still_working(client: zenoh.Session, library: zenoh.Session) -> None:
    """The library answers, stored only the documented acceptances, and does real work:
    the valid release the cases were made from is published, and this cell's learning
    service fetches it as a skill; the releases a robot cannot run it refuses, naming why."""
    info = request(library, keys.status(keys.LIBRARY), m.StatusRequest(), m.StatusInfo)
    assert info.name == keys.LIBRARY
    index = request(library, keys.LIBRARY_INDEX, m.LibraryListRequest(), m.LibraryReply)
    unrunnable = [f"fuzz-unrunnable-{i}" for i in range(1, len(fuzz.ROBOT_ONLY_VARIANTS) + 1)]
    stored = {(p.source_cell, p.skill) for p in index.releases}
    assert stored - {("fuzz", "fuzz-skill")} == {("fuzz", s) for s in unrunnable}, stored
    for skill in unrunnable:  # why storing them is right: a cell refuses them on fetch
        with pytest.raises(RemoteError, match=f"L1 of '{skill}'") as err:
            request(client, keys.LEARNING_COMMAND, m.LearningCommand(
                m.FetchSkillRequest(skill=skill, source_cell="fuzz")),
                m.LearningReply, timeout=120)  # fmt: skip
        assert "workspace" in err.value.reply.message or "too short" in err.value.reply.message
    target = next(t for t in fuzz.targets([keys.LIBRARY]) if t.name == "publish/<cell>/<skill>")
    (example,) = fuzz._examples(target, "fuzz")
    pub = request(library, target.key, example, m.LibraryReply, timeout=60)
    assert pub.releases[0].skill == "fuzz-skill" and pub.releases[0].release == 1, pub.message
    got = request(client, keys.LEARNING_COMMAND, m.LearningCommand(
        m.FetchSkillRequest(skill="fuzz-skill", source_cell="fuzz", name="library-fetched",
                            replace=True)), m.LearningReply, timeout=120)  # fmt: skip
    assert "fetched fuzz/fuzz-skill release 1: L1" in got.message, got.message
    try:
        skill = request(client, keys.LEARNING_COMMAND, m.LearningCommand(
            m.GetSkillRequest(skill="library-fetched")), m.LearningReply, timeout=60)  # fmt: skip
        assert skill.trajectory is not None and skill.trajectory.trajectory.n > 20
    finally:  # the store as it was (other tests list it)
        delete = m.LearningCommand(m.DeleteSkillRequest(skill="library-fetched"))
        request(client, keys.LEARNING_COMMAND, delete, m.LearningReply, timeout=60)


def test_bad_input_on_the_library(
    stack: Up,
    client: zenoh.Session,
    library: zenoh.Session,
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    """The library's keys alone (``lap/library/...``), a sample twice: its own checks
    refuse every case naming the problem, it keeps its pid and its memory, then works."""
    t0 = time.monotonic()
    # the same sample twice: the second pass sees exactly the first's cases, so a new
    # high-water mark is growth, not a bigger case (with two samples, seeds 0 and 1, the
    # second took a peak 56 MB higher in CI beside another suite: the library's largest
    # cases, archives of up to 32 MiB, differ between samples; every case, twice: slow)
    reports = [fuzz.run_fuzz(client, library=library, services=[keys.LIBRARY],
                             only=LIBRARY_KEYS, seed=0, per_key=FAST_PER_KEY)
               for _ in range(2)]  # fmt: skip
    print(f"fuzzing the library took {time.monotonic() - t0:.1f} s")
    assert {k.key for k in reports[0].keys} == set(LIBRARY_KEYS)
    assert {k.concrete_key for k in reports[0].keys} == {
        keys.library_publish("fuzz", "fuzz-skill"), keys.library_skill("fuzz", "fuzz-none"),
        keys.LIBRARY_INDEX, keys.status(keys.LIBRARY)}  # fmt: skip
    _check(reports, tmp_path_factory.mktemp("fuzz") / "fuzz-library.json")
    _library_still_working(client, library)


@pytest.mark.slow  # a fuzz pass over a live stack (the cases: test_fuzz_cases)
def test_bad_input_on_every_key(
    stack: Up,
    client: zenoh.Session,
    library: zenoh.Session,
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    t0 = time.monotonic()
    reports = [fuzz.run_fuzz(client, library=library, seed=seed, per_key=FAST_PER_KEY)
               for seed in (0, 1)]  # fmt: skip
    print(f"fuzzing took {time.monotonic() - t0:.1f} s")
    covered = {k.key for k in reports[0].keys}  # every key, the library's too
    assert [s.key for s in keys.KEYS if s.kind != "liveliness" and s.key not in covered] == []
    assert {h.name for h in reports[0].services} == set(fuzz.FUZZ_SERVICES)
    _check(reports, tmp_path_factory.mktemp("fuzz") / "fuzz.json")
    _still_working(client, library)


def test_a_production_run_at_margin_1_stays_within_what_the_robot_accepts(
    stack: Up, client: zenoh.Session
) -> None:
    """After the fuzzing, real work: teach a skill, produce it at the largest margin; the
    executor's plan stays below the robot's speed limit, so the robot runs it."""
    demo = eight_demo(EightSpec(duration_s=10.0, rate_hz=200.0))
    learn = m.LearningCommand(
        m.LearnRequest(skill="limits", demonstration=m.TrajectoryMsg.from_trajectory(demo))
    )
    request(client, keys.LEARNING_COMMAND, learn, m.LearningReply, timeout=60)
    rep = request(client, keys.PRODUCTION_COMMAND,
                  m.ProductionCommand(skill="limits", margin=1.0), m.ProductionReply,
                  timeout=60)  # fmt: skip
    deadline = time.monotonic() + 120
    while True:  # the reply comes before the plan; status has it (and the cycles) later
        status = request(client, keys.PRODUCTION_COMMAND, m.ProductionCommand(command="status"),
                         m.ProductionReply)  # fmt: skip
        if not status.running:
            break
        assert time.monotonic() < deadline, "production did not finish"
        time.sleep(0.2)
    assert status.run_id == rep.run_id and status.state == "completed", status.message
    assert status.within_limits and status.speedup is not None and status.speedup > 1.0
    assert status.peak_velocity_ratio is not None and status.peak_velocity_ratio <= 1.0
    cycle = next(e for e in status.events if e.run_id == rep.run_id and e.kind == "cycle")
    assert cycle.status == "completed", cycle.message
    # and a faster-than-limits request of the same path is refused before any motion
    traj = m.TrajectoryMsg.from_trajectory(demo)
    fast = m.ExecuteRequest(execution_id="limits-fast", trajectory=traj, speed_scale=6.0,
                            owner=fuzz.FUZZ_OWNER)  # fmt: skip
    with client.liveliness().declare_token(keys.alive(fuzz.FUZZ_OWNER)):  # the owner's
        time.sleep(0.3)  # robot-sim sees the token
        with pytest.raises(RemoteError, match="would move at") as err:
            request(client, keys.ROBOT_EXECUTE, fast, m.ExecuteReply, timeout=60)
    assert err.value.reply.field == "trajectory"


def test_operator_scripts_outside_the_workspace_are_refused(client: zenoh.Session) -> None:
    demo = eight_demo(EightSpec(duration_s=10.0, rate_hz=100.0))
    far = demo.y.copy()
    far[50] = [0.0, 0.0, 0.25]  # in the robot's base
    from lap_common.core.trajectory import Trajectory

    script = m.OperatorScript(
        script_id="far", kind="teach", path=m.TrajectoryMsg.from_trajectory(Trajectory(demo.t, far))
    )
    with pytest.raises(RemoteError, match="outside the reachable workspace") as err:
        request(client, keys.OPERATOR_SCRIPT, script, m.OperatorScriptReply, timeout=30)
    assert err.value.reply.field == "path"


@pytest.mark.slow
def test_every_bad_input_on_every_key(
    stack: Up,
    client: zenoh.Session,
    library: zenoh.Session,
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    t0 = time.monotonic()
    reports = [fuzz.run_fuzz(client, library=library, seed=seed) for seed in (0, 1, 2)]
    print(f"fuzzing took {time.monotonic() - t0:.1f} s")
    _check(reports, tmp_path_factory.mktemp("fuzz") / "fuzz-full.json")
    _still_working(client, library)
