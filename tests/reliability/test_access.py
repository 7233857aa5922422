"""Access control on the backbone: real Zenoh sessions against a real secured ``lap router``.

The router runs as a process (``lap router --secure``) on a free 127.0.0.1 port with
credentials generated into a temporary directory. Every role gets two sessions, one that
acts (puts, queries) and one that watches (subscribes, serves, holds tokens): a session's
own subscribers and queryables see its own traffic locally, without the router, so the
two sides of every check are different sessions. The expected outcome of each flow is
what :data:`lap_common.bus.security.GRANTS` says; ``test_policy_is_the_issue_s`` pins the
policy itself to the issue's words.
"""

from __future__ import annotations

import contextlib
import json
import os
import pwd
import shutil
import stat
import subprocess
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from lap_common.bus import keys, security
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, request
from lap_common.bus.security import OPERATOR, ROLES, Secrets
from lap_common.bus.zenoh_config import ConfigError, client_config, endpoint, router_config
from lap_common.tools.demo.stack import DEMO_MAX_RATE
from lap_common.tools.supervisor import (
    free_port,
    lap_command,
    service_users_possible,
    spawn,
    stop,
    wait_for_port,
)

#: Time for declarations to reach the router and the other sessions, s.
SETTLE_S = 0.5
#: A refused session gives up after this (instead of the builder's 3 s), ms.
REFUSE_TIMEOUT_MS = 500


@pytest.fixture(scope="module", autouse=True)
def _no_outer_settings() -> Iterator[None]:
    """LAP_* / ZENOH_* of the outer shell reach neither this process nor its children."""
    with pytest.MonkeyPatch.context() as mp:
        for name in list(os.environ):
            if name.startswith(("LAP_", "ZENOH_")):
                mp.delenv(name)
        yield


@pytest.fixture(scope="module")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> Secrets:
    return security.init_secrets(tmp_path_factory.mktemp("access") / "secrets")


@dataclass
class SecureRouter:
    endpoint: str
    secrets: Secrets
    proc: subprocess.Popen[bytes]

    def session(self, role: str) -> zenoh.Session:
        """A session authenticated as ``role`` (from its password file, as services do)."""
        return zenoh.open(client_config([self.endpoint], env=self.secrets.client_env(role)))


