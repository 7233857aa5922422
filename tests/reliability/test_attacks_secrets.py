"""Issue 17, V6: one compromised service must not hold every role.

The report: ``lap up --secure`` ran every service as one OS user with every role's
password in one directory, so any one service could read all of them. Now each child
gets only its own password, on a pipe, and (``lap up`` as root) runs as its own system
user ``lap-<role>``. The attack here: a process started exactly as ``lap up --secure``
starts the robot-sim service tries to read every file of the secrets directory and the
environment and memory of another service's process; everything is refused, and the
password it was handed logs it in as robot-sim and nobody else.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from lap_common.bus import security
from lap_common.tools.cli.up import _secure
from lap_common.tools.reliability import logins as lg
from lap_common.tools.supervisor import Child, prepare_service_users, stop

REPO = Path(__file__).resolve().parents[2]
root_only = pytest.mark.skipif(os.geteuid() != 0, reason="separate users need root")

#: What a compromised service tries (bash: the service users may run it wherever Python
#: lives). One "ok|denied what" line per attempt.
PROBE = r"""
secrets=$1; victim=$2
echo "uid $(id -u)"; echo "gid $(id -g)"; echo "groups $(id -G)"
try() { if "$@" >/dev/null 2>&1; then echo "ok $*"; else echo "denied $*"; fi; }
try ls "$secrets"
for f in users.txt robot-sim.password speech.password learning.password executor.password \
         operator.password zenohd.json5; do try cat "$secrets/$f"; done
if [ "$victim" != 0 ]; then
  try cat "/proc/$victim/environ"
  try sh -c "exec 3</proc/$victim/mem"
  for n in 3 4 5 6 7 8 9 10 11 12 13 14 15 16; do try cat "/proc/$victim/fd/$n"; done
