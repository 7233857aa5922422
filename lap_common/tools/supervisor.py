"""Child processes: start in their own process group, stop with SIGINT then SIGKILL, restart.

Used by ``lap up`` (router and services), ``lap bench bus`` and the tests (a router on a
free port), so that every one of them stops exactly the processes it started.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from lap_common.bus import keys
from lap_common.bus.zenoh_config import client_config, endpoint

log = logging.getLogger(__name__)

#: Seconds a child gets to exit after SIGINT before it is killed.
STOP_TIMEOUT_S = 5.0


def clean_env() -> dict[str, str]:
    """This process's environment without any ``LAP_*`` or ``ZENOH_*`` setting: for a child
    that must not inherit the outer shell's router, session or credentials."""
    return {k: v for k, v in os.environ.items() if not k.startswith(("LAP_", "ZENOH_"))}


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def lap_command(*args: str) -> list[str]:
    """``lap ARGS`` run with this interpreter (no reliance on PATH)."""
    return [sys.executable, "-m", "lap_common.tools.cli", *args]


def spawn(
    argv: Sequence[str],
    env: Mapping[str, str] | None = None,
    *,
    die_with_parent: bool = False,
    log_file: Path | None = None,
) -> subprocess.Popen[bytes]:
    """Start ``argv`` in a new session (its own process group, pgid == pid).

    ``log_file``: append the child's stdout and stderr there (default: inherit ours).

    ``die_with_parent`` (Linux): the child gets SIGTERM if this process dies without
    stopping it (e.g. ``lap up`` killed with SIGKILL). Only for single-threaded parents:
    it runs code between fork and exec.
    """
    full_env = dict(os.environ)
    if env:
        full_env.update(env)
    preexec = _die_with_parent if die_with_parent and sys.platform == "linux" else None
    if log_file is None:
        return subprocess.Popen(
            list(argv), env=full_env, start_new_session=True, preexec_fn=preexec
        )
    with open(log_file, "ab") as out:  # the child keeps its own descriptor
        return subprocess.Popen(
            list(argv),
            env=full_env,
            start_new_session=True,
            preexec_fn=preexec,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def _die_with_parent() -> None:
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)


def stop(proc: subprocess.Popen[bytes], timeout: float = STOP_TIMEOUT_S) -> int:
    """SIGINT to the child's process group; SIGKILL after ``timeout``. Returns the exit code."""
    if proc.poll() is None:
        _signal_group(proc, signal.SIGINT)
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            log.warning(
                "pid %d did not stop within %.1f s after SIGINT: killing", proc.pid, timeout
            )
    _signal_group(proc, signal.SIGKILL)  # also reaps anything left in the group
    return proc.wait()


def _signal_group(proc: subprocess.Popen[bytes], sig: signal.Signals) -> None:
    # The group is the child's own (start_new_session): never anyone else's.
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


def wait_for_port(
    port: int, timeout: float = 15.0, proc: subprocess.Popen[bytes] | None = None
) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(
                f"process {proc.pid} exited with {proc.returncode} before port {port} opened"
            )
        if port_open(port):
            return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout:g} s")


@dataclass
class Router:
    port: int
    proc: subprocess.Popen[bytes]

    @property
    def endpoint(self) -> str:
        return endpoint(self.port)


@contextlib.contextmanager
def router_process(
    port: int | None = None, env: Mapping[str, str] | None = None
) -> Iterator[Router]:
    """``lap router`` on ``port`` (default: a free one) for the duration of the block."""
    port = port or free_port()
    proc = spawn(lap_command("router", "--listen", endpoint(port)), env)
    try:
        wait_for_port(port, proc=proc)
        wait_for_token(endpoint(port), keys.alive("router"), proc=proc)
        yield Router(port, proc)
    finally:
        stop(proc)


@dataclass
class Up:
    """A running ``lap up``: its router endpoint, process, data and recordings directories."""

    port: int
    proc: subprocess.Popen[bytes]
    data_dir: Path
    recordings_dir: Path
    log_file: Path

    @property
    def endpoint(self) -> str:
        return endpoint(self.port)