@pytest.fixture(scope="module")
def secure_router(
    secrets: Secrets, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[SecureRouter]:
    """``lap router --secure`` on a free port, stopped at the end whatever happens."""
    port = free_port()
    ep = endpoint(port)
    log = tmp_path_factory.mktemp("router-log") / "router.log"
    argv = lap_command(
        "router", "--listen", ep, "--secure", "--dictionary", str(secrets.dictionary)
    )
    proc = spawn(argv, log_file=log)
    try:
        wait_for_port(port, proc=proc)
        r = SecureRouter(ep, secrets, proc)
        _wait_for_token(r, keys.alive("router"))
        yield r
    finally:
        stop(proc)


def _wait_for_token(r: SecureRouter, token: str, timeout: float = 15.0) -> None:
    with r.session(OPERATOR) as s:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(x.ok is not None for x in s.liveliness().get(token, timeout=0.5)):
                return
            time.sleep(0.05)
    raise TimeoutError(f"no {token} after {timeout} s")


@dataclass
class RoleSessions:
    actor: zenoh.Session
    watcher: zenoh.Session


@pytest.fixture(scope="module")
def sessions(secure_router: SecureRouter) -> Iterator[dict[str, RoleSessions]]:
    opened: dict[str, RoleSessions] = {}
    try:
        for role in ROLES:
            opened[role] = RoleSessions(secure_router.session(role), secure_router.session(role))
        yield opened
    finally:
        for rs in opened.values():
            rs.actor.close()  # type: ignore[no-untyped-call]
            rs.watcher.close()  # type: ignore[no-untyped-call]


def _grants(kind: str) -> list[security.Grant]:
    """The grants of a cell's keys (the skill library's, in lap/library, are tested by
    tests/cli/test_library_cells.py with sessions in that space)."""
    return [g for g in security.GRANTS if g.spec.kind == kind and g.spec.space == "cell"]


def _concrete(pattern: str, name: str = "t1") -> str:
    return pattern.replace("*", name)


def _who(names: tuple[str, ...], key_owner: str | None = None) -> set[str]:
    """The roles a grant's ``starts``/``takes`` names, for a concrete key of ``key_owner``."""
    if security.EVERYONE in names:
        return set(ROLES)
    out = {n for n in names if n != security.SELF}
    if security.SELF in names and key_owner is not None:
        out.add(key_owner)
    return out


# ------------------------------------------------------------------ authentication


def _refused_config(ep: str, env: dict[str, str]) -> zenoh.Config:
    cfg = client_config([ep], env=env)
    cfg.insert_json5("connect/timeout_ms", str(REFUSE_TIMEOUT_MS))
    return cfg


@pytest.mark.parametrize(
    "env",
    [
        pytest.param({}, id="no-credentials"),
        pytest.param({"LAP_ZENOH_USER": OPERATOR, "LAP_ZENOH_PASSWORD": "wrong"}, id="wrong"),
        pytest.param({"LAP_ZENOH_USER": "mallory", "LAP_ZENOH_PASSWORD": "x"}, id="unknown-user"),
    ],
)
def test_a_session_without_valid_credentials_is_refused(
    secure_router: SecureRouter, env: dict[str, str]
) -> None:
    with pytest.raises(zenoh.ZError):
        zenoh.open(_refused_config(secure_router.endpoint, env))


def test_another_role_s_password_is_refused(secure_router: SecureRouter, secrets: Secrets) -> None:
    operator_pw = security.read_secret(secrets.password_file(OPERATOR))
    env = {"LAP_ZENOH_USER": "robot-sim", "LAP_ZENOH_PASSWORD": operator_pw}
    with pytest.raises(zenoh.ZError):
        zenoh.open(_refused_config(secure_router.endpoint, env))


def test_every_role_authenticates(sessions: dict[str, RoleSessions]) -> None:
    assert set(sessions) == set(ROLES)


# ------------------------------------------------------------------ pub/sub, both directions


def test_streams_reach_only_the_granted_subscribers(sessions: dict[str, RoleSessions]) -> None:
    """Every role publishes on every stream; every role subscribes to every stream.

    A put passes only from a role that ``starts`` the stream (ingress) to one that
    ``takes`` it (egress); declared publishers, as the services use.
    """
    streams = {g.pattern: g for g in _grants("pubsub")}
    got: dict[tuple[str, str], set[str]] = defaultdict(set)
    lock = threading.Lock()
    subs, pubs = [], []
    try:
        for pattern in streams:
            key = _concrete(pattern)
            for role, rs in sessions.items():

                def on(sample: zenoh.Sample, role: str = role, key: str = key) -> None:
                    with lock:
                        got[(role, key)].add(sample.payload.to_bytes().decode())

                subs.append(rs.watcher.declare_subscriber(key, on))
        time.sleep(SETTLE_S)
        for pattern in streams:
            for role, rs in sessions.items():
                pubs.append((rs.actor.declare_publisher(_concrete(pattern)), role))
        time.sleep(SETTLE_S)  # a declared publisher sends only once it knows a subscriber
        for pub, role in pubs:
            pub.put(role.encode())
        time.sleep(SETTLE_S)
    finally:
        for pub, _ in pubs:
            pub.undeclare()  # type: ignore[no-untyped-call]
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
    wrong = []
    for pattern, g in streams.items():
        key = _concrete(pattern)
        senders = _who(g.starts)
        for role in ROLES:
            receives = role in _who(g.takes) or role in security.WATCHERS
            expected = senders if receives else set()
            if got[(role, key)] != expected:
                wrong.append(f"{role} subscribed to {key}: got {sorted(got[(role, key)])}, "
                             f"expected {sorted(expected)}")  # fmt: skip
    assert not wrong, "\n".join(wrong)


def test_session_put_is_checked_like_a_publisher(sessions: dict[str, RoleSessions]) -> None:
    """``session.put`` (robot-sim's execution results) passes or not by the same rules."""
    got: list[str] = []
    key = keys.robot_execution("t2")
    sub = sessions["learning"].watcher.declare_subscriber(
        key, lambda s: got.append(s.payload.to_bytes().decode())
    )
    try:
        time.sleep(SETTLE_S)
        for role in ("robot-sim", OPERATOR, "executor"):
            sessions[role].actor.put(key, role.encode())
        time.sleep(SETTLE_S)
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
    assert got == ["robot-sim"]


# ------------------------------------------------------------------ queries, both directions


def _queries() -> list[tuple[str, set[str], set[str]]]:
    """(concrete key, roles that may query it, roles whose queryable answers it)."""
    out = []
    for g in _grants("query"):
        if security.SELF in g.takes:
            for owner in ROLES:
                out.append((_concrete(g.pattern, owner), _who(g.starts, owner), {owner}))
        else:
            out.append((_concrete(g.pattern), _who(g.starts), _who(g.takes)))
    return out


@contextlib.contextmanager
def _everyone_serves(sessions: dict[str, RoleSessions], key_exprs: list[str]) -> Iterator[None]:
    """Every role's watcher serves every key, answering its role name ("err" → an error).

    Like the runtime, a queryable replies on the key it serves (not the query's, which
    may be a wildcard).
    """
    qas = []

    def handler(role: str, key: str):  # type: ignore[no-untyped-def]
        def on(q: zenoh.Query) -> None:
            with q:
                if q.payload is not None and q.payload.to_bytes() == b"err":
                    q.reply_err(f"error from {role}".encode())
                else:
                    q.reply(key, role.encode())

        return on

    try:
        for key in key_exprs:
            for role, rs in sessions.items():
                qas.append(rs.watcher.declare_queryable(key, handler(role, key)))
        time.sleep(SETTLE_S)
        yield
    finally:
        for qa in qas:
            qa.undeclare()  # type: ignore[no-untyped-call]


def _ask(
    session: zenoh.Session, key: str, payload: bytes | None = None
) -> tuple[set[str], set[str]]:
    ok, err = set(), set()
    for r in session.get(key, payload=payload, target=zenoh.QueryTarget.ALL, timeout=3.0):
        if r.ok is not None:
            ok.add(r.ok.payload.to_bytes().decode())
        elif r.err is not None:
            err.add(r.err.payload.to_bytes().decode())
    return ok, err


def test_queries_reach_only_the_granted_queryables(sessions: dict[str, RoleSessions]) -> None:
    """Every role serves every command and status key; every role queries every one.

    A query passes only from a role that may send it (ingress) to the role that serves
    the key (the queryable's declaration, egress), and the reply back.
    """
    table = _queries()
    wrong = []
    with _everyone_serves(sessions, [key for key, _, _ in table]):
        for key, queriers, servers in table:
            for role, rs in sessions.items():
                ok, _ = _ask(rs.actor, key)
                expected = servers if role in queriers else set()
                if ok != expected:
                    wrong.append(f"{role} queried {key}: answered by {sorted(ok)}, "
                                 f"expected {sorted(expected)}")  # fmt: skip
    assert not wrong, "\n".join(wrong)


def test_error_replies_pass_and_status_wildcards_reach_each_service_s_own(
    sessions: dict[str, RoleSessions],
) -> None:
    status = [keys.status(role) for role in ROLES]
    with _everyone_serves(sessions, [keys.LEARNING_COMMAND, *status]):
        op = sessions[OPERATOR].actor
        # a rejected command reaches the operator as an error reply (the runtime's ErrorReply)
        assert _ask(op, keys.LEARNING_COMMAND, b"err") == (set(), {"error from learning"})
        # lap status asks lap/<cell>/status/*: each service answers for itself, nobody for another
        replies = {
            (str(r.ok.key_expr), r.ok.payload.to_bytes().decode())
            for r in op.get(keys.STATUS_ALL, target=zenoh.QueryTarget.ALL, timeout=3.0)
            if r.ok is not None
        }
        router = {r for r in replies if r[0] == keys.status("router")}
        assert len(router) == 1  # the router's own (local) status queryable
        assert replies - router == {(keys.status(role), role) for role in ROLES}
        # ... and only the operator may ask
        assert _ask(sessions["speech"].actor, keys.STATUS_ALL) == (set(), set())


def test_a_denied_query_returns_at_once(sessions: dict[str, RoleSessions]) -> None:
    with _everyone_serves(sessions, [keys.ROBOT_EXECUTE]):
        t0 = time.monotonic()
        assert _ask(sessions[OPERATOR].actor, keys.ROBOT_EXECUTE) == (set(), set())
        assert time.monotonic() - t0 < 1.0  # no timeout: the router answers "nothing"


# ------------------------------------------------------------------ liveliness


def _alive(session: zenoh.Session) -> set[str]:
    return {
        str(r.ok.key_expr)
        for r in session.liveliness().get(keys.ALIVE_ALL, timeout=2.0)
        if r.ok is not None
    }


def test_each_role_holds_only_its_own_token_and_everyone_sees_them(
    sessions: dict[str, RoleSessions],
) -> None:
    tokens = []
    seen: list[str] = []
    watch = (
        sessions[OPERATOR]
        .actor.liveliness()
        .declare_subscriber(keys.ALIVE_ALL, lambda s: seen.append(str(s.key_expr)), history=True)
    )
    try:
        # impostors: every role claims to be every other one
        for role, rs in sessions.items():
            for name in ROLES:
                if name != role:
                    tokens.append(rs.watcher.liveliness().declare_token(keys.alive(name)))
        time.sleep(SETTLE_S)
        router_only = {keys.alive("router")}
        assert _alive(sessions[OPERATOR].actor) == router_only
        assert set(seen) <= router_only
        for role, rs in sessions.items():
            tokens.append(rs.watcher.liveliness().declare_token(keys.alive(role)))
        time.sleep(SETTLE_S)
        expected = {keys.alive(name) for name in (*ROLES, "router")}
        for role, rs in sessions.items():
            assert _alive(rs.actor) == expected, role
        assert set(seen) == expected
    finally:
        watch.undeclare()  # type: ignore[no-untyped-call]
        for t in tokens:
            t.undeclare()  # type: ignore[no-untyped-call]


# ------------------------------------------------------------------ the policy itself


@pytest.mark.parametrize("cell", ["default", "cell-a"])
def test_policy_is_the_issue_s(cell: str) -> None:
    """The issue's access-control rules, stated independently of GRANTS; in every cell the
    same, on that cell's keys only (issue 16)."""
    caps = {role: _relative(security.capabilities(role, cell), cell) for role in ROLES}
    publishes = {
        k: {r for r, c in caps.items() if k in c.publish}
        for k in (
            keys.ROBOT_STATE,
            keys.ROBOT_EXECUTION_ALL,
            keys.SPEECH_COMMAND,
            keys.LEARNING_EVENT,
        )
    }
    assert publishes == {
        keys.ROBOT_STATE: {"robot-sim"},
        keys.ROBOT_EXECUTION_ALL: {"robot-sim"},
        keys.SPEECH_COMMAND: {"speech"},
        keys.LEARNING_EVENT: {"learning"},
    }  # fmt: skip
    for command in (keys.ROBOT_EXECUTE, keys.ROBOT_MODE, keys.ROBOT_RECORD):
        assert {r for r, c in caps.items() if command in c.query} == {"learning", "executor"}
    assert all(keys.ROBOT_STOP in c.query for c in caps.values())  # safety: anyone
    serves = {
        keys.ROBOT_EXECUTE: "robot-sim",
        keys.OPERATOR_SCRIPT: "robot-sim",
        keys.LEARNING_COMMAND: "learning",
        keys.PRODUCTION_COMMAND: "executor",
    }
    for key, server in serves.items():
        assert {r for r, c in caps.items() if key in c.serve} == {server}, key
    op = caps[OPERATOR]
    assert set(op.query) == {
        keys.LEARNING_COMMAND,
        keys.PRODUCTION_COMMAND,
        keys.ROBOT_STOP,
        keys.OPERATOR_SCRIPT,
        keys.STATUS_ALL,
    }
    assert op.subscribe == ("**",)
    assert set(op.publish) == {keys.AUDIO_ALL, keys.OPERATOR_WRENCH}
    for role, c in caps.items():
        assert keys.alive(role) in c.tokens and keys.status(role) in c.serve
        assert c.observe == (keys.ALIVE_ALL,)
    # the skill library: a cell's learning service publishes under its own cell only and
    # fetches any cell's releases, its operator lists them, nobody else touches it
    lib = {role: _library(security.capabilities(role, cell)) for role in ROLES}
    assert lib == {
        "learning": {f"lap/library/publish/{cell}/*", "lap/library/skills/*/*",
                     "lap/library/index"},
        OPERATOR: {"lap/library/index"},
        **{r: set() for r in ("robot-sim", "speech", "executor")},
    }  # fmt: skip
    served = security.capabilities(security.LIBRARY_ROLE)
    assert set(served.serve) == {"lap/library/publish/*/*", "lap/library/skills/*/*",
                                 "lap/library/index", "lap/library/status/library"}  # fmt: skip
    assert served.tokens == ("lap/library/alive/library",) and served.publish == ()


def _relative(c: security.Capabilities, cell: str) -> security.Capabilities:
    """``c`` with its keys relative to ``cell``, asserting every one is in that cell."""
    prefix = f"lap/{cell}/"
    out = {}
    for f in ("publish", "subscribe", "query", "serve", "serve_patterns", "tokens", "observe"):
        exprs = [e for e in getattr(c, f) if not e.startswith("lap/library/")]  # _library
        assert all(e.startswith(prefix) for e in exprs), (f, exprs)
        out[f] = tuple(e.removeprefix(prefix) for e in exprs)
    return security.Capabilities(c.role, **out, cell=cell)


def _library(c: security.Capabilities) -> set[str]:
    """What ``c`` may do in the skill library's space (queries only, for a cell's role)."""
    fields = ("publish", "subscribe", "serve", "serve_patterns", "tokens", "observe")
    assert not [e for f in fields for e in getattr(c, f) if e.startswith("lap/library/")]
    return {e for e in c.query if e.startswith("lap/library/")}


def test_the_acl_document_is_default_deny_and_accepted_by_zenoh(secrets: Secrets) -> None:
    acl = security.acl_config()
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["id"]: s["usernames"] for s in acl["subjects"]} == {
        r: [r] for r in (*ROLES, security.LIBRARY_ROLE)
    }
    assert all(r["permission"] == "allow" for r in acl["rules"])
    cfg = router_config(
        ["tcp/127.0.0.1:17449"], env={}, secure=True, dictionary_file=secrets.dictionary
    )
    assert json.loads(cfg.get_json("access_control/default_permission")) == "deny"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


