"""compose.yaml and the Dockerfile: valid, and every command a real entry point."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from lap_common.bus.registry import SERVICES
from lap_common.tools.cli import build_parser
from tests.compose.docker import ENGINE

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def compose() -> dict:  # type: ignore[type-arg]
    data = yaml.safe_load((REPO / "compose.yaml").read_text())
    assert isinstance(data, dict)
    return data


def _lap_commands() -> set[str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return set(sub.choices)  # type: ignore[arg-type]


def test_every_service_command_is_a_real_entry_point(compose: dict) -> None:  # type: ignore[type-arg]
    lap_commands = _lap_commands()
    for name, svc in compose["services"].items():
        if name == "zenohd":
            continue
        cmd = svc["command"]
        if cmd[:2] == ["python", "-m"]:
            assert importlib.util.find_spec(cmd[2]) is not None, f"{name}: no module {cmd[2]}"
            assert (REPO / cmd[2].replace(".", "/") / "__main__.py").exists(), name
        else:
            assert cmd[0] == "lap", f"{name}: {cmd}"
            assert cmd[1] in lap_commands, f"{name}: lap has no sub-command {cmd[1]!r}"


def test_compose_runs_every_service_that_lap_up_runs(compose: dict) -> None:  # type: ignore[type-arg]
    in_compose = {
        svc["command"][2]
        for svc in compose["services"].values()
        if svc.get("command", [""])[0] == "python"
    }
    assert {entry.module for entry in SERVICES} <= in_compose


def test_host_networking_and_loopback_router(compose: dict) -> None:  # type: ignore[type-arg]
    for name, svc in compose["services"].items():
        assert svc.get("network_mode") == "host", name
    router = compose["services"]["zenohd"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert router["image"].split(":")[1][0].isdigit(), "pin the zenohd tag"
    conf = (REPO / "config" / "zenoh-router.json5").read_text()
    assert "multicast: { enabled: false }" in conf
    assert '"127.0.0.1:8000"' in conf


def test_every_stack_start_gets_a_fresh_session_and_can_stream_live(
    compose: dict,  # type: ignore[type-arg]
    tmp_path: Path,
) -> None:
    """Issue 14 (6): no fixed session id; the one-shot `session` service writes a new id
    before any service starts, and the services read it; LAP_RERUN_CONNECT passes through."""
    import os

    from lap_common.bus import session as sessions

    session = compose["services"]["session"]
    assert session["restart"] == "no" and not session.get("depends_on")
    cmd = session["command"]
    assert cmd[:3] == ["lap", "session", "--write"]
    for name, svc in compose["services"].items():
        if name in ("zenohd", "session", "library"):  # the library records nothing: no session
            continue
        env = svc["environment"]
        assert env["LAP_SESSION"] == "${LAP_SESSION:-}", name  # no fixed default
        assert env["LAP_SESSION_FILE"] == cmd[3], name
        assert env["LAP_RERUN_CONNECT"] == "${LAP_RERUN_CONNECT:-}", name
        assert svc["depends_on"]["session"] == {"condition": "service_completed_successfully"}
    # two starts of the stack: `lap session --write` as compose runs it, twice; the file
    # (a volume) gives each service the id of the current start
    file = tmp_path / "SESSION"
    env = {k: v for k, v in os.environ.items() if not k.startswith("LAP_")}
    ids = []
    for _ in range(2):
        out = subprocess.run(
            [sys.executable, "-m", "lap_common.tools.cli", "session", "--write", str(file)],
            env=env, capture_output=True, text=True, check=True, cwd=REPO,
        )  # fmt: skip
        ids.append(out.stdout.strip())
        assert sessions.read_session_file(file) == ids[-1]
    assert ids[0] != ids[1]
    given = subprocess.run(
        [sys.executable, "-m", "lap_common.tools.cli", "session", "--write", str(file)],
        env={**env, "LAP_SESSION": "trial-3"}, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert given.stdout.strip() == "trial-3" == sessions.read_session_file(file)


def test_dockerfile_has_a_base_image_argument() -> None:
    text = (REPO / "Dockerfile").read_text()
    assert "ARG BASE_IMAGE=" in text
    assert "FROM ${BASE_IMAGE}" in text


@pytest.mark.skipif(not ENGINE, reason="no Docker engine with compose here")
def test_compose_config_is_accepted_by_docker() -> None:
    out = subprocess.run(
        ["docker", "compose", "-f", str(REPO / "compose.yaml"), "config", "--quiet"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, out.stderr


# ------------------------------------------------------------------ compose.secure.yaml


#: Every use of LAP_SECRETS_DIR carries the hint: compose reports whichever it meets first.
SECRETS_HINT = "${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}"


@pytest.fixture(scope="module")
def secure() -> dict:  # type: ignore[type-arg]
    data = yaml.safe_load((REPO / "compose.secure.yaml").read_text())
    assert isinstance(data, dict)
    return data


def _mounts(svc: dict) -> dict[str, str]:  # type: ignore[type-arg]
    """Short-syntax volumes as {target: "source[:ro]"}."""
    out = {}
    for v in svc.get("volumes", []):
        source, target = v.removesuffix(":ro").rsplit(":", 1)
        out[target] = source + (":ro" if v.endswith(":ro") else "")
    return out


def test_secure_override_gives_every_service_its_own_user(
    compose: dict,  # type: ignore[type-arg]
    secure: dict,  # type: ignore[type-arg]
) -> None:
    from lap_common.bus.security import CONTAINER_SECRETS_DIR, LIBRARY_ROLE, OPERATOR, ROLES

    for name in compose["services"]:
        if name == "zenohd":
            continue
        svc = secure["services"][name]
        if name == "session":  # no Zenoh: a non-root user, no secret
            assert set(svc) == {"user"}
            continue
        role = name if name in (*ROLES, LIBRARY_ROLE) else OPERATOR
        pw = f"{CONTAINER_SECRETS_DIR}/{role}.password"
        assert svc["environment"] == {"LAP_ZENOH_USER": role, "LAP_ZENOH_PASSWORD_FILE": pw}
        # only its own password file, read-only, from the host's secrets directory
        assert _mounts(svc) == {pw: f"{SECRETS_HINT}/{role}.password:ro"}, name
    assert set(secure["services"]) <= set(compose["services"])


def test_secure_zenohd_reads_the_generated_config_without_rest(
    secure: dict,  # type: ignore[type-arg]
) -> None:
    from lap_common.bus.security import CONTAINER_SECRETS_DIR, DICTIONARY_FILE, ZENOHD_CONFIG_FILE

    router = secure["services"]["zenohd"]
    conf = f"{CONTAINER_SECRETS_DIR}/{ZENOHD_CONFIG_FILE}"
    assert router["command"] == ["-c", conf, "--rest-http-port", "none"]
    mounts = _mounts(router)
    assert set(mounts) == {conf, f"{CONTAINER_SECRETS_DIR}/{DICTIONARY_FILE}"}  # no passwords
    assert all(src.startswith(SECRETS_HINT) and src.endswith(":ro")
               for src in mounts.values())  # fmt: skip


def test_secure_init_writes_what_compose_mounts(
    tmp_path: Path,
    secure: dict,  # type: ignore[type-arg]
) -> None:
    """``lap secure init --out DIR --library``: the files compose.secure.yaml mounts, private."""
    import json
    import stat

    import zenoh

    from lap_common.bus.security import CONTAINER_SECRETS_DIR
    from lap_common.tools.cli import main

    out = tmp_path / "secrets"
    assert main(["secure", "init", "--out", str(out), "--library"]) == 0
    mounted = {
        src.split("}/", 1)[1].removesuffix(":ro")
        for svc in secure["services"].values()
        for src in _mounts(svc).values()
    }
    assert mounted == {p.name for p in out.iterdir()}
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in out.iterdir())
    cfg = zenoh.Config.from_json5((out / "zenohd.json5").read_text())  # zenohd's parser

    def get(key: str) -> object:
        return json.loads(cfg.get_json(key))

    assert get("mode") == "router"
    assert get("listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get("scouting/multicast/enabled") is False
    assert get("access_control/enabled") is True
    assert get("access_control/default_permission") == "deny"
    assert get("transport/auth/usrpwd/dictionary_file") == f"{CONTAINER_SECRETS_DIR}/users.txt"
    assert "rest" not in (get("plugins") or {})


def test_credentials_are_never_in_the_image_or_the_repository() -> None:
    dockerignore = (REPO / ".dockerignore").read_text().split()
    gitignore = (REPO / ".gitignore").read_text().split()
    assert "secrets" in dockerignore and "**/*.password" in dockerignore and "data" in dockerignore
    assert "/secrets/" in gitignore and "*.password" in gitignore and "/data/" in gitignore
    copies = [ln for ln in (REPO / "Dockerfile").read_text().splitlines() if ln.startswith("COPY")]
    assert not [ln for ln in copies if "secrets" in ln or "password" in ln or " data" in ln]


@pytest.mark.skipif(not ENGINE, reason="no Docker engine with compose here")
def test_secure_override_is_accepted_by_docker(tmp_path: Path) -> None:
    import os

    from lap_common.tools.cli import main

    assert main(["secure", "init", "--out", str(tmp_path)]) == 0
    files = ["-f", str(REPO / "compose.yaml"), "-f", str(REPO / "compose.secure.yaml")]
    out = subprocess.run(
        ["docker", "compose", *files, "config", "--quiet"],
        env={
            **os.environ,
            "LAP_SECRETS_DIR": str(tmp_path),
            "LAP_UID": str(os.getuid()),
            "LAP_GID": str(os.getgid()),
        },
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, out.stderr
