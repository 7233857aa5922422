"""Issue 16, item 2: the skill library across cells, with real processes on 127.0.0.1.

``lap up --cell a --library`` (the router, the library, cell a's learning service) and
``lap up --cell b`` (cell b's learning service; in the slow test also its robot-sim and
executor) on one router: a skill taught and corrected in cell a (the ``learn`` and
``adapt`` queries, generated data) and accepted is published with ``lap skills publish``,
fetched into cell b with ``lap skills fetch``, its provenance read there with ``lap skills
show`` and ``--json``, and (slow) produced by cell b's executor on cell b's robot. And the
access control of the library's keys under a secure router: per role and per cell.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from lap_common.bus import keys, library, security
from lap_common.bus import messages as m
from lap_common.bus.runtime import request
from lap_common.bus.zenoh_config import client_config
from lap_common.core.examples import EightSpec, eight_correction, eight_demo
from lap_common.tools.reliability import logins as lg
from lap_common.tools.supervisor import Up, clean_env, free_port, lap_up_process

REPO = Path(__file__).resolve().parents[2]
SPEC = EightSpec(duration_s=6.0, rate_hz=250.0)


def _env() -> dict[str, str]:
    return {**clean_env(), "PYTHONPATH": str(REPO), "LAP_SESSION": "", "LAP_CELL": "",
            "LAP_SIM_FAST": "1"}  # fmt: skip


def _credentials(up: Up, cell: str) -> dict[str, str]:
    """The cell's operator's credentials, when its lap up is secure (else none)."""
    secrets = up.data_dir.parents[1] / "secrets"
    if not (secrets / "users.txt").exists():
        return {}
    return security.Secrets(secrets, cell=cell).client_env(security.OPERATOR)


def _lap(up: Up, cell: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "lap_common.tools.cli", *args, "--connect", up.endpoint],
        env={**_env(), "LAP_CELL": cell, **_credentials(up, cell)},
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def _ask(up: Up, req: object) -> m.LearningReply:
    with zenoh.open(client_config([up.endpoint], env=_credentials(up, up.cell), cell=up.cell)) as s:
        return request(s, keys.LEARNING_COMMAND, m.LearningCommand(req), m.LearningReply,
                       timeout=60)  # type: ignore[arg-type]  # fmt: skip


def _teach(up: Up) -> None:
    """Cell a: D1 → L1, a correction D2 → L2, accepted."""
    d1 = m.TrajectoryMsg.from_trajectory(eight_demo(SPEC))
    _ask(up, m.LearnRequest(skill="eight", demonstration=d1))
    d2, _ = eight_correction(SPEC)
    _ask(up, m.AdaptRequest(skill="eight", correction=m.TrajectoryMsg.from_trajectory(d2)))
    _ask(up, m.ActionRequest(command="accept", skill="eight"))


def _cells(tmp: Path, b_services: list[str], secure: bool = False) -> Iterator[tuple[Up, Up]]:
    """Cell a with the library, cell b; ``secure``: ``lap up --secure --same-user`` with
    every cell's users (and the library's) created before the router starts."""
    port = free_port()
    data = tmp / "data"
    extra: list[str] = []
    creds: dict[str, dict[str, str]] = {"a": {}, "b": {}}
    if secure:
        extra = ["--secure", "--same-user"]
        security.init_secrets(data / "secrets", (security.LIBRARY_ROLE,))
        for cell in creds:
            s = security.init_secrets(data / "secrets", cell=cell)
            creds[cell] = s.client_env(security.OPERATOR)
    with ExitStack() as stack:
        a = stack.enter_context(lap_up_process(
            tmp / "a", port=port, env=_env(), services=["learning"], cell="a", data_root=data,
            args=["--library", "--only", "learning", *extra], client_env=creds["a"]))  # fmt: skip
        only = [x for name in b_services for x in ("--only", name)]
        b = stack.enter_context(lap_up_process(
            tmp / "b", port=port, env=_env(), services=b_services, cell="b", data_root=data,
            args=[*only, *extra], client_env=creds["b"]))  # fmt: skip
        yield a, b


def _publish_and_fetch(a: Up, b: Up) -> dict[str, object]:
    """Taught in a, published, fetched into b; b's ``lap skills --json`` entry."""
    _teach(a)
    out = _lap(a, "a", "skills", "publish", "eight")
    assert out.returncode == 0, out.stderr
    assert "published a/eight release 1 (L2" in out.stdout
    listing = _lap(b, "b", "skills", "library")
    assert listing.returncode == 0, listing.stderr
    assert "a/eight" in listing.stdout and "L2" in listing.stdout
    out = _lap(b, "b", "skills", "fetch", "eight", "--from", "a")
    assert out.returncode == 0, out.stderr
    assert "fetched a/eight release 1: L2" in out.stdout
    doc = json.loads(_lap(b, "b", "skills", "--json").stdout)
    (entry,) = doc["skills"]
    return entry  # type: ignore[no-any-return]