# ------------------------------------------------------------------ credentials on disk


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_secrets_files_are_private(secrets: Secrets) -> None:
    assert _mode(secrets.directory) == 0o700
    files = sorted(secrets.directory.iterdir())
    assert {f.name for f in files} == {"users.txt", *(f"{r}.password" for r in ROLES)}
    for f in files:
        assert _mode(f) == 0o600, f
    users = security.read_dictionary(secrets.dictionary)
    assert set(users) == set(ROLES)
    assert len(set(users.values())) == len(ROLES)  # one random password each
    assert all(len(pw) >= 40 for pw in users.values())


def test_init_keeps_passwords_and_rotates_on_request(tmp_path: Path) -> None:
    d = tmp_path / "s"
    first = security.read_dictionary(security.init_secrets(d).dictionary)
    assert security.read_dictionary(security.init_secrets(d).dictionary) == first
    (d / "speech.password").unlink()
    again = security.read_dictionary(security.init_secrets(d).dictionary)
    assert again["speech"] != first["speech"] and again["operator"] == first["operator"]
    rotated = security.read_dictionary(security.init_secrets(d, rotate=True).dictionary)
    assert not set(rotated.values()) & set(again.values())


def test_open_secrets_are_refused(tmp_path: Path) -> None:
    s = security.init_secrets(tmp_path / "s")
    pw = s.password_file(OPERATOR)
    pw.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        client_config(["tcp/127.0.0.1:7447"], env=s.client_env(OPERATOR))
    pw.chmod(0o600)
    s.dictionary.chmod(0o640)
    with pytest.raises(ConfigError, match=r"users\.txt is accessible by group or others"):
        router_config(env={}, secure=True, dictionary_file=s.dictionary)
    s.dictionary.chmod(0o600)
    s.directory.chmod(0o755)
    with pytest.raises(security.SecretsError, match="chmod 700"):
        security.init_secrets(s.directory)
    s.directory.chmod(0o700)
    with pytest.raises(ConfigError, match="does not exist"):
        router_config(env={}, secure=True, dictionary_file=tmp_path / "missing.txt")


