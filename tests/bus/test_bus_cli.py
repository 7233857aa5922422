"""``lap schemas``, ``lap status``, ``lap router`` and ``lap up`` as a user runs them."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import request
from lap_common.bus.zenoh_config import ALL_CELLS, client_config, endpoint
from lap_common.tools.cli import main
from lap_common.tools.cli import schemas as schemas_cli
from lap_common.tools.cli.status import collect
from lap_common.tools.supervisor import Router, free_port, port_open

REPO = Path(__file__).resolve().parents[2]


def test_schemas_in_the_repo_are_in_sync() -> None:
    assert schemas_cli.diff(schemas_cli.SCHEMAS_DIR) == []
    assert main(["schemas", "--check"]) == 0


def test_schemas_check_detects_drift(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["schemas", "--write", "--dir", str(tmp_path)]) == 0
    assert main(["schemas", "--check", "--dir", str(tmp_path)]) == 0
    (tmp_path / "RobotState.schema.json").write_text("{}\n")
    (tmp_path / "Stale.schema.json").write_text("{}\n")
    (tmp_path / "StopRequest.schema.json").unlink()
    capsys.readouterr()
    assert main(["schemas", "--check", "--dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "RobotState.schema.json: out of date" in err
    assert "Stale.schema.json: no such message model" in err
    assert "StopRequest.schema.json: missing" in err


def test_every_schema_is_json_with_its_id() -> None:
    for model in m.MODELS:
        schema = json.loads((schemas_cli.SCHEMAS_DIR / f"{model.__name__}.schema.json").read_text())
        assert schema["$id"] == m.schema_id(model)
        if model is not m.LearningCommand:
            assert schema["additionalProperties"] is False


def test_status_lists_the_router(router: Router, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert main(["status", "--json", "--connect", router.endpoint]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = {s["name"]: s for s in out["services"]}
    assert rows["router"]["pid"] == router.proc.pid
    assert rows["router"]["status"] == "ok"
    assert main(["status", "--connect", router.endpoint]) == 0
    assert "router" in capsys.readouterr().out


def test_status_without_a_router_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    ep = endpoint(free_port())
    assert main(["status", "--connect", ep]) == 1
    assert f"cannot reach the Zenoh router at {ep}" in capsys.readouterr().err


# ------------------------------------------------------------------ lap up


class Proc:
    """A subprocess in its own process group, with its stdout lines collected."""

    def __init__(self, argv: list[str], env: dict[str, str]):
        self.p = subprocess.Popen(
            argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            start_new_session=True, text=True,
        )  # fmt: skip
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_line(self, prefix: str, timeout: float = 20.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if line.startswith(prefix):
                    return line
            if self.p.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no line {prefix!r}; output:\n" + "\n".join(self.lines))

    def kill(self) -> None:
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGKILL)
        self.p.wait(10)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead for our purposes
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _wait_status(session: zenoh.Session, pred: Any, timeout: float = 20.0) -> list[dict[str, Any]]:
    deadline = time.monotonic() + timeout
    rows: list[dict[str, Any]] = []
    while time.monotonic() < deadline:
        rows = collect(session, 1.0)
        if pred({r["name"]: r for r in rows}):
            return rows
        time.sleep(0.2)
    raise AssertionError(f"status never matched: {rows}")


@pytest.fixture
def lap_env(clean_env: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO)
    return env


@pytest.fixture
def started() -> Iterator[list[int]]:
    """pids the test learned about: killed (by pid, their own group) if still alive at the end."""
    pids: list[int] = []
    yield pids
    for pid in pids:
        if pid and _alive(pid):
            os.killpg(pid, signal.SIGKILL)


def test_lap_up_supervises_and_stops_cleanly(
    lap_env: dict[str, str], clean_env: Path, started: list[int]
) -> None:
    port = free_port()
    ep = endpoint(port)
    up = Proc(
        [sys.executable, "-m", "lap_common.tools.cli", "up", "--port", str(port), "--session",
         "test-up", "--extra", "echo=tests.bus.echo_service", "--only", "echo"],
        lap_env,
    )  # fmt: skip
    try:
        assert up.wait_line("session ") == "session test-up"
        assert up.wait_line("recordings ").endswith(str(Path("test-up")))
        up.wait_line("up: router + echo")
        session = zenoh.open(client_config([ep], env={}))
        watch = zenoh.open(client_config([ep], env={}, cell=ALL_CELLS))
        try:
            rows = _wait_status(watch, lambda r: "echo" in r and "router" in r)
            by = {r["name"]: r for r in rows}
            router_pid, echo_pid = by["router"]["pid"], by["echo"]["pid"]
            started.extend([router_pid, echo_pid])
            assert by["echo"]["session"] == "test-up"
            reply = request(session, "lap/test/echo/mode", m.ModeRequest(mode="impedance"),
                            m.ModeReply)  # fmt: skip
            assert reply.mode is m.RobotMode.IMPEDANCE
            # a crash is restarted (with back-off), under a new pid
            os.kill(echo_pid, signal.SIGKILL)
            rows = _wait_status(
                watch, lambda r: "echo" in r and r["echo"]["pid"] not in (None, echo_pid)
            )
            new_pid = {r["name"]: r for r in rows}["echo"]["pid"]
            started.append(new_pid)
            assert {r["cell"] for r in rows} == {"default"}
        finally:
            watch.close()
            session.close()
        assert any("exited with -9" in line and "restarting" in line for line in up.lines), (
            "\n".join(up.lines)
        )
        os.killpg(up.p.pid, signal.SIGINT)
        assert up.p.wait(20) == 0, "\n".join(up.lines)
        up.wait_line("down")
        for pid in (router_pid, new_pid):
            assert not _alive(pid), f"pid {pid} left running"
        assert not port_open(port)
        # each cell has its own recordings folder
        assert (clean_env / "recordings" / "default" / "test-up" / "echo.rrd").is_file()
    finally:
        up.kill()


def test_lap_up_refuses_a_busy_port(
    lap_env: dict[str, str], capsys: pytest.CaptureFixture[str]
) -> None:
    """A port held by something that is no Zenoh router: refused (a router there is
    joined: tests/cli/test_cells.py)."""
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        assert main(["up", "--port", str(busy.getsockname()[1])]) == 1
    assert "is in use but refused a Zenoh session" in capsys.readouterr().err


def test_lap_up_rejects_unknown_services(
    lap_env: dict[str, str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["up", "--port", str(free_port()), "--only", "nope"]) == 1
    assert "unknown service 'nope'" in capsys.readouterr().err


def test_router_holds_its_liveliness_token(router: Router, session: zenoh.Session) -> None:
    names = [
        keys.last_chunk(str(r.ok.key_expr))
        for r in session.liveliness().get(keys.ALIVE_ALL, timeout=2.0)
        if r.ok is not None
    ]
    assert "router" in names


def test_children_die_with_a_killed_lap_up(lap_env: dict[str, str], started: list[int]) -> None:
    port = free_port()
    up = Proc(
        [sys.executable, "-m", "lap_common.tools.cli", "up", "--port", str(port),
         "--extra", "echo=tests.bus.echo_service", "--only", "echo"],
        lap_env,
    )  # fmt: skip
    try:
        up.wait_line("up: router")
        session = zenoh.open(client_config([endpoint(port)], env={}, cell=ALL_CELLS))
        try:
            rows = _wait_status(session, lambda r: "router" in r and r["router"]["pid"])
        finally:
            session.close()
        router_pid = {r["name"]: r for r in rows}["router"]["pid"]
        started.append(router_pid)
        os.kill(up.p.pid, signal.SIGKILL)  # no chance to stop its children
        up.p.wait(10)
        deadline = time.monotonic() + 10.0
        while _alive(router_pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(router_pid), "the router outlived lap up"
    finally:
        up.kill()


def test_the_service_registry_is_sound() -> None:
    import importlib.util

    from lap_common.bus import registry

    names = [s.name for s in registry.SERVICES]
    assert len(names) == len(set(names)), "duplicate service names"
    for entry in registry.SERVICES:
        keys.alive(entry.name)  # a valid key chunk
        assert entry.name != "router"
        assert importlib.util.find_spec(entry.module) is not None, entry.module
