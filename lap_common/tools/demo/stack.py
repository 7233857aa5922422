"""The services a demo needs: use running ones, or start them for the duration of the demo."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Iterator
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


def _alive(endpoint: str, name: str) -> bool:
    with zenoh.open(
        client_config([endpoint], env=credentials_env(), cell=keys.current_cell())
    ) as s:
        return any(r.ok is not None for r in s.liveliness().get(keys.alive(name), timeout=1.0))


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
) -> Iterator[Stack]:
    """Use the services of this process's cell (``LAP_CELL``) on ``LAP_ZENOH_CONNECT`` if
    they are all up, else start them (in that cell).

    ``cell_required`` (``lap demo --cell``): the cell's services must be running there; a
    missing one is a :class:`DemoStackError` naming it rather than a private stack.

    Started services get a fresh session id (``demo-<time>-<hex>``, unless ``session``),
    write their recordings into ``out/recordings/<session>`` (and live to ``live``, a
    Rerun viewer URL) and their data into ``out/data``, and are stopped at the end,
    whatever happens. Running services are asked for their session and recordings
    directory (``lap/<cell>/status/<name>``).
    """
    cell = keys.current_cell()
    connect = os.environ.get("LAP_ZENOH_CONNECT")
    if cell_required and not connect:
        connect = DEFAULT_ENDPOINT
    if connect:
        endpoint = connect.split(",")[0]
        try:
            missing = [e.name for e in SERVICES if not _alive(endpoint, e.name)]
        except zenoh.ZError:
            raise DemoStackError(
                f"cell {cell}: cannot open a session to the Zenoh router at {endpoint} (none "
                f"runs there, or it refused the login: start the cell with `lap up --cell "
                f"{cell}`, or check LAP_ZENOH_USER / LAP_ZENOH_PASSWORD_FILE)"
            ) from None
        if not missing:
            log.info("using the running services of cell %s on %s", cell, endpoint)
            sid, where = _running_session(endpoint)
            yield Stack(endpoint, sid, where)
            return
        if cell_required:
            raise DemoStackError(
                f"cell {cell}: {', '.join(missing)} not running on {endpoint} (start the "
                f"cell with `lap up --cell {cell}`, or set LAP_ZENOH_CONNECT to its router)"
            )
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