#: ``lap up`` stops its services one by one (each up to STOP_TIMEOUT_S): give it time.
UP_STOP_TIMEOUT_S = 30.0


@contextlib.contextmanager
def lap_up_process(
    workdir: Path,
    *,
    port: int | None = None,
    env: Mapping[str, str] | None = None,
    services: Sequence[str] = (),
    args: Sequence[str] = (),
    timeout: float = 120.0,
    client_env: Mapping[str, str] | None = None,
) -> Iterator[Up]:
    """``lap up`` (router + services, supervised) on ``port`` for the duration of the block.

    Data, recordings and the log (``lap-up.log``) go under ``workdir``. ``services``
    names the tokens to wait for (default: every entry of ``lap_common.bus.registry.SERVICES``);
    ``args`` are extra ``lap up`` arguments (``--only NAME``, ``--secure``, ...);
    ``client_env`` the credentials to wait with (with ``--secure``: an operator's).
    """
    from lap_common.bus.registry import SERVICES  # the registry lap up itself starts

    port = port or free_port()
    workdir.mkdir(parents=True, exist_ok=True)
    data, recs, log_file = workdir / "data", workdir / "recordings", workdir / "lap-up.log"
    full_env = dict(env or {})
    full_env.update(LAP_DATA_DIR=str(data), LAP_RECORDINGS_DIR=str(recs))
    argv = lap_command("up", "--port", str(port), *args)
    proc = spawn(argv, full_env, log_file=log_file)
    try:
        wait_for_port(port, timeout=timeout, proc=proc)
        for name in services or [s.name for s in SERVICES]:
            wait_for_token(
                endpoint(port), keys.alive(name), timeout=timeout, proc=proc, env=client_env
            )
        yield Up(port, proc, data, recs, log_file)
    finally:
        stop(proc, timeout=UP_STOP_TIMEOUT_S)


def wait_for_token(
    ep: str,
    token: str,
    timeout: float = 15.0,
    proc: subprocess.Popen[bytes] | None = None,
    *,
    env: Mapping[str, str] | None = None,
) -> None:
    """Wait until the liveliness token ``token`` is visible through the router at ``ep``.

    ``env``: the client's credentials, if the router wants them (``credentials_env``).
    """
    session = zenoh.open(client_config([ep], env=dict(env or {})))
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"process {proc.pid} exited with {proc.returncode}")
            if any(r.ok is not None for r in session.liveliness().get(token, timeout=0.5)):
                return
            time.sleep(0.05)
    finally:
        session.close()  # type: ignore[no-untyped-call]
    raise TimeoutError(f"no liveliness token {token} after {timeout:g} s")


# ------------------------------------------------------------------ supervision


@dataclass
class Child:
    """One supervised process: restarted with exponential back-off when it exits."""

    name: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    proc: subprocess.Popen[bytes] | None = None
    started: float = 0.0
    restarts: int = 0
    backoff_s: float = 0.5
    next_start: float = 0.0

    MAX_BACKOFF_S = 30.0
    #: A child that ran this long before exiting restarts without delay growth.
    STABLE_S = 30.0

    def start(self) -> None:
        self.proc = spawn(self.argv, self.env, die_with_parent=True)
        self.started = time.monotonic()
        log.info("started %s (pid %d): %s", self.name, self.proc.pid, " ".join(self.argv))

    def check(self, now: float) -> None:
        """Restart the child if it exited (after its back-off delay)."""
        if self.proc is None:
            if now >= self.next_start:
                self.start()
            return
        code = self.proc.poll()
        if code is None:
            return
        ran = now - self.started
        if ran >= self.STABLE_S:
            self.backoff_s = 0.5
        log.warning(
            "%s (pid %d) exited with %d after %.1f s; restarting in %.1f s",
            self.name, self.proc.pid, code, ran, self.backoff_s,
        )  # fmt: skip
        self.proc = None
        self.restarts += 1
        self.next_start = now + self.backoff_s
        self.backoff_s = min(self.backoff_s * 2.0, self.MAX_BACKOFF_S)

    def stop(self) -> None:
        if self.proc is not None:
            code = stop(self.proc)
            log.info("stopped %s (pid %d, exit %d)", self.name, self.proc.pid, code)
            self.proc = None
