"""The learning service's side of the skill library: publish an accepted version with its
provenance, fetch a release into this cell's store.

The library lives outside the cells (``lap/library``), which a session of this cell
(namespace ``lap/<cell>``) cannot name: :class:`LibraryLink` opens a second session, in
the library's space, on first use (with this process's credentials: under ``--secure``
the router lets this cell's learning user publish under ``publish/<cell>/*`` only and
fetch any release). :func:`provenance` is pure.
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Any

import zenoh
from pydantic import BaseModel

from lap_common import __version__
from lap_common.bus import keys
from lap_common.bus.messages import SkillProvenance, Splice, VersionInfo
from lap_common.bus.runtime import NoReplyError, request
from lap_common.bus.zenoh_config import ConfigError, client_config


class LibraryLink:
    """A session in the library's space, opened on first use and kept; thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._session: zenoh.Session | None = None

    def request(self, key: str, msg: BaseModel, reply: type[Any], *, timeout: float = 5.0) -> Any:
        with self._lock:
            if self._session is None:
                try:
                    self._session = zenoh.open(client_config(cell=keys.LIBRARY))
                except (ConfigError, zenoh.ZError) as exc:
                    raise NoReplyError(f"cannot open a session to the library's space: {exc}") \
                        from None  # fmt: skip
            session = self._session
        return request(session, key, msg, reply, timeout=timeout)

    def close(self) -> None:
        with self._lock:
            session, self._session = self._session, None
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]


def provenance(
    cell: str,
    skill: str,
    lineage: tuple[VersionInfo, ...],
    splice: Splice,
    raw: bytes,
    demonstrations: int,
    session: str | None,
    now: float | None = None,
) -> SkillProvenance:
    """The provenance of a release of ``skill`` of ``cell``: its lineage (L1 → the published
    version, last), the archive ``raw`` (size, SHA-256), who publishes it (this host and LAP
    version, ``session``), when it was taught (L1), corrected (each later version of the
    lineage) and accepted."""
    from lap_common.bus.library import content_sha256

    last = lineage[-1]
    return SkillProvenance(
        source_cell=cell,
        skill=skill,
        version=last.version,
        session=session,
        host=socket.gethostname()[:255],
        software=__version__,
        taught_s=lineage[0].created_s,
        corrected_s=tuple(v.created_s for v in lineage[1:]),
        accepted_s=last.accepted_s,
        published_s=time.time() if now is None else now,
        lineage=lineage,
        splice=splice,
        demonstrations=demonstrations,
        archive_bytes=len(raw),
        content_sha256=content_sha256(raw),
    )


def describe(p: SkillProvenance) -> str:
    """One line: ``a/eight release 2: L3 (taught 2026-12-15 10:02, 2 corrections, accepted
    10:07 UTC), sha256 1a2b3c4d5e6f``."""
    import datetime

    def at(t: float | None) -> str:
        if t is None:
            return "?"
        return f"{datetime.datetime.fromtimestamp(t, datetime.UTC):%Y-%m-%d %H:%M:%S} UTC"

    rel = f" release {p.release}" if p.release is not None else ""
    n = len(p.corrected_s)
    return (f"{p.source_cell}/{p.skill}{rel}: L{p.version} (taught {at(p.taught_s)}, {n} "
            f"correction{'' if n == 1 else 's'}, accepted {at(p.accepted_s)}; LAP {p.software}, "
            f"session {p.session or '?'}), sha256 {p.content_sha256[:12]}")  # fmt: skip
