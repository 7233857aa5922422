"""The services a demo needs: use running ones, or start them for the duration of the demo."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from lap_common.bus import keys
from lap_common.bus.registry import SERVICES
from lap_common.bus.session import new_session_id
from lap_common.bus.zenoh_config import DEFAULT_ENDPOINT, client_config, credentials_env
from lap_common.tools.supervisor import (
    clean_env,
    free_port,
    router_process,
    spawn,
    stop,
    unanswered,
    wait_for_token,
)

log = logging.getLogger("lap.demo")

#: robot-sim's speed in a demo (``--fast --max-rate``), simulated seconds per wall second.
#: The spoken commands take wall time (speech, recognition: about a second): much faster
#: than this and the 20 s eight is over before "impedance", spoken during it, is heard.
DEMO_MAX_RATE = 8.0


class DemoStackError(RuntimeError):
    """The services the demo was told to use are not there."""


@dataclass
class Stack:
    """Where the services are: the router endpoint and the session's recordings."""

    endpoint: str
    session: str
    recordings: Path
    started: list[str] = field(default_factory=list)


class ServicesMissingError(DemoStackError):
    """The services were said to run (``LAP_ZENOH_CONNECT``, or ``--cell``) but did not
    all answer."""


def _missing(endpoint: str, names: list[str]) -> dict[str, str]:
    """``{name: why}`` for each service that does not answer its status query now."""
    try:
        with zenoh.open(
            client_config([endpoint], env=credentials_env(), cell=keys.current_cell())
        ) as s:
            return unanswered(s, names, timeout=2.0)
    except zenoh.ZError as exc:
        return dict.fromkeys(names, f"no Zenoh session on {endpoint}: {exc}")


def wait_for_services(
    endpoint: str,
    names: list[str],
    deadline_s: float,
    *,
    probe: Callable[[str, list[str]], dict[str, str]] = _missing,
    hint: str | None = None,
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], float] = time.monotonic,
) -> None:
    """Return once every service in ``names`` answers its status query on ``endpoint``;
    raise :class:`ServicesMissingError` naming those that never did within ``deadline_s``.

    ``probe(endpoint, names)`` returns the ones that did not answer and why (injectable
    for tests, like ``sleep`` and ``clock``); ``hint``: what to do, said in the error.
    """
    end = clock() + deadline_s
    waiting = list(names)
    while True:
        bad = probe(endpoint, waiting)
        if not bad:
            return
        waiting = [n for n in waiting if n in bad]
        if clock() >= end:
            detail = "; ".join(f"{n}: {why}" for n, why in bad.items())
            raise ServicesMissingError(
                f"the services on {endpoint} did not all answer within {deadline_s:g} s "
                f"({detail}). "
                + (
                    hint
                    or "Start them first (`docker compose up -d`, `lap up`), wait "
                    "longer (--wait), or unset LAP_ZENOH_CONNECT to let the demo start its own"
                )
            )
        log.info("waiting for %s on %s", ", ".join(waiting), endpoint)
        sleep(min(1.0, max(end - clock(), 0.0)))


def _running_session(endpoint: str) -> tuple[str, Path]:
    """The session and recordings directory robot-sim reports (every service of a stack
    shares them), else ``("", Path("?"))``."""
    from lap_common.bus import messages as m
    from lap_common.bus.runtime import RemoteError, request

    with zenoh.open(
        client_config([endpoint], env=credentials_env(), cell=keys.current_cell())
    ) as s:
        try:
            info = request(
                s, keys.status("robot-sim"), m.StatusRequest(), m.StatusInfo, timeout=3.0
            )
        except (RemoteError, TimeoutError) as exc:
            log.warning("robot-sim did not say its session: %s", exc)
            return "", Path("?")
    return info.session or "", Path(info.recordings or "?")


@contextlib.contextmanager
def services(
    out: Path,
    *,
    realtime: bool,
    viewer: bool,
    session: str | None = None,
    live: str | None = None,
    cell_required: bool = False,
    wait_s: float = 120.0,
) -> Iterator[Stack]:
    """Use the services of this process's cell (``LAP_CELL``) on ``LAP_ZENOH_CONNECT`` if
    it is set, else start them (in that cell).

    ``LAP_ZENOH_CONNECT`` says where the services are: the demo waits up to ``wait_s`` for
    every one of them to answer its status query and raises :class:`ServicesMissingError` if
    they do not; it never starts its own beside them (in a compose container that would
    run a second stack inside the demo's, and measure that). ``cell_required`` (``lap demo
    --cell``): the same, on ``LAP_ZENOH_CONNECT`` or the default router. Running services
    are asked for their session and recordings directory (``lap/<cell>/status/<name>``).

    Without it, the demo starts the router and the services: they get a fresh session id
    (``demo-<time>-<hex>``, unless ``session``), write their recordings into
    ``out/recordings/<session>`` (and live to ``live``, a Rerun viewer URL) and their data
    into ``out/data``, and are stopped at the end, whatever happens.
    """
    cell = keys.current_cell()
    connect = os.environ.get("LAP_ZENOH_CONNECT")
    if cell_required and not connect:
        connect = DEFAULT_ENDPOINT
    if connect:
        endpoint = connect.split(",")[0]
        hint = (f"Start the cell with `lap up --cell {cell}`, or set LAP_ZENOH_CONNECT to "
                "its router" if cell_required else None)  # fmt: skip
        wait_for_services(endpoint, [entry.name for entry in SERVICES], wait_s, hint=hint)
        log.info("using the running services of cell %s on %s", cell, endpoint)
        sid, where = _running_session(endpoint)
        yield Stack(endpoint, sid, where)
        return
    session = session or new_session_id("demo-")
    env_base = {**clean_env(), keys.CELL_VAR: cell}
    with router_process(free_port(), env=env_base) as router:
        env = {
            keys.CELL_VAR: cell,
            "LAP_ZENOH_CONNECT": router.endpoint,
            "LAP_SESSION": session,
            "LAP_RECORDINGS_DIR": str(out / "recordings"),
            "LAP_DATA_DIR": str(out / "data"),
        }
        if live:
            env["LAP_RERUN_CONNECT"] = live
        procs = []
        stack = Stack(router.endpoint, session, out / "recordings" / session)
        try:
            for entry in SERVICES:  # what lap up starts, in its order
                name, extra = entry.name, list(entry.args)
                if name == "robot-sim":
                    extra += [] if realtime else ["--fast", "--max-rate", str(DEMO_MAX_RATE)]
                    extra += ["--viewer"] if viewer else []
                proc = spawn([sys.executable, "-m", entry.module, *extra], env)
                procs.append(proc)
                wait_for_token(
                    router.endpoint, keys.alive(name), timeout=90.0, proc=proc, cell=cell
                )
                stack.started.append(name)
                log.info("started %s (pid %d)", name, proc.pid)
            yield stack
        finally:
            for proc in reversed(procs):
                stop(proc)
