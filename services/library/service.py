"""The library service on the bus: publish, fetch and list releases of skills.

It runs in the space ``lap/library`` (its session's namespace), outside every cell, and
serves ``publish/<cell>/<skill>`` (a cell's learning service stores a release),
``skills/<cell>/<skill>`` (any cell's learning service fetches one) and ``index`` (every
release's provenance). The key's cell and skill are the release's: the access control
lets only cell ``a``'s learning service query ``lap/library/publish/a/*``, and the library
refuses a payload that names another cell or skill than its key
(:func:`lap_common.bus.library.check_release`). It never talks to a robot.
"""

from __future__ import annotations

import base64
import logging
import time
from collections.abc import Callable
from typing import Any

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.library import ReleaseError, check_release, decode_archive
from lap_common.bus.runtime import RequestError, Service
from services.library.store import LibraryStore, LibraryStoreError

log = logging.getLogger("lap.library")


def cell_and_skill(key: str) -> tuple[str, str]:
    """``publish/a/eight`` (or ``skills/a/eight``, or the whole ``lap/library/...``) →
    ``("a", "eight")``."""
    parts = key.split("/")
    if len(parts) < 3 or not (m.is_name(parts[-2]) and m.is_name(parts[-1])):
        raise RequestError(f"{key!r} names no cell and skill (.../<cell>/<skill>)")
    try:
        keys.check_cell(parts[-2])  # "library" is no cell's name (lap/library is this space)
    except keys.CellError as exc:
        raise RequestError(f"{key!r}: {exc}") from None
    return parts[-2], parts[-1]


class Library:
    """The library's handlers over a :class:`Service` (or anything with its API)."""

    def __init__(
        self, svc: Service | Any, store: LibraryStore, clock: Callable[[], float] = time.time
    ) -> None:
        self.store = store
        self.clock = clock
        svc.queryable(keys.LIBRARY_PUBLISH_ALL, m.LibraryPublishRequest, self.on_publish,
                      with_key=True)  # fmt: skip
        svc.queryable(keys.LIBRARY_SKILLS_ALL, m.LibraryFetchRequest, self.on_fetch,
                      with_key=True, allow_empty=True)  # fmt: skip
        svc.queryable(keys.LIBRARY_INDEX, m.LibraryListRequest, self.on_list, allow_empty=True)

    def on_publish(self, req: m.LibraryPublishRequest, key: str) -> m.LibraryReply:
        cell, skill = cell_and_skill(key)
        prov = req.provenance
        try:
            raw = decode_archive(req.archive)
            check_release(prov, raw, cell, skill)
        except ReleaseError as exc:
            log.warning("publish on %s refused: %s", key, exc)
            raise RequestError(f"publish {cell}/{skill}: {exc}", field=exc.field) from None
        try:
            stored, new = self.store.publish(prov, raw, self.clock())
        except LibraryStoreError as exc:
            raise RequestError(str(exc), code=m.ErrorCode.INTERNAL) from None
        what = f"{cell}/{skill} release {stored.release} (L{stored.version}, sha256 " \
               f"{stored.content_sha256[:12]})"  # fmt: skip
        msg = f"published {what}" if new else f"already published: {what}, the same content"
        log.info("%s", msg)
        return m.LibraryReply(releases=(stored,), message=msg)

    def on_fetch(self, req: m.LibraryFetchRequest, key: str) -> m.LibraryReply:
        cell, skill = cell_and_skill(key)
        try:
            prov, raw = self.store.get(cell, skill, req.release)
        except LibraryStoreError as exc:
            code = m.ErrorCode.NOT_FOUND if exc.not_found else m.ErrorCode.INTERNAL
            raise RequestError(str(exc), code=code, field="release") from None
        return m.LibraryReply(releases=(prov,), archive=base64.b64encode(raw).decode("ascii"),
                              message=f"{cell}/{skill} release {prov.release}")  # fmt: skip

    def on_list(self, req: m.LibraryListRequest) -> m.LibraryReply:
        found = self.store.releases(req.source_cell, req.skill)
        return m.LibraryReply(releases=tuple(found), message=f"{len(found)} release(s)")