@pytest.mark.slow  # four service processes and ten CLI runs: 91 s on the loaded 2-core machine
def test_a_skill_taught_in_cell_a_is_fetched_into_cell_b_with_its_provenance(
    tmp_path: Path,
) -> None:
    t0 = time.monotonic()
    for a, b in _cells(tmp_path, ["learning"]):
        entry = _publish_and_fetch(a, b)
        prov = entry["provenance"]
        assert isinstance(prov, dict)
        assert (prov["source_cell"], prov["skill"], prov["version"], prov["release"]) == (
            "a", "eight", 2, 1)  # fmt: skip
        assert prov["session"] and prov["software"] and prov["accepted_s"]
        assert [v["version"] for v in prov["lineage"]] == [1, 2]
        assert [v["cell"] for v in entry["versions"]] == ["a", "a"]  # type: ignore[index]
        # where the releases are: the factory's library folder, not a cell's
        releases = sorted((tmp_path / "data" / "library" / "a" / "eight").iterdir())
        assert [p.name for p in releases] == ["r0001.json", "r0001.zip"]
        raw = (releases[1]).read_bytes()
        assert library.content_sha256(raw) == prov["content_sha256"]
        show = _lap(b, "b", "skills", "show", "eight")
        assert "from the library: a/eight release 1 (L2)" in show.stdout, show.stdout
        assert f"sha256 {prov['content_sha256']}" in show.stdout
        listed = _lap(b, "b", "skills")
        assert "a/eight r1" in listed.stdout
        # b has it now: another fetch of other content under that name is refused
        again = _lap(b, "b", "skills", "fetch", "eight", "--from", "a")
        assert again.returncode == 0 and "nothing changed" in again.stdout
        _teach(b)  # b re-teaches its eight (L3, L4 made here): a fetch would lose them
        clash = _lap(b, "b", "skills", "fetch", "eight", "--from", "a")
        assert clash.returncode == 1, clash.stdout
        assert "cell b has a skill 'eight' already (L4" in clash.stderr, clash.stderr
        assert "changed here since" in clash.stderr and "--replace" in clash.stderr
        # a cell cannot name the reserved cell library, and nothing crossed the cells
        bad = _lap(a, "library", "skills")
        assert bad.returncode == 1 and "skill library" in bad.stderr
        status = json.loads(_lap(a, "a", "status", "--json").stdout)
        assert ("library", "library") in {(r["cell"], r["name"]) for r in status["services"]}
    print(f"two cells, publish and fetch: {time.monotonic() - t0:.1f} s")


@pytest.mark.slow
def test_the_fetched_skill_is_produced_by_cell_b_s_executor(tmp_path: Path) -> None:
    """Cell b (learning, robot-sim, executor) produces what cell a taught: the executor
    plans the fetched L2 and cell b's robot runs it."""
    t0 = time.monotonic()
    for a, b in _cells(tmp_path, ["robot-sim", "learning", "executor"]):
        entry = _publish_and_fetch(a, b)
        assert entry["current"] == 2
        with zenoh.open(client_config([b.endpoint], env={}, cell="b")) as s:
            run = request(s, keys.PRODUCTION_COMMAND, m.ProductionCommand(skill="eight"),
                          m.ProductionReply, timeout=60)  # fmt: skip
            deadline = time.monotonic() + 240
            state = run.state
            while state in ("planning", "running") and time.monotonic() < deadline:
                time.sleep(0.5)
                st = request(s, keys.PRODUCTION_COMMAND, m.ProductionCommand(command="status"),
                             m.ProductionReply, timeout=10)  # fmt: skip
                state = st.state
        assert state == "completed", st
        assert st.skill == "eight" and st.version == 2 and st.within_limits
        assert st.cycles_done == 1
        # cell a's robot never existed, and cell b's learning did not move it
    print(f"two cells, publish, fetch, produce: {time.monotonic() - t0:.1f} s")


