"""Session ids: one per run of the stack, shared by every process of that run.

Light on purpose (no rerun import): the runtime reports its session in ``lap/status``,
``lap up`` and the compose ``session`` service hand it out. The recording id of every
``.rrd`` is the session id (:mod:`lap_common.bus.recording`).

Where a process finds its session, first match wins:

1. ``LAP_SESSION`` (set by ``lap up`` / ``lap demo`` for their children, or given
   explicitly, e.g. ``LAP_SESSION=trial-3 docker compose up -d``);
2. the file ``LAP_SESSION_FILE`` names (compose: the one-shot ``session`` service writes a
   fresh id there at every ``docker compose up``, before any service starts);
3. a new id (then exported, so this process's children share it).
"""

from __future__ import annotations

import os
import secrets
import time
from pathlib import Path

from lap_common.bus.messages import is_name

SESSION_VAR = "LAP_SESSION"
SESSION_FILE_VAR = "LAP_SESSION_FILE"
#: A session's views (the learning service's blueprint), beside its ``.rrd`` files: open
#: them with ``rerun DIR/lap.rbl DIR/*.rrd`` (:func:`lap_common.bus.recording.save_views`).
VIEWS_FILE = "lap.rbl"


def new_session_id(prefix: str = "") -> str:
    """``20261213T011500Z-3fa2c1``: sortable, unique enough, a valid file and key name."""
    return prefix + time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + "-" + secrets.token_hex(3)


def check_session_id(session: str) -> str:
    if not is_name(session):
        raise ValueError(
            f"session id {session!r}: use letters, digits, _ . - (at most 64 characters)"
        )
    return session


def read_session_file(path: Path) -> str | None:
    """The session id in ``path`` (one line), None when the file is missing or empty."""
    try:
        text = path.read_text().strip()
    except FileNotFoundError:
        return None
    if not text:
        return None
    try:
        return check_session_id(text)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def write_session_file(path: Path, session: str) -> None:
    """Write ``session`` to ``path`` atomically (a reader never sees half an id)."""
    check_session_id(session)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(session + "\n")
    os.replace(tmp, path)


def current_session() -> str | None:
    """The session this process belongs to, if it has one yet (no side effect)."""
    sid = os.environ.get(SESSION_VAR)
    if not sid and os.environ.get(SESSION_FILE_VAR):
        try:
            sid = read_session_file(Path(os.environ[SESSION_FILE_VAR]))
        except (OSError, ValueError):
            return None
    return sid or None


def session_id() -> str:
    """This process's session (see the module docstring), exported as ``LAP_SESSION``."""
    sid = os.environ.get(SESSION_VAR)
    if not sid and os.environ.get(SESSION_FILE_VAR):
        sid = read_session_file(Path(os.environ[SESSION_FILE_VAR]))
    sid = check_session_id(sid or new_session_id())
    os.environ[SESSION_VAR] = sid
    return sid


def recordings_root() -> Path:
    return Path(os.environ.get("LAP_RECORDINGS_DIR") or "recordings")


def recordings_dir(session: str | None = None) -> Path:
    """``<LAP_RECORDINGS_DIR>/<session>``, absolute."""
    return (recordings_root() / (session or session_id())).resolve()