# ------------------------------------------------------------------ the whole stack


@pytest.fixture
def reachable_tmp() -> Iterator[Path]:
    """A temporary directory other users can enter (pytest's tmp_path is root's 0700):
    where ``lap up --secure`` as root keeps the data its service users write."""
    d = Path(tempfile.mkdtemp(prefix="lap-access-", dir="/tmp"))
    d.chmod(0o755)
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


@pytest.mark.slow
def test_lap_up_secure_runs_the_stack_and_enforces_the_policy(reachable_tmp: Path) -> None:
    """``lap up --secure``: credentials generated, every service up as its own user."""
    tmp_path = reachable_tmp
    port = free_port()
    ep = endpoint(port)
    data = tmp_path / "data"
    env = {
        "LAP_DATA_DIR": str(data),
        "LAP_RECORDINGS_DIR": str(tmp_path / "recordings"),
        "LAP_SESSION": "test-access",
        "LAP_SIM_FAST": "1",
        "LAP_SIM_MAX_RATE": str(DEMO_MAX_RATE),  # the demo trial speaks during the motion
    }
    log = tmp_path / "lap-up.log"
    # as root, one system user per service, if those users can run Python here (not when
    # it lives in root's home); test_attacks_secrets.py tests the separation itself
    why_not = service_users_possible()
    extra = [] if why_not is None else ["--same-user"]
    argv = lap_command("up", "--secure", "--port", str(port), *extra)
    proc = spawn(argv, env, log_file=log)
    try:
        wait_for_port(port, timeout=60, proc=proc)
        s = Secrets(data / "secrets")
        s.check()
        assert _mode(s.directory) == 0o700 and _mode(s.dictionary) == 0o600
        services = {"robot-sim", "speech", "learning", "executor", "router"}
        with zenoh.open(client_config([ep], env=s.client_env(OPERATOR))) as op:
            deadline = time.monotonic() + 120
            alive: set[str] = set()
            while time.monotonic() < deadline and not services <= alive:
                assert proc.poll() is None, log.read_text()
                alive = {
                    keys.last_chunk(str(r.ok.key_expr))
                    for r in op.liveliness().get(keys.ALIVE_ALL, timeout=1.0)
                    if r.ok is not None
                }
                time.sleep(0.2)
            assert services <= alive, (alive, log.read_text())
            info = request(op, keys.status("robot-sim"), m.StatusRequest(), m.StatusInfo)
            assert info.name == "robot-sim"
            # V6: no service's environment holds a password or a password file
            for name in services - {"router"}:
                st = request(op, keys.status(name), m.StatusRequest(), m.StatusInfo)
                environ = Path(f"/proc/{st.pid}/environ").read_bytes().split(b"\0")
                names = {e.split(b"=", 1)[0].decode() for e in environ if e}
                assert "LAP_ZENOH_PASSWORD" not in names, name
                assert "LAP_ZENOH_PASSWORD_FILE" not in names, name
                assert security.PASSWORD_FD_VAR in names, name
                if why_not is None:  # each its own system user
                    uid = Path(f"/proc/{st.pid}").stat().st_uid
                    assert uid == pwd.getpwnam(security.os_user(name)).pw_uid, name
            skills = request(
                op, keys.LEARNING_COMMAND, m.LearningCommand(m.ListSkillsRequest()), m.LearningReply
            )
            assert skills.skills == ()  # a fresh data directory
            # operator -> executor -> robot-sim (lap/<cell>/robot/stop) under the ACL
            halt = request(op, keys.PRODUCTION_COMMAND, m.ProductionCommand(command="halt"),
                           m.ProductionReply, timeout=10)  # fmt: skip
            assert halt.halted is False  # the robot was still
            # the operator cannot command the robot
            with pytest.raises(NoReplyError):
                request(op, keys.ROBOT_MODE, m.ModeRequest(mode=m.RobotMode.FREE_DRIVE),
                        m.ModeReply, timeout=2)  # fmt: skip
            with pytest.raises(NoReplyError):
                request(op, keys.ROBOT_EXECUTE, b"{}", m.ExecuteReply, timeout=2)
            # operator -> learning -> robot-sim (lap/<cell>/robot/mode, lap/<cell>/robot/record)
            record = m.LearningCommand(m.RecordCommand(skill="acl"))
            rec = request(op, keys.LEARNING_COMMAND, record, m.LearningReply, timeout=20)
            assert rec.state == "recording"
            robot = request(op, keys.status("robot-sim"), m.StatusRequest(), m.StatusInfo)
            assert robot.counters.get(f"{keys.ROBOT_RECORD}:handled", 0) >= 1
            abort = request(op, keys.LEARNING_COMMAND, m.LearningCommand(
                m.ActionRequest(command="abort")), m.LearningReply, timeout=20)  # fmt: skip
            assert abort.state == "idle"
            # robot state reaches learning (robot-sim -> learning through the router)
            learning = request(op, keys.status("learning"), m.StatusRequest(), m.StatusInfo)
            assert learning.counters.get(f"{keys.ROBOT_STATE}:received", 0) > 0
        # the CLI authenticates from the environment lap up printed
        out = subprocess.run(
            lap_command("status", "--json", "--connect", ep),
            env={**os.environ, **s.client_env(OPERATOR)},
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert out.returncode == 0, out.stderr
        names = {svc["name"] for svc in json.loads(out.stdout)["services"]}
        assert services - {"router"} <= names
        text = log.read_text()
        pw_file = s.client_env(OPERATOR)["LAP_ZENOH_PASSWORD_FILE"]
        assert f"export LAP_ZENOH_USER=operator LAP_ZENOH_PASSWORD_FILE={pw_file}" in text
        # the experiment itself, as the operator, against the secured services
        demo = subprocess.run(
            lap_command("demo", "--trials", "1", "--out", str(tmp_path / "demo"), "--json"),
            env={**os.environ, **s.client_env(OPERATOR), "LAP_ZENOH_CONNECT": ep},
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )
        assert demo.returncode == 0, demo.stderr[-3000:]
        with zenoh.open(client_config([ep], env=s.client_env(OPERATOR))) as op:
            robot = request(op, keys.status("robot-sim"), m.StatusRequest(), m.StatusInfo)
        assert robot.counters.get(f"{keys.OPERATOR_SCRIPT}:handled", 0) >= 3  # it ran here
        report = json.loads(demo.stdout)
        smooth = next(row for row in report["trials"] if row["splice"] == "smooth")
        assert all(c["recognised"] for c in smooth["commands"])
        assert smooth["production"]["status"] == "completed"
    finally:
        stop(proc, timeout=30)


def test_the_service_roles_are_the_services_lap_up_starts() -> None:
    from lap_common.bus.registry import SERVICES

    assert tuple(s.name for s in SERVICES) == security.SERVICE_ROLES
    assert {g.key for g in security.GRANTS} == {s.key for s in keys.KEYS}
