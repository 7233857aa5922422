"""Healthchecks and ports, fast and in-process: ``lap health`` (compose's healthcheck),
whose listener a port is, a router port already in use (``lap router``, ``lap up``), and
one session per lifetime of a stack (``lap session --write`` and its lock)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from lap_common.bus import keys
from lap_common.bus import session as sessions
from lap_common.tools.cli import main
from lap_common.tools.supervisor import (
    Router,
    busy_endpoints,
    free_port,
    listener_pids,
    listening_inodes,
    port_open,
    wait_for_token,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def listening() -> Iterator[socket.socket]:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s


def test_the_listener_of_a_port_is_found_in_proc(listening: socket.socket) -> None:
    port = listening.getsockname()[1]
    assert listening_inodes(port)
    assert os.getpid() in listener_pids(port)
    assert busy_endpoints([f"tcp/127.0.0.1:{port}", "udp/127.0.0.1:1"]) == [f"tcp/127.0.0.1:{port}"]
    free = free_port()
    assert listener_pids(free) == [] and busy_endpoints([f"tcp/127.0.0.1:{free}"]) == []
    assert busy_endpoints([f"tcp/[::1]:{free}", "tcp/127.0.0.1:y"]) == []


def test_a_listener_outside_this_pid_namespace_is_nobody_s(tmp_path: Path) -> None:
    """What a container with host networking sees of another stack's router: the socket
    is in net/tcp, but no process it can see holds it."""
    proc = tmp_path / "proc"
    (proc / "net").mkdir(parents=True)
    head = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode\n"  # noqa: E501
    (proc / "net" / "tcp").write_text(
        head + "   0: 0100007F:1D17 00000000:0000 0A 00000000:00000000 00:00000000 00000000"
        "     0        0 4242 1 0000000000000000 100 0 0 10 0\n"
    )
    (proc / "7" / "fd").mkdir(parents=True)
    (proc / "7" / "fd" / "3").symlink_to("socket:[999]")
    assert listening_inodes(7447, proc) == {4242}
    assert listener_pids(7447, proc) == []
    (proc / "7" / "fd" / "4").symlink_to("socket:[4242]")
    assert listener_pids(7447, proc) == [7]


def test_lap_health_listener_is_this_process(
    listening: socket.socket, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["health", "--listener", str(listening.getsockname()[1])]) == 0
    free = free_port()
    assert main(["health", "--listener", str(free)]) == 1
    assert f"port {free} is not this container's: nothing listens there" in (
        capsys.readouterr().err
    )


def test_lap_health_needs_an_answer(
    router: Router, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    for var in ("LAP_ZENOH_USER", "LAP_ZENOH_PASSWORD_FILE"):
        monkeypatch.delenv(var, raising=False)
    assert main(["health", "router", "--connect", router.endpoint]) == 0
    t0 = time.monotonic()
    # a name no suite runs: the shared test router may carry another suite's services (the
    # contract suite's robot-sim runs for the whole session, and would answer)
    code = main(["health", "router", "no-such-service", "--connect", router.endpoint,
                 "--timeout", "1"])  # fmt: skip
    assert code == 1 and time.monotonic() - t0 < 5
    err = capsys.readouterr().err
    assert "no-such-service: no reply on status/no-such-service" in err
    assert "router:" not in err  # in its cell
    assert main(["health", "robot-sim", "--connect", f"tcp/127.0.0.1:{free_port()}"]) == 1


def test_lap_health_asks_the_library_in_its_own_space(
    router: Router, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """compose's library healthcheck, ``lap health library``: the library is in no cell, so
    its status is ``lap/library/status/library``, whatever LAP_CELL says."""
    from lap_common.bus import keys
    from lap_common.bus.runtime import Service
    from lap_common.bus.zenoh_config import client_config

    for var in ("LAP_ZENOH_USER", "LAP_ZENOH_PASSWORD_FILE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("LAP_CELL", "a")
    ep = ["--connect", router.endpoint, "--timeout", "2"]
    assert main(["health", "library", *ep]) == 1
    assert "library: no reply on status/library" in capsys.readouterr().err
    # a service named library in cell a is not the library
    with Service("library", config=client_config([router.endpoint], cell="a")):
        assert main(["health", "library", *ep]) == 1
    capsys.readouterr()
    with Service("library", config=client_config([router.endpoint], cell=keys.LIBRARY)):
        assert main(["health", "library", *ep]) == 0
        assert "healthy: library" in capsys.readouterr().err
        # with a cell's service in the same call: each asked in its own space
        assert main(["health", "library", "robot-sim", *ep]) == 1
        err = capsys.readouterr().err
        assert "robot-sim: no reply" in err and "library:" not in err


def test_lap_router_refuses_a_port_in_use(
    listening: socket.socket, capsys: pytest.CaptureFixture[str]
) -> None:
    ep = f"tcp/127.0.0.1:{listening.getsockname()[1]}"
    assert main(["router", "--listen", ep]) == 1
    assert f"{ep} is already in use by another process" in capsys.readouterr().err


def test_lap_up_stops_when_a_stranger_takes_the_router_port(tmp_path: Path) -> None:
    """The router dies and another process binds its port before the restart: lap up stops
    the stack with the reason instead of letting the services attach to the stranger."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("LAP_", "ZENOH_"))}
    env |= {"PYTHONPATH": str(REPO), "LAP_RECORDINGS_DIR": str(tmp_path / "rec"),
            "LAP_DATA_DIR": str(tmp_path / "data")}  # fmt: skip
    up = subprocess.Popen(
        [sys.executable, "-m", "lap_common.tools.cli", "up", "--port", str(port),
         "--extra", "echo=tests.bus.echo_service", "--only", "echo"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True,
    )  # fmt: skip
    stranger = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    stranger.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        deadline = time.monotonic() + 60
        while not listener_pids(port) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert len(listener_pids(port)) == 1  # the router
        while time.monotonic() < deadline:
            # kill whichever router listens (lap up's restart wins the port when this
            # process stalls past its 0.5 s back-off: then kill that one too)
            for pid in listener_pids(port):
                os.kill(pid, signal.SIGKILL)
            try:
                stranger.bind(("127.0.0.1", port))
                break
            except OSError:
                time.sleep(0.01)
        stranger.listen()
        out, _ = up.communicate(timeout=30)
        assert up.returncode == 1, out
        assert f"127.0.0.1:{port} was taken by another process while the router was down" in out
        assert "down" in out.splitlines()  # the services were stopped
    finally:
        stranger.close()
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
            up.wait(10)
    assert not port_open(port)


# `lap up` whose router, the first time, listens and is killed with SIGKILL at once: before
# lap up's probe (every 50 ms) can see its port open. Later starts run the real router.
_FIRST_ROUTER = """
import os, signal, socket, sys
if os.path.exists(sys.argv[1]):
    os.execv(sys.argv[3], sys.argv[3:])
s = socket.socket()
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("127.0.0.1", int(sys.argv[2])))
s.listen()
open(sys.argv[1], "w").close()
os.kill(os.getpid(), signal.SIGKILL)
"""
_UP_WITH_A_ROUTER_KILLED_AT_ONCE = """
import os, sys
from lap_common.tools.cli import main, up
marker, port, first_router = sys.argv[1:4]
real = up.lap_command
def lap_command(*args):
    if args[0] != "router":
        return real(*args)
    return [sys.executable, "-c", first_router, marker, port, *real(*args)]
up.lap_command = lap_command
sys.exit(main(["up", "--port", port, "--extra", "echo=tests.bus.echo_service", "--only", "echo"]))
"""


def _up_with_a_router_killed_at_once(tmp_path: Path, port: int) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("LAP_", "ZENOH_"))}
    env |= {"PYTHONPATH": str(REPO), "LAP_RECORDINGS_DIR": str(tmp_path / "rec"),
            "LAP_DATA_DIR": str(tmp_path / "data")}  # fmt: skip
    return subprocess.Popen(
        [sys.executable, "-c", _UP_WITH_A_ROUTER_KILLED_AT_ONCE, str(tmp_path / "listened"),
         str(port), _FIRST_ROUTER],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        start_new_session=True,
    )  # fmt: skip


