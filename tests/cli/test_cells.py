"""Issue 16, item 1: cells. Two cells on one router and one machine, at once: each hears
only itself (its robot's state, its robot's answers, its services' status), ``lap
status`` lists both, their files do not mix, and the access control keeps each cell's
roles to their own cell's keys."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from lap_common.bus import keys, security
from lap_common.bus import messages as m
from lap_common.bus.runtime import request
from lap_common.bus.zenoh_config import ALL_CELLS, ConfigError, client_config
from lap_common.tools.reliability import logins as lg
from lap_common.tools.supervisor import Up, clean_env, free_port, lap_up_process
from tests.bus.examples import examples

REPO = Path(__file__).resolve().parents[2]


def _env() -> dict[str, str]:
    return {**clean_env(), "PYTHONPATH": str(REPO), "LAP_SESSION": "", "LAP_CELL": ""}


def _lap(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "lap_common.tools.cli", *args],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


@pytest.fixture(scope="module")
def two_cells(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Up, Up]]:
    """``lap up --cell a`` (starts the router) and ``lap up --cell b`` (joins it), robot-sim
    only, both on one port, one data directory."""
    tmp = tmp_path_factory.mktemp("cells")
    port = free_port()
    only = ["--only", "robot-sim"]
    data = tmp / "data"
    with (
        lap_up_process(tmp / "a", port=port, env=_env(), services=["robot-sim"], args=only,
                       cell="a", data_root=data) as a,
        lap_up_process(tmp / "b", port=port, env=_env(), services=["robot-sim"], args=only,
                       cell="b", data_root=data) as b,
    ):  # fmt: skip
        yield a, b


def _state() -> m.RobotState:
    """A valid RobotState (the examples the message tests use)."""
    state = examples()[m.RobotState]
    assert isinstance(state, m.RobotState)
    return state


def _session(up: Up, cell: str | None) -> zenoh.Session:
    return zenoh.open(client_config([up.endpoint], env={}, cell=cell))


def test_two_cells_share_a_router_and_neither_hears_the_other(two_cells: tuple[Up, Up]) -> None:
    a, b = two_cells
    assert "(joined the router there)" in b.log_file.read_text()
    with _session(a, "a") as sa, _session(b, "b") as sb, _session(a, ALL_CELLS) as watch:
        # each cell's status query reaches its own robot-sim only
        info_a = request(sa, keys.status("robot-sim"), m.StatusRequest(), m.StatusInfo)
        info_b = request(sb, keys.status("robot-sim"), m.StatusRequest(), m.StatusInfo)
        assert info_a.pid != info_b.pid
        for s, pid in ((sa, info_a.pid), (sb, info_b.pid)):
            replies = [
                r.ok for r in s.get(keys.STATUS_ALL, payload=m.encode(m.StatusRequest()),
                                    timeout=2.0) if r.ok is not None
            ]  # fmt: skip
            pids = [m.decode(m.StatusInfo, r.payload.to_bytes()).pid for r in replies]
            assert pid in pids and (info_a.pid in pids) != (info_b.pid in pids), pids
        # a stop in cell a is answered by a's robot alone (before cells: by both)
        stops = [r for r in sa.get(keys.ROBOT_STOP, payload=m.encode(m.StopRequest()),
                                   timeout=2.0) if r.ok is not None]  # fmt: skip
        assert len(stops) == 1
        # each cell's state stream reaches its own subscribers; the wire keys say the cell
        seen: dict[str, set[str]] = {"a": set(), "b": set(), "watch": set()}
        lock = threading.Lock()

        def on(who: str) -> zenoh.handlers.Callback:  # type: ignore[name-defined]
            def cb(sample: zenoh.Sample) -> None:
                with lock:
                    seen[who].add(str(sample.key_expr))

            return cb  # type: ignore[return-value]

        subs = [
            sa.declare_subscriber(keys.ROBOT_STATE, on("a")),
            sb.declare_subscriber(keys.ROBOT_STATE, on("b")),
            watch.declare_subscriber(keys.in_cell(keys.ROBOT_STATE, "*"), on("watch")),
        ]
        try:
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and len(seen["watch"]) < 2:
                time.sleep(0.05)
        finally:
            for sub in subs:
                sub.undeclare()  # type: ignore[no-untyped-call]
    assert seen["watch"] == {"lap/a/robot/state", "lap/b/robot/state"}
    assert seen["a"] == seen["b"] == {keys.ROBOT_STATE}  # relative: the namespace's


def test_lap_status_lists_every_cell_or_one(two_cells: tuple[Up, Up]) -> None:
    a, b = two_cells
    out = _lap("status", "--json", "--connect", a.endpoint)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["cells"] == ["a", "b"]
    rows = {(r["cell"], r["name"]): r for r in doc["services"]}
    assert set(rows) == {("a", "router"), ("a", "robot-sim"), ("b", "robot-sim")}
    assert all(r["status"] == "ok" for r in rows.values())
    only_b = json.loads(_lap("status", "--json", "--cell", "b", "--connect", b.endpoint).stdout)
    assert {(r["cell"], r["name"]) for r in only_b["services"]} == {("b", "robot-sim")}
    table = _lap("status", "--connect", a.endpoint).stdout
    assert "cells: a, b" in table and "CELL" in table
    bad = _lap("status", "--cell", "a/b", "--connect", a.endpoint)
    assert bad.returncode == 1 and "not a valid cell name" in bad.stderr


def test_cells_keep_their_recordings_and_data_apart(two_cells: tuple[Up, Up]) -> None:
    a, b = two_cells
    assert a.recordings_dir.name == "a" and b.recordings_dir.name == "b"
    for up in two_cells:
        sessions = [p for p in up.recordings_dir.iterdir() if p.is_dir()]
        assert len(sessions) == 1 and (sessions[0] / "robot-sim.rrd").is_file(), sessions
        assert up.data_dir == up.data_dir.parent / up.cell
        assert up.data_dir.is_dir()
    for line in b.log_file.read_text().splitlines():
        if line.startswith("recordings "):
            assert Path(line.split(" ", 1)[1]).parent == b.recordings_dir


def test_a_bad_cell_name_is_refused_naming_it(tmp_path: Path) -> None:
    for bad in ("a/b", "*", "", "x$y"):
        out = _lap("up", "--port", str(free_port()), "--cell", bad)
        assert out.returncode == 1 and "not a valid cell name" in out.stderr, (bad, out.stderr)
    with pytest.raises(ConfigError, match="LAP_CELL: cell 'a#' is not a valid cell name"):
        client_config(env={"LAP_CELL": "a#"})
    env = {**_env(), "LAP_CELL": "no/slash"}
    out = subprocess.run(
        [sys.executable, "-m", "lap_common.tools.cli", "demo", "--trials", "1",
         "--out", str(tmp_path)],
        env=env, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert out.returncode == 1 and "not a valid cell name" in out.stderr, out.stderr


def test_the_access_control_is_per_cell(tmp_path: Path) -> None:
    """The operator of cell b cannot command cell default, nor its robot, nor see it; a
    cell without users in the router's dictionary cannot log in."""
    with lg.secure_router(tmp_path, cells=("b",)) as r:

        def session(role: str, cell: str, ns: str | None = None) -> zenoh.Session:
            env = r.env(role, cell)
            assert env["LAP_ZENOH_USER"] == security.user_name(role, cell)
            return zenoh.open(client_config([r.endpoint], env=env, cell=ns or cell))

        def serve(query: zenoh.Query) -> None:
            with query:
                query.reply(query.key_expr, m.encode(examples()[m.StopReply]))

        def stop(s: zenoh.Session, key: str) -> int:
            payload = m.encode(m.StopRequest())
            return sum(r.ok is not None for r in s.get(key, payload=payload, timeout=2.0))

        got: dict[str, list[str]] = {"default": [], "b": []}
        with (
            session("robot-sim", "default") as robot,
            session("robot-sim", "b") as robot_b,
            session("robot-sim", "b", ALL_CELLS) as robot_b_whole,
            session("operator", "b") as op_b,
            session("operator", "b", ALL_CELLS) as op_b_whole,
            session("operator", "default") as op,
        ):
            ents = [
                robot.declare_queryable(keys.ROBOT_STOP, serve),
                robot_b.declare_queryable(keys.ROBOT_STOP, serve),
                op.declare_subscriber(keys.ROBOT_STATE, lambda s: got["default"].append("x")),
                op_b.declare_subscriber(keys.ROBOT_STATE, lambda s: got["b"].append("x")),
            ]
            time.sleep(0.5)
            try:
                assert stop(op_b, keys.ROBOT_STOP) == 1  # its own cell's robot
                assert stop(op, keys.ROBOT_STOP) == 1
                # cell b's operator, naming cell default's key outright: denied
                assert stop(op_b_whole, keys.in_cell(keys.ROBOT_STOP, "default")) == 0
                assert stop(op_b_whole, keys.in_cell(keys.ROBOT_STOP, "b")) == 1
                # cell b's robot-sim cannot publish robot state into cell default
                state = m.encode(_state())
                robot_b_whole.put(keys.in_cell(keys.ROBOT_STATE, "default"), state)
                robot_b_whole.put(keys.in_cell(keys.ROBOT_STATE, "b"), state)
                time.sleep(0.5)
            finally:
                for e in ents:
                    e.undeclare()  # type: ignore[no-untyped-call]
        assert got == {"default": [], "b": ["x"]}, got
        # a cell the router has no users for cannot log in, and is told so
        security.init_secrets(tmp_path / "secrets", cell="c")  # after the router started
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config([r.endpoint], env=r.env("operator", "c"), cell="c"))
        out = subprocess.run(
            [sys.executable, "-m", "lap_common.tools.cli", "status", "--connect", r.endpoint],
            env={**_env(), **r.env("operator", "c")},
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert out.returncode == 1 and "authentication refused" in out.stderr, out.stderr
        assert "cannot reach" not in out.stderr
    assert os.stat(tmp_path / "secrets" / "operator@b.password").st_mode & 0o077 == 0


def test_one_secrets_directory_holds_every_cell_s_users(tmp_path: Path) -> None:
    """A cell's credentials are added beside the others' (never replacing them), and the
    router built from that dictionary grants each cell, and only its own keys."""
    from lap_common.bus.zenoh_config import get_json, router_config

    d = tmp_path / "secrets"
    default = security.init_secrets(d)
    before = security.read_dictionary(default.dictionary)
    a = security.init_secrets(d, cell="a")
    users = security.read_dictionary(a.dictionary)
    assert {u: p for u, p in users.items() if u in before} == before  # kept
    assert {"robot-sim@a", "operator@a"} <= set(users)
    assert a.client_env("operator")["LAP_ZENOH_USER"] == "operator@a"
    assert a.password_file("operator").name == "operator@a.password"
    assert security.dictionary_cells(users) == ("default", "a")
    assert security.parse_user("speech@a") == ("speech", "a")
    assert security.parse_user("intruder@a") is None
    acl = get_json(router_config(["tcp/127.0.0.1:1"], env={}, secure=True,
                                 dictionary_file=a.dictionary), "access_control")  # fmt: skip
    assert isinstance(acl, dict)
    subjects = {s["id"] for s in acl["subjects"]}
    assert {"operator", "operator@a", "robot-sim@a"} <= subjects
    for rule in acl["rules"]:
        user = rule["id"].split("/")[0]
        if user == security.LIBRARY_ROLE:  # the skill library's service: no cell's
            assert all(k.startswith("lap/library/") for k in rule["key_exprs"]), rule
            continue
        cell = "a" if user.endswith("@a") else "default"
        for k in rule["key_exprs"]:
            # its own cell's keys, or the library's (publishing under its own cell only)
            assert k.startswith((f"lap/{cell}/", "lap/library/")), rule
            if k.startswith("lap/library/publish/"):
                assert k == f"lap/library/publish/{cell}/*", rule


def test_lap_demo_cell_uses_that_cell_s_services_or_says_they_are_missing(
    two_cells: tuple[Up, Up], tmp_path: Path
) -> None:
    """``lap demo --cell`` never starts a private stack: cell a's robot-sim runs but not its
    other services, so the demo names them; a cell nobody runs is named likewise."""
    a, _ = two_cells
    for cell, missing in (("a", "speech, learning, executor"),
                          ("nobody", "robot-sim, speech, learning, executor")):  # fmt: skip
        out = subprocess.run(
            [sys.executable, "-m", "lap_common.tools.cli", "demo", "--cell", cell,
             "--trials", "1", "--out", str(tmp_path), "--wait", "2"],
            env={**_env(), "LAP_ZENOH_CONNECT": a.endpoint},
            capture_output=True, text=True, timeout=120, check=False,
        )  # fmt: skip
        assert out.returncode == 1, out.stderr
        # it waited (--wait) for them, then named each that never answered
        assert f"the services on {a.endpoint} did not all answer within 2 s" in out.stderr
        for name in missing.split(", "):
            assert f"{name}: " in out.stderr, (name, out.stderr)
        assert "robot-sim: " not in out.stderr or cell == "nobody", out.stderr
        assert f"lap up --cell {cell}" in out.stderr