fi
for v in $(env | grep '^LAP_ZENOH' | cut -d= -f1); do echo "env $v"; done
echo "password $(cat <&"$LAP_ZENOH_PASSWORD_FD")"
echo "end"
[ "$victim" = 0 ] && exec sleep 60
"""


@pytest.fixture(autouse=True)
def _no_outer_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    """No LAP_* / ZENOH_* of the outer shell here or in the children (``_secure`` also
    drops credential variables from this process's environment)."""
    for name in list(os.environ):
        if name.startswith(("LAP_", "ZENOH_")):
            monkeypatch.delenv(name)


@pytest.fixture
def workdir() -> Iterator[Path]:
    """A data directory the service users can reach (pytest's tmp_path is root's 0700)."""
    d = Path(tempfile.mkdtemp(prefix="lap-v6-", dir="/tmp"))
    d.chmod(0o755)
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _probe(name: str, args: list[str]) -> Child:
    return Child(name, ["/bin/bash", "-c", PROBE, "probe", *args], {})


def _lines(child: Child) -> list[str]:
    """Start ``child`` (as lap up does) and read what it prints, up to "end"."""
    r, w = os.pipe()
    saved = os.dup(1)
    os.dup2(w, 1)  # the child inherits our stdout: point it at the pipe for the start
    try:
        child.start()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(w)
    out = []
    with os.fdopen(r, "r") as f:
        for line in f:
            if line.strip() == "end":
                break
            out.append(line.rstrip("\n"))
    return out


def _run(child: Child) -> dict[str, Any]:
    """A Python child's one JSON line."""
    lines = _lines(child)
    assert lines, f"{child.name} printed nothing"
    return dict(json.loads(lines[0]))


@root_only
def test_a_service_reads_no_other_role_s_secret(workdir: Path) -> None:
    data, recordings = workdir / "data", workdir / "recordings" / "s"
    data.mkdir()
    recordings.mkdir(parents=True)
    with lg.secure_router(data) as router:  # secrets in data/secrets, as lap up keeps them
        secrets = router.secrets
        # a shell probe: it runs even where the service users cannot read Python (here
        # it may live in root's home)
        users = prepare_service_users(["robot-sim", "speech"], data, recordings, python=False)
        victim = _probe("speech", [str(secrets.directory), "0"])
        attacker = _probe("robot-sim", [str(secrets.directory), "0"])
        _secure([victim, attacker], secrets, users, data / "home")
        try:
            seen = _lines(victim)
            assert victim.proc is not None
            attacker.argv[-1] = str(victim.proc.pid)
            got = _lines(attacker)
        finally:
            for c in (victim, attacker):
                if c.proc is not None:
                    stop(c.proc)
        robot, speech = users["robot-sim"], users["speech"]
        assert robot.name == "lap-robot-sim" and f"uid {robot.uid}" in got and robot.uid != 0
        assert f"uid {speech.uid}" in seen and speech.uid != robot.uid
        groups = next(ln for ln in got if ln.startswith("groups ")).split()[1:]
        assert "0" not in groups
        # no file of the secrets directory, not even its own; nothing of the victim
        tried = [ln for ln in got if ln.startswith(("ok ", "denied "))]
        assert len(tried) >= 10, got
        assert [ln for ln in tried if ln.startswith("ok ")] == []
        assert any("/proc/" in ln and "/fd/" in ln for ln in tried), got  # its pipe, too
        # its environment names the user and a descriptor, never a password or a file
        assert {ln for ln in got if ln.startswith("env ")} == {
            "env LAP_ZENOH_USER",
            f"env {security.PASSWORD_FD_VAR}",
        }
        # the password it was handed is robot-sim's own, and logs in as robot-sim only
        handed = next(ln for ln in got if ln.startswith("password ")).split(" ", 1)[1]
        assert handed == security.read_secret(secrets.password_file("robot-sim"))
        as_robot = {"LAP_ZENOH_USER": "robot-sim", "LAP_ZENOH_PASSWORD": handed}
        assert lg.logins(router.endpoint, as_robot, 1, timeout_s=10).succeeded == 1
        as_speech = {"LAP_ZENOH_USER": "speech", "LAP_ZENOH_PASSWORD": handed}
        assert lg.logins(router.endpoint, as_speech, 1, timeout_s=1).succeeded == 0
    assert (data / "home" / "robot-sim").stat().st_uid == robot.uid
    assert (data / "secrets").stat().st_uid == 0


HANDED = r"""
import json, os
from lap_common.bus import security as sec
env = {k: v for k, v in os.environ.items() if k.startswith("LAP_ZENOH")}
fd = os.environ[sec.PASSWORD_FD_VAR]
first, again = sec.read_password_fd(fd), sec.read_password_fd(fd)
try:
    os.fstat(int(fd))
    closed = False
except OSError:
    closed = True
print(json.dumps({"env": env, "pw": first, "again": again, "closed": closed}), flush=True)
"""


def test_the_password_comes_on_a_pipe_read_once(tmp_path: Path) -> None:
    """Whoever runs lap up: a child's environment holds no password and no password file;
    it reads its password from the pipe once, the descriptor then closed."""
    s = security.init_secrets(tmp_path / "secrets")
    child = Child("learning", [sys.executable, "-c", HANDED], {"PYTHONPATH": str(REPO)})
    _secure([child], s)
    got = _run(child)
    assert child.proc is not None and child.proc.wait(60) == 0
    assert set(got["env"]) == {"LAP_ZENOH_USER", security.PASSWORD_FD_VAR}, got["env"]
    assert got["pw"] == got["again"] == security.read_secret(s.password_file("learning"))
    assert got["closed"] is True


def test_read_password_fd_refuses_what_is_not_one_password() -> None:
    for payload, match in ((b"", "one line"), (b"a\nb\n", "one line"),
                           (b"x" * 5000, "more than")):  # fmt: skip
        r, w = os.pipe()
        os.write(w, payload)
        os.close(w)
        with pytest.raises(security.SecretsError, match=match):
            security.read_password_fd(r)
        with pytest.raises(OSError, match="Bad file descriptor"):
            os.fstat(r)  # closed after reading, whatever it held
    with pytest.raises(security.SecretsError, match="not a file descriptor number"):
        security.read_password_fd("x")
    with pytest.raises(security.SecretsError, match="not a descriptor"):
        security.read_password_fd(0)


@root_only
def test_unreachable_data_directories_are_refused_naming_the_fix(tmp_path: Path) -> None:
    from lap_common.tools.supervisor import UserSetupError

    closed = tmp_path / "closed"
    (closed / "data").mkdir(parents=True)
    closed.chmod(0o700)
    with pytest.raises(UserSetupError, match=r"not searchable by others .*chmod o\+x"):
        prepare_service_users(["speech"], closed / "data", closed / "data", python=False)
    assert not (closed / "data" / "home").exists()


def test_compose_runs_every_lap_container_as_a_non_root_user_with_only_its_secret() -> None:
    import yaml

    base = yaml.safe_load((REPO / "compose.yaml").read_text())["services"]
    secure = yaml.safe_load((REPO / "compose.secure.yaml").read_text())["services"]
    for name in base:
        if name == "zenohd":  # the router: the dictionary only, no password
            continue
        svc = secure[name]
        # the owner of the secrets files (mode 0600), never root, required
        assert svc["user"].startswith("${LAP_UID:?") and ":${LAP_GID:?" in svc["user"], name
        mounted = [v.removesuffix(":ro").rsplit(":", 1)[1] for v in svc.get("volumes", [])]
        if name == "session":  # writes the session id only: no Zenoh, so no secret at all
            assert mounted == [] and "environment" not in svc, name
            continue
        role = name if name in (*security.ROLES, security.LIBRARY_ROLE) else security.OPERATOR
        assert mounted == [f"{security.CONTAINER_SECRETS_DIR}/{role}.password"], name
