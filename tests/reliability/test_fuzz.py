"""Bad input against the real stack (``lap up``: router and every service, on 127.0.0.1).

Default: a sample of every key (``FAST_PER_KEY`` generic cases per key, and every
trajectory, semantic and forged case), twice with two seeds: the first pass warms the
services up, the second measures their memory. ``-m slow``: every case, twice.

Asserted: no service crashes (same pid, still answering); every query case gets an
error reply naming the problem, or is a documented acceptance; every stream case is
counted ``rejected`` by every consumer; resident memory rises at most
``RSS_WARM_LIMIT`` above its high-water mark over a pass after the first (and grows at
most ``RSS_COLD_LIMIT`` over any pass:
zenoh keeps a buffer for the largest message it received, 64 MiB, and allocators keep
a high-water mark); the services still do real work afterwards.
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
#: How far a service's resident memory may rise above its earlier high-water mark over
#: the last of several passes of bad input (a leak keeps raising it; RSS moving within
#: memory the process held before is the allocators', e.g. 258 -> 316 MiB under a
#: 440 MiB peak on a loaded machine).
RSS_WARM_LIMIT = 50 << 20
#: ... and over the first pass (warm-up: buffers, caches, the allocators' high water).
RSS_COLD_LIMIT = 256 << 20
#: Acceptances that are right by design (each documented in lap_common.tools.reliability.fuzz).
JUSTIFIED = {
    ("robot/stop", "empty"),
    ("status/<service>", "empty"),
    ("robot/execution/<id>", "forged"),
}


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
                  f"{(h.peak_rss_after or 0) >> 20} MiB")  # fmt: skip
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
            assert (h.new_high_bytes or 0) < RSS_WARM_LIMIT, h.as_dict()


def _still_working(client: zenoh.Session) -> None:
    for name in fuzz.SERVICE_NAMES:
        info = request(client, keys.status(name), m.StatusRequest(), m.StatusInfo)
        assert info.name == name
    listed = request(client, keys.LEARNING_COMMAND, m.LearningCommand(m.ListSkillsRequest()),
                     m.LearningReply, timeout=30)  # fmt: skip
    assert all(not s.skill.startswith("fuzz") for s in listed.skills)  # nothing slipped in
    mode = request(client, keys.ROBOT_MODE, m.ModeRequest(mode=m.RobotMode.POSITION),
                   m.ModeReply)  # fmt: skip
    assert mode.mode == m.RobotMode.POSITION
    prod = request(client, keys.PRODUCTION_COMMAND, m.ProductionCommand(command="status"),
                   m.ProductionReply)  # fmt: skip
    assert not prod.running


@pytest.mark.slow  # a fuzz pass over a live stack (the cases: test_fuzz_cases)
def test_bad_input_on_every_key(
    stack: Up, client: zenoh.Session, tmp_path_factory: pytest.TempPathFactory
) -> None:
    t0 = time.monotonic()
    reports = [fuzz.run_fuzz(client, seed=seed, per_key=FAST_PER_KEY) for seed in (0, 1)]
    print(f"fuzzing took {time.monotonic() - t0:.1f} s")
    _check(reports, tmp_path_factory.mktemp("fuzz") / "fuzz.json")
    _still_working(client)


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
    stack: Up, client: zenoh.Session, tmp_path_factory: pytest.TempPathFactory
) -> None:
    t0 = time.monotonic()
    reports = [fuzz.run_fuzz(client, seed=seed) for seed in (0, 1, 2)]
    print(f"fuzzing took {time.monotonic() - t0:.1f} s")
    _check(reports, tmp_path_factory.mktemp("fuzz") / "fuzz-full.json")
    _still_working(client)