@pytest.mark.slow
def test_publish_and_fetch_under_lap_up_secure(tmp_path: Path) -> None:
    """The same with ``lap up --secure``: each service logs in as its role of its cell,
    the library as ``library``; the operators use the CLI with their own credentials, and
    the library's replies reach the learning services through the access control."""
    t0 = time.monotonic()
    for a, b in _cells(tmp_path, ["learning"], secure=True):
        entry = _publish_and_fetch(a, b)
        prov = entry["provenance"]
        assert isinstance(prov, dict) and prov["source_cell"] == "a"
        # b's copy goes back to the library under b's name only (its learning's grant)
        again = _lap(b, "b", "skills", "publish", "eight")
        assert again.returncode == 0 and "published b/eight release 1" in again.stdout
    print(f"two secure cells, publish and fetch: {time.monotonic() - t0:.1f} s")


def test_the_library_keys_are_per_role_and_per_cell_under_access_control(
    tmp_path: Path,
) -> None:
    """A secure router with cells a and b and the library's user: only cell a's learning
    service may publish under a/, any cell's learning service may fetch, the operator may
    list, robot-sim may do none of it, and only the library user may serve."""
    security.init_secrets(tmp_path / "secrets", (security.LIBRARY_ROLE,))
    with lg.secure_router(tmp_path, cells=("a", "b")) as r:

        def session(role: str, cell: str) -> zenoh.Session:
            env = (
                r.env(role, cell)
                if role != security.LIBRARY_ROLE
                else {
                    "LAP_ZENOH_USER": "library",
                    "LAP_ZENOH_PASSWORD_FILE": str(tmp_path / "secrets" / "library.password"),
                }
            )
            return zenoh.open(client_config([r.endpoint], env=env, cell=keys.LIBRARY))

        def serve(query: zenoh.Query) -> None:
            with query:
                query.reply(query.key_expr, m.encode(m.LibraryReply(message="ok")))

        def answered(s: zenoh.Session, key: str) -> int:
            return sum(x.ok is not None for x in s.get(key, payload=b"{}", timeout=2.0))

        with (
            session(security.LIBRARY_ROLE, "default") as lib,
            session("learning", "a") as learn_a,
            session("learning", "b") as learn_b,
            session("operator", "a") as op_a,
            session("robot-sim", "b") as robot_b,
            session("operator", "b") as fake_library,
        ):
            ents = [lib.declare_queryable(k, serve) for k in (
                keys.LIBRARY_PUBLISH_ALL, keys.LIBRARY_SKILLS_ALL, keys.LIBRARY_INDEX)]  # fmt: skip
            # an operator posing as the library: its queryable is dropped by the router
            ents.append(fake_library.declare_queryable(keys.LIBRARY_PUBLISH_ALL, serve))
            time.sleep(0.5)
            try:
                pub_a = keys.library_publish("a", "eight")
                assert answered(learn_a, pub_a) == 1  # its own cell, from the real library
                assert answered(learn_b, pub_a) == 0  # b publishing under a's name: denied
                assert answered(learn_b, keys.library_publish("b", "eight")) == 1
                assert answered(op_a, pub_a) == 0  # the operator publishes through learning
                assert answered(robot_b, keys.library_skill("a", "eight")) == 0
                assert answered(learn_b, keys.library_skill("a", "eight")) == 1
                assert answered(op_a, keys.LIBRARY_INDEX) == 1
                assert answered(robot_b, keys.LIBRARY_INDEX) == 0
            finally:
                for e in ents:
                    e.undeclare()  # type: ignore[no-untyped-call]
