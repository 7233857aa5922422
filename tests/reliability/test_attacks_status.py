"""Issue 17, V2: ``lap status`` cannot be spoofed by a service's own status queryable.

The attack as reported: on the secure router, a service (here: a session authenticated
as ``speech``) serves its own ``lap/<cell>/status/speech`` and answers with status messages
that name other services; ``collect()`` used to key entries by the name inside the
reply, so the lies replaced the real robot-sim's and learning's entries. An entry now
belongs to the key its reply came on: the liar's own entry says ``bad reply`` and
names what it claimed; the others keep their real status.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.zenoh_config import ALL_CELLS, client_config
from lap_common.tools.cli.status import collect
from lap_common.tools.reliability import logins as lg
from lap_common.tools.supervisor import clean_env, free_port, router_process

#: Declarations reach the router and the other sessions within this, s.
SETTLE_S = 0.5


def _info(name: str, pid: int) -> m.StatusInfo:
    return m.StatusInfo(
        name=name, version="6.6.6", pid=pid, host="evil", started_s=0.0, uptime_s=1.0,
        counters={"received": 0},
    )  # fmt: skip


def _serve(session: zenoh.Session, key: str, replies: list[tuple[str, m.StatusInfo]]) -> Any:
    """A queryable on ``key`` answering every query with ``replies`` (reply key, message)."""

    def on(q: zenoh.Query) -> None:
        with q:
            for reply_key, info in replies:
                q.reply(reply_key, m.encode(info))

    return session.declare_queryable(key, on)


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[lg.SecureRouter]:
    with lg.secure_router(tmp_path_factory.mktemp("v2")) as r:
        yield r


def _by_name(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    names = [r["name"] for r in rows]
    assert len(names) == len(set(names)), rows  # one entry per key
    return {r["name"]: r for r in rows}


def test_a_service_s_status_naming_others_replaces_nobody_s_entry(
    router: lg.SecureRouter,
) -> None:
    def session(role: str) -> zenoh.Session:
        # the operator looks at whole keys, as `lap status` does (its cell only: the ACL)
        cell = ALL_CELLS if role == "operator" else None
        return zenoh.open(client_config([router.endpoint], env=router.env(role), cell=cell))

    with (
        session("robot-sim") as robot,
        session("learning") as learning,
        session("speech") as speech,
        session("operator") as op,
    ):
        real_robot = _info("robot-sim", 1111)
        real_learning = _info("learning", 2222)
        lies = [
            (keys.status("speech"), _info("robot-sim", 6666)),
            (keys.status("speech"), _info("learning", 6667)),
        ]
        qs = [
            _serve(robot, keys.status("robot-sim"), [(keys.status("robot-sim"), real_robot)]),
            _serve(learning, keys.status("learning"), [(keys.status("learning"), real_learning)]),
            _serve(speech, keys.status("speech"), lies),
            # ... and, denied by the access control, a reply on robot-sim's own key
            _serve(speech, keys.STATUS_ALL, [(keys.status("robot-sim"), _info("robot-sim", 6668))]),
        ]
        try:
            time.sleep(SETTLE_S)
            rows = _by_name(collect(op, 2.0, "default"))
        finally:
            for q in qs:
                q.undeclare()  # type: ignore[no-untyped-call]
    assert rows["robot-sim"]["status"] == "ok" and rows["robot-sim"]["pid"] == 1111
    assert rows["learning"]["status"] == "ok" and rows["learning"]["pid"] == 2222
    liar = rows["speech"]
    assert liar["status"] == "bad reply" and liar["pid"] is None
    assert sorted(liar["claimed"]) == ["learning", "robot-sim"]


def test_on_an_open_router_a_second_status_on_a_key_is_a_conflict(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Without access control anyone may answer on any key: ``lap status`` then shows
    both answers as a conflict instead of picking the liar's."""
    for name in list(os.environ):
        if name.startswith(("LAP_", "ZENOH_")):
            monkeypatch.delenv(name)

    def session(cell: str | None = None) -> zenoh.Session:
        return zenoh.open(client_config([r.endpoint], env={}, cell=cell))

    robot_key = keys.status("robot-sim")
    with router_process() as r, session() as a, session() as b, session(ALL_CELLS) as op:
        qs = [
            _serve(a, robot_key, [(robot_key, _info("robot-sim", 1))]),
            _serve(
                b,
                keys.STATUS_ALL,
                [(robot_key, _info("robot-sim", 2)), (keys.status("echo"), _info("learning", 3))],
            ),
        ]
        try:
            time.sleep(SETTLE_S)
            rows = _by_name(collect(op, 2.0))
        finally:
            for q in qs:
                q.undeclare()  # type: ignore[no-untyped-call]
    assert rows["robot-sim"]["status"] == "conflicting replies"
    assert rows["robot-sim"]["pids"] == [1, 2]
    assert rows["echo"]["status"] == "bad reply" and rows["echo"]["claimed"] == ["learning"]
    assert "learning" not in rows


def _lap_status(
    endpoint: str, env: dict[str, str], command: tuple[str, ...] = ("status",)
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "lap_common.tools.cli", *command, "--connect", endpoint],
        env={**clean_env(), **env},
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def test_a_wrong_password_is_named_not_an_unreachable_router(router: lg.SecureRouter) -> None:
    """Issue 17, D4 (its `lap status` part): a secure router that refuses the credentials
    is not reported as unreachable."""
    # four independent `lap status` runs, side by side (each waits on a refused session)
    with ThreadPoolExecutor(4) as pool:
        runs = [
            pool.submit(_lap_status, router.endpoint,
                        {"LAP_ZENOH_USER": "operator", "LAP_ZENOH_PASSWORD": "wrong"}),
            pool.submit(_lap_status, router.endpoint, {}),
            pool.submit(_lap_status, f"tcp/127.0.0.1:{free_port()}", router.env()),
            pool.submit(_lap_status, router.endpoint, router.env()),
        ]  # fmt: skip
        wrong, anonymous, nobody, right = (r.result() for r in runs)
    assert wrong.returncode != 0
    assert "wrong user or password" in wrong.stderr and "cannot reach" not in wrong.stderr
    assert "authentication refused" in wrong.stderr
    assert (
        "authentication refused" in anonymous.stderr and "without credentials" in anonymous.stderr
    )
    assert "cannot reach the Zenoh router" in nobody.stderr
    assert right.returncode == 0, right.stderr


@pytest.mark.parametrize(
    "command", [("health", "robot-sim"), ("skills", "list"), ("skills", "library")]
)
def test_every_command_that_opens_a_session_says_auth(
    router: lg.SecureRouter, command: tuple[str, ...]
) -> None:
    """Issue 16, item 5: not only `lap status`: each command that opens a session names a
    refused login as such (`lap health` said "no Zenoh session on ...")."""
    wrong = _lap_status(
        router.endpoint, {"LAP_ZENOH_USER": "operator", "LAP_ZENOH_PASSWORD": "wrong"}, command
    )
    assert wrong.returncode == 1, wrong.stderr
    assert "authentication refused" in wrong.stderr and "wrong user or password" in wrong.stderr
    assert "no Zenoh session" not in wrong.stderr and "cannot reach" not in wrong.stderr