def test_a_router_killed_as_soon_as_it_listens_is_not_one_that_did_not_start(
    tmp_path: Path,
) -> None:
    """The race of the test above, every time: the router is killed right after its
    listen(), before lap up saw its port open, and a stranger takes the port. lap up names
    the stranger (before: "the router did not start: process ... exited with -9")."""
    port = free_port()
    stranger = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    stranger.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    up = _up_with_a_router_killed_at_once(tmp_path, port)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # the router listened (and is being killed)
            if (tmp_path / "listened").exists():
                try:
                    stranger.bind(("127.0.0.1", port))
                    break
                except OSError:
                    pass
            time.sleep(0.005)
        stranger.listen()
        out, _ = up.communicate(timeout=30)
        assert up.returncode == 1, out
        assert f"127.0.0.1:{port} was taken by another process while the router was down" in out
        assert "did not start" not in out
    finally:
        stranger.close()
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
            up.wait(10)


def test_a_router_killed_as_soon_as_it_listens_is_restarted(tmp_path: Path) -> None:
    """The same kill with no stranger: lap up restarts the router (the real one) and
    starts its services, as after any later crash."""
    port = free_port()
    up = _up_with_a_router_killed_at_once(tmp_path, port)
    try:
        assert up.stdout is not None
        lines: list[str] = []
        for line in up.stdout:
            lines.append(line)
            if line.startswith(("up:", "lap up: error")):
                break
        assert lines and lines[-1].startswith("up: router + echo"), "".join(lines)
        assert (tmp_path / "listened").exists()
        wait_for_token(f"tcp/127.0.0.1:{port}", keys.alive("echo"), timeout=30)
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGINT)
            try:
                up.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait(10)
    assert not port_open(port)


def _write(file: Path, env: dict[str, str]) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "lap_common.tools.cli", "session", "--write", str(file)],
        env=env, capture_output=True, text=True, check=True, cwd=REPO,
    )  # fmt: skip
    return out.stdout.strip()


def test_a_session_in_use_is_kept_and_a_new_one_follows_its_end(tmp_path: Path) -> None:
    """compose re-runs `lap session --write` at each `up` and `run demo`: while a service
    of the stack still holds the session, the id stays; after the last one died (kill -9
    here), the next start gets a fresh one."""
    file = tmp_path / "SESSION"
    env = {k: v for k, v in os.environ.items() if not k.startswith("LAP_")}
    first = _write(file, env)
    assert not sessions.session_in_use(file)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from lap_common.bus.session import "
         "session_id; print(session_id(), flush=True); time.sleep(60)"],
        env={**env, "LAP_SESSION_FILE": str(file)}, stdout=subprocess.PIPE, text=True,
        cwd=REPO,
    )  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == first
        assert sessions.session_in_use(file)
        assert _write(file, env) == first  # kept
        assert sessions.read_session_file(file) == first
    finally:
        holder.kill()
        holder.wait(10)
    assert not sessions.session_in_use(file)
    second = _write(file, env)
    assert second != first
    assert _write(file, {**env, "LAP_SESSION": "trial-3"}) == "trial-3"  # explicit wins
