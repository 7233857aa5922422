"""compose that cannot mislead (issue 16, item 4): healthchecks, the order they give, one
session per stack, a non-root user, the Vosk cache in a volume, the secrets hint, Compose v2.

The static tests read the files; the engine tests (skipped without a Docker engine, and
without the image ``lap:0.1.0``) bring the stack up. Where no registry is reachable, point
LAP_COMPOSE_OVERRIDE at a compose file that substitutes the router image (the recipe in the
README); zenohd itself is then not what runs.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from lap_common.bus.registry import SERVICES
from lap_common.tools.cli import build_parser
from tests.compose.docker import ENGINE, has_image

REPO = Path(__file__).resolve().parents[2]
LAP = [e.name for e in SERVICES]


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data = yaml.safe_load((REPO / "compose.yaml").read_text())
    assert isinstance(data, dict)
    return data


def test_a_service_is_healthy_when_it_answers_its_status_query(compose: dict[str, Any]) -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert "health" in sub.choices  # type: ignore[operator]
    svcs = compose["services"]
    for name in LAP:
        check = svcs[name]["healthcheck"]
        assert check["test"] == ["CMD", "lap", "health", name], name
        # the first check runs one interval after the start; start-up failures do not count
        assert check["start_period"].endswith("s") and int(check["start_period"][:-1]) >= 120
        assert svcs[name]["depends_on"]["zenohd"] == {"condition": "service_healthy"}, name
    assert svcs["demo"]["depends_on"] == {
        "zenohd": {"condition": "service_healthy"},
        "session": {"condition": "service_completed_successfully"},
        **{n: {"condition": "service_healthy"} for n in LAP},
    }
    # the router is healthy only when its own zenohd holds 7447 (not a stranger's router)
    router = svcs["zenohd"]["healthcheck"]["test"]
    assert router[0] == "CMD-SHELL" and ":7447 " in router[1] and "/zenohd" in router[1]
    assert "netstat -tlnp" in router[1]


def test_base_image_cache_and_user(compose: dict[str, Any]) -> None:
    anchor = compose["x-lap"]
    assert anchor["build"]["args"]["BASE_IMAGE"] == "${LAP_BASE_IMAGE:-python:3.11-slim-bookworm}"
    for name in [*LAP, "demo", "session"]:
        svc = compose["services"][name]
        assert "cache:/cache" in svc["volumes"], name
        assert svc["environment"]["LAP_VOSK_CACHE"] == "/cache/vosk", name
    assert "cache" in compose["volumes"]
    dockerfile = (REPO / "Dockerfile").read_text()
    user = re.findall(r"^USER (\S+)", dockerfile, re.M)
    assert user and not user[-1].startswith(("0", "root")), "the image runs as root"
    assert "chmod 1777 /data /recordings /cache" in dockerfile


def test_the_secrets_hint_is_in_every_use() -> None:
    text = (REPO / "compose.secure.yaml").read_text()
    uses = re.findall(r"\$\{LAP_SECRETS_DIR[^}]*\}", text)
    assert uses and set(uses) == {
        "${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}"
    }
    assert all(":?" in u and len(u) > 30 for u in re.findall(r"\$\{LAP_[GU]ID[^}]*\}", text))


def test_the_files_say_what_they_need_and_do() -> None:
    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## Docker compose") :]
    section = section[: section.index("\n### ")]
    assert "Compose v2" in section and "1.29" in section
    assert "LAP_BASE_IMAGE" in section and "--wait" in section
    head = (REPO / "compose.yaml").read_text().split("name: lap")[0]
    assert "Compose v2" in head
    conf = (REPO / "config" / "zenoh-router.json5").read_text()
    assert "--rest-http-port 8000" not in conf  # compose passes no such flag


# ------------------------------------------------------------------ with a Docker engine


engine = pytest.mark.skipif(not ENGINE, reason="no Docker engine with compose here")


def _files(*extra: str) -> list[str]:
    files = ["-f", str(REPO / "compose.yaml")]
    for f in extra:
        files += ["-f", f]
    if os.environ.get("LAP_COMPOSE_OVERRIDE"):
        files += ["-f", os.environ["LAP_COMPOSE_OVERRIDE"]]
    return files


def _dc(*args: str, files: list[str] | None = None, env: dict[str, str] | None = None,
        timeout: float = 600) -> subprocess.CompletedProcess[str]:  # fmt: skip
    return subprocess.run(
        ["docker", "compose", "-p", "laptest", *(files or _files()), *args],
        capture_output=True, text=True, check=False, timeout=timeout,
        env={**os.environ, **(env or {})}, cwd=REPO,
    )  # fmt: skip


@engine
def test_the_base_image_is_chosen_at_up(tmp_path: Path) -> None:
    out = subprocess.run(
        ["docker", "compose", "-f", str(REPO / "compose.yaml"), "config", "--format", "json"],
        env={**os.environ, "LAP_BASE_IMAGE": "debian-python:test"},
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    cfg = json.loads(out.stdout)
    for name in LAP:
        assert cfg["services"][name]["build"]["args"]["BASE_IMAGE"] == "debian-python:test"


@engine
def test_missing_secrets_are_named_with_the_fix() -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("LAP_SECRETS_DIR",)}
    env |= {"LAP_UID": "1000", "LAP_GID": "1000"}
    files = ["-f", str(REPO / "compose.yaml"), "-f", str(REPO / "compose.secure.yaml")]
    out = subprocess.run(["docker", "compose", *files, "config", "--quiet"],
                         env=env, capture_output=True, text=True, check=False)  # fmt: skip
    assert out.returncode != 0
    assert "run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR" in out.stderr


stack = pytest.mark.skipif(
    not (has_image("lap:0.1.0") and (
        has_image("eclipse/zenoh:1.10.2") or os.environ.get("LAP_COMPOSE_OVERRIDE"))),
    reason="needs the image lap:0.1.0 and zenohd's (or LAP_COMPOSE_OVERRIDE)",
)  # fmt: skip


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


@pytest.fixture
def down() -> Iterator[None]:
    """The test stack (project laptest) is taken down at the end, volumes included."""
    if not _port_free(7447):
        pytest.skip("127.0.0.1:7447 is in use here: the stack needs it (host networking)")
    yield
    _dc("--profile", "demo", "down", "-v", "--remove-orphans", timeout=120)


def _session_file(files: list[str] | None = None) -> str:
    out = _dc("run", "--rm", "--no-deps", "--entrypoint", "cat", "session",
              "/recordings/SESSION", files=files)  # fmt: skip
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@stack
def test_a_router_port_in_use_stops_the_stack(down: None) -> None:
    with socket.socket() as stranger:
        stranger.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        stranger.bind(("127.0.0.1", 7447))
        stranger.listen()
        t0 = time.monotonic()
        out = _dc("up", "-d", "--wait", "--wait-timeout", "90", timeout=200)
        assert out.returncode != 0, out.stderr
        assert time.monotonic() - t0 < 150
        ps = _dc("ps", "-a", "--format", "json").stdout
        states = {(r := json.loads(line))["Service"]: r["State"]
                  for line in ps.splitlines() if line.strip()}  # fmt: skip
        for name in LAP:  # never started, so never attached to the stranger
            assert states.get(name, "created") == "created", states
        logs = _dc("logs", "zenohd").stdout
        assert "already in use" in logs or "Address already in use" in logs, logs[-2000:]


@stack
def test_the_stack_is_healthy_and_the_demo_uses_it(down: None, tmp_path: Path) -> None:
    out = _dc("up", "-d", "--wait", "--wait-timeout", "400", timeout=500)
    assert out.returncode == 0, out.stderr[-3000:]
    sid = _session_file()
    assert sid
    # the demo: against these services (not its own), the session's recordings
    demo = _dc("run", "--rm", "demo", "lap", "demo", "--trials", "1", "--splice", "smooth",
               "--out", "/recordings/demo", timeout=600)  # fmt: skip
    assert demo.returncode == 0, demo.stderr[-3000:]
    assert "(running)" in demo.stderr and "started" not in demo.stderr.split("(running)")[0][-80:]
    rec = f"/recordings/{sid}"
    assert f"recordings: rerun {rec}/lap.rbl {rec}/*.rrd (session {sid})" in demo.stdout
    assert _session_file() == sid  # `run` re-ran the session service: the id was kept
    files = _dc("run", "--rm", "--no-deps", "--entrypoint", "ls", "session",
                f"/recordings/{sid}").stdout.split()  # fmt: skip
    assert {f"{n}.rrd" for n in LAP} <= set(files)
    whoami = _dc("exec", "-T", "robot-sim", "id", "-u").stdout.strip()
    assert whoami not in ("", "0")
    # down, then up: a fresh session
    assert _dc("down", timeout=120).returncode == 0
    out = _dc("up", "-d", "--wait", "--wait-timeout", "400", timeout=500)
    assert out.returncode == 0, out.stderr[-3000:]
    assert _session_file() != sid


@stack
def test_the_demo_without_services_fails_clearly(down: None) -> None:
    out = _dc("run", "--rm", "--no-deps", "demo", "lap", "demo", "--trials", "1",
              "--wait", "3", "--out", "/recordings/demo", timeout=120)  # fmt: skip
    assert out.returncode == 1, out.stderr[-2000:]
    assert "did not all answer within 3 s" in out.stderr
    assert "started" not in out.stderr.split("did not all answer")[0].split("lap demo:")[-1]
