"""Logins under a flood of idle unauthenticated TCP connections (issue 17, V5).

The attack: a local process opens many raw TCP connections to the router and never
says a word, renewing them before the router gives up on them. Zenoh's router admits
at most ``transport/unicast/accept_pending`` links in the handshake at once and drops
a link that has not finished its handshake after ``transport/unicast/accept_timeout``
(config/zenoh-router.json5); any link beyond the first bound is closed at once, so with
Zenoh's defaults (100 pending, 10 s) 300 idle connections renewed every 8 s kept every
login out. :func:`idle_flood` reproduces the attack (more aggressively: a connection
the router closed is reopened within :data:`REOPEN_S`), :func:`logins` measures
authenticated logins meanwhile. Used by ``tests/reliability/test_attacks_logins.py``
and ``lap bench reliability`` (the V5 figure).
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import statistics
import subprocess
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from lap_common.bus import keys, security
from lap_common.bus.zenoh_config import client_config, endpoint, get_json, router_config
from lap_common.tools.supervisor import (
    clean_env,
    free_port,
    lap_command,
    spawn,
    stop,
    wait_for_port,
    wait_for_token,
)

#: A connection the router closed is reopened after at most this long, s.
REOPEN_S = 0.5
#: The attack as reported: every connection closed and reopened this often, s.
RENEW_S = 8.0


@dataclass
class Flood:
    """What the flooding thread did (read after it stopped)."""

    target: int
    #: Connections open right now (the thread keeps this at ``target`` when it can).
    open_now: int = 0
    opened: int = 0
    #: Connections the router closed (it gave up on the handshake, or refused the link).
    closed_by_router: int = 0
    #: connect() failures (refused, out of descriptors, ...).
    connect_errors: int = 0
    #: The fewest connections open at once after the first fill.
    min_open: int = 0
    errors: list[str] = field(default_factory=list)


@contextlib.contextmanager
def idle_flood(
    host: str, port: int, count: int, *, renew_s: float = RENEW_S, reopen_s: float = REOPEN_S
) -> Iterator[Flood]:
    """Keep ``count`` idle TCP connections to ``host:port`` open for the block.

    Every connection is closed and reopened every ``renew_s`` (the reported attack),
    and one the router closed is reopened within ``reopen_s``: the router never sees
    fewer than ``count`` of them for longer than that. Nothing is ever sent.
    """
    if count < 0:
        raise ValueError(f"count {count}: expected >= 0")
    flood = Flood(target=count)
    stop = threading.Event()
    ready = threading.Event()

    def run() -> None:
        sel = selectors.DefaultSelector()
        conns: dict[socket.socket, float] = {}

        def open_one() -> None:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                s.settimeout(2.0)
                s.connect((host, port))
                s.setblocking(False)
            except OSError as exc:
                s.close()
                flood.connect_errors += 1
                if len(flood.errors) < 5:
                    flood.errors.append(str(exc))
                return
            sel.register(s, selectors.EVENT_READ)
            conns[s] = time.monotonic()
            flood.opened += 1

        def close(s: socket.socket) -> None:
            sel.unregister(s)
            del conns[s]
            s.close()

        try:
            while not stop.is_set() and len(conns) < count:
                open_one()
                if flood.connect_errors > count:
                    break
            flood.open_now = flood.min_open = len(conns)
            ready.set()
            while not stop.is_set():
                round_start = time.monotonic()
                for key, _ in sel.select(timeout=reopen_s):
                    s = key.fileobj
                    assert isinstance(s, socket.socket)
                    try:
                        data = s.recv(4096)
                    except OSError:
                        data = b""
                    if not data:  # the router hung up
                        flood.closed_by_router += 1
                        close(s)
                flood.min_open = min(flood.min_open, len(conns))
                now = time.monotonic()
                for s, since in list(conns.items()):
                    if now - since >= renew_s:
                        close(s)
                while len(conns) < count and not stop.is_set():
                    before = flood.connect_errors
                    open_one()
                    if flood.connect_errors > before:
                        break  # try again next round
                flood.open_now = len(conns)
                # at most one refill per reopen_s: links the router refuses at once are
                # not retried in a busy loop
                stop.wait(max(0.0, reopen_s - (time.monotonic() - round_start)))
        finally:
            ready.set()
            for s in list(conns):
                close(s)
            sel.close()
            flood.open_now = 0

    thread = threading.Thread(target=run, name="idle-flood", daemon=True)
    thread.start()
    try:
        ready.wait()
        yield flood
    finally:
        stop.set()
        thread.join()


@dataclass
class Logins:
    """Authenticated logins: how many were tried, how many worked, how long each took."""

    attempts: int
    succeeded: int
    #: Time to an open session that sees the router's liveliness token, s (successes only).
    latencies_s: list[float]
    errors: list[str]

    @property
    def success_rate(self) -> float:
        return self.succeeded / self.attempts if self.attempts else float("nan")

    @property
    def median_s(self) -> float:
        return statistics.median(self.latencies_s) if self.latencies_s else float("nan")

    @property
    def max_s(self) -> float:
        return max(self.latencies_s) if self.latencies_s else float("nan")


def login(endpoint: str, env: Mapping[str, str], timeout_s: float = 3.0) -> float:
    """Open an authenticated session on ``endpoint``; the seconds until it works.

    Works means the session is open and a liveliness query through the router finds
    ``lap/<cell>/alive/router``. Raises :class:`zenoh.ZError` (refused, timed out) or
    :class:`RuntimeError` (open, but the router's token not seen).
    """
    cfg = client_config([endpoint], env=dict(env))
    cfg.insert_json5("connect/timeout_ms", str(int(timeout_s * 1000)))
    t0 = time.monotonic()
    session = zenoh.open(cfg)
    try:
        router = keys.alive("router")
        replies = session.liveliness().get(router, timeout=timeout_s)
        if not any(r.ok is not None for r in replies):
            raise RuntimeError(f"logged in, but {router} is not visible")
        return time.monotonic() - t0
    finally:
        session.close()  # type: ignore[no-untyped-call]


def logins(
    endpoint: str,
    env: Mapping[str, str],
    attempts: int,
    *,
    interval_s: float = 0.5,
    timeout_s: float = 3.0,
) -> Logins:
    """``attempts`` logins one after another, ``interval_s`` apart."""
    ok: list[float] = []
    errors: list[str] = []
    for i in range(attempts):
        if i:
            time.sleep(interval_s)
        try:
            ok.append(login(endpoint, env, timeout_s))
        except (zenoh.ZError, RuntimeError) as exc:
            errors.append(str(exc) or type(exc).__name__)
    return Logins(attempts, len(ok), ok, errors)


@dataclass
class SecureRouter:
    """A ``lap router --secure`` process and the credentials it admits."""

    port: int
    secrets: security.Secrets
    proc: subprocess.Popen[bytes]

    @property
    def endpoint(self) -> str:
        return endpoint(self.port)

    def env(self, role: str = security.OPERATOR, cell: str = keys.DEFAULT_CELL) -> dict[str, str]:
        """The environment a client of ``role`` in ``cell`` authenticates with."""
        return security.Secrets(self.secrets.directory, cell=cell).client_env(role)


@contextlib.contextmanager
def secure_router(
    directory: Path, *, config: Path | None = None, cells: tuple[str, ...] = ()
) -> Iterator[SecureRouter]:
    """``lap router --secure`` on a free 127.0.0.1 port, credentials under ``directory``
    (the cell ``default``'s and those of ``cells``: the router grants each its own keys).

    The router's log goes to ``directory/router.log``; it is stopped at the end whatever
    happens. ``config``: another router configuration file (default the repository's).
    """
    for cell in cells:
        security.init_secrets(directory / "secrets", cell=cell)
    secrets = security.init_secrets(directory / "secrets")
    port = free_port()
    argv = lap_command(
        "router", "--listen", endpoint(port), "--secure", "--dictionary", str(secrets.dictionary)
    )
    if config is not None:
        argv += ["--config", str(config)]
    proc = spawn(argv, clean_env(), log_file=directory / "router.log")
    try:
        wait_for_port(port, proc=proc)
        r = SecureRouter(port, secrets, proc)
        wait_for_token(r.endpoint, keys.alive("router"), proc=proc, env=r.env())
        yield r
    finally:
        stop(proc)


def router_limits(config: Path | None = None) -> dict[str, int]:
    """``transport/unicast/accept_pending`` and ``accept_timeout`` (ms) of the router's
    configuration (default: config/zenoh-router.json5)."""
    cfg = router_config(file=config, env={})
    out = {}
    for name in ("accept_pending", "accept_timeout"):
        value = get_json(cfg, f"transport/unicast/{name}")
        if not isinstance(value, int):
            raise ValueError(f"transport/unicast/{name} is {value!r}, expected an integer")
        out[name] = value
    return out
