"""Session ids: one per run of the stack, shared by every process of that run.

Light on purpose (no rerun import): the runtime reports its session in ``lap/<cell>/status``,
``lap up`` and the compose ``session`` service hand it out. The recording id of every
``.rrd`` is the session id (:mod:`lap_common.bus.recording`).

Where a process finds its session, first match wins:

1. ``LAP_SESSION`` (set by ``lap up`` / ``lap demo`` for their children, or given
   explicitly, e.g. ``LAP_SESSION=trial-3 docker compose up -d``);
2. the file ``LAP_SESSION_FILE`` names (compose: the one-shot ``session`` service writes a
   fresh id there at every ``docker compose up``, before any service starts);
3. a new id (then exported, so this process's children share it).

One id per lifetime of a compose stack: a process that took its id from the file holds a
shared lock on ``<file>.lock`` while it lives (the kernel drops it when the process dies,
kill -9 included), and ``lap session --write`` keeps the id in the file while anyone holds
that lock. So a second ``docker compose up`` or a ``docker compose run demo`` (both re-run
the one-shot ``session`` service) and a crashed service's restart keep the running stack's
session; ``down`` then ``up`` gets a fresh one.
"""

from __future__ import annotations

import fcntl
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


def lock_path(path: Path) -> Path:
    """The lock file beside a session file: ``SESSION`` -> ``SESSION.lock``."""
    return path.with_name(path.name + ".lock")


def _open_lock(path: Path) -> int:
    lock = lock_path(path)
    lock.parent.mkdir(parents=True, exist_ok=True)
    try:  # another user may have created it (0644): reading is enough for flock
        return os.open(lock, os.O_RDONLY)
    except FileNotFoundError:
        return os.open(lock, os.O_RDONLY | os.O_CREAT, 0o644)


_held: dict[Path, int] = {}


def hold_session_file(path: Path) -> None:
    """Mark this process as a user of the session in ``path`` until it exits (shared
    lock on ``<path>.lock``; idempotent). Nothing happens where locks cannot be taken."""
    if path in _held:
        return
    try:
        fd = _open_lock(path)
    except OSError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH)
    except OSError:
        os.close(fd)
        return
    _held[path] = fd


def session_in_use(path: Path) -> bool:
    """Whether a live process holds the session in ``path`` (see :func:`hold_session_file`)."""
    try:
        fd = _open_lock(path)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)  # closing drops our own lock, if we got it
    return False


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
        file = Path(os.environ[SESSION_FILE_VAR])
        sid = read_session_file(file)
        if sid:
            hold_session_file(file)
    sid = check_session_id(sid or new_session_id())
    os.environ[SESSION_VAR] = sid
    return sid


def recordings_root() -> Path:
    return Path(os.environ.get("LAP_RECORDINGS_DIR") or "recordings")


def recordings_dir(session: str | None = None) -> Path:
    """``<LAP_RECORDINGS_DIR>/<session>``, absolute."""
    return (recordings_root() / (session or session_id())).resolve()
