"""The library's releases on disk (``LAP_LIBRARY_DIR``, default ``$LAP_DATA_DIR/library``).

Layout::

    <root>/<cell>/<skill>/r0001.zip     the archive, as published (its SHA-256 is its id)
    <root>/<cell>/<skill>/r0001.json    its provenance (SkillProvenance, release set)

A release is never changed nor removed: a publish adds one (or, when its content is the
latest release's, adds none and says so). The archive is written before the provenance
that names it, each atomically (temporary file, fsync, rename, directory fsync), so a
crash leaves no release half written: a release exists once its ``.json`` does. Files the
store cannot read are logged and skipped on start (never fatal, never overwritten: their
release number is not given again).
"""

from __future__ import annotations

import logging
import os
import re
import threading
from pathlib import Path

from pydantic import ValidationError

from lap_common.bus.files import atomic_write
from lap_common.bus.library import content_sha256
from lap_common.bus.messages import SkillProvenance, is_name

log = logging.getLogger("lap.library.store")

#: Releases of one skill of one cell at most (a runaway publisher cannot fill the disk
#: with one name; at the library's 32 MiB per archive that is ~32 GB).
MAX_RELEASES = 1000
_RELEASE = re.compile(r"r([0-9]{4,6})\.json")


class LibraryStoreError(Exception):
    """A release that cannot be stored or found; ``not_found`` for a missing one."""

    def __init__(self, message: str, *, not_found: bool = False) -> None:
        super().__init__(message)
        self.not_found = not_found


def library_dir() -> Path:
    explicit = os.environ.get("LAP_LIBRARY_DIR")
    if explicit:
        return Path(explicit)
    return Path(os.environ.get("LAP_DATA_DIR", "data")) / "library"


class LibraryStore:
    """Every release under ``root``; thread-safe."""

    def __init__(self, root: Path | None = None) -> None:
        self.root = (root or library_dir()).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        #: (cell, skill) → releases, oldest first
        self._releases: dict[tuple[str, str], list[SkillProvenance]] = {}
        #: (cell, skill) → the highest release number on disk, readable or not
        self._highest: dict[tuple[str, str], int] = {}
        self.skipped = 0
        self._load()

    def _load(self) -> None:
        for cell_dir in sorted(p for p in self.root.iterdir() if p.is_dir()):
            for skill_dir in sorted(p for p in cell_dir.iterdir() if p.is_dir()):
                if not (is_name(cell_dir.name) and is_name(skill_dir.name)):
                    log.error("library: %s is no <cell>/<skill> folder; skipped", skill_dir)
                    continue
                key = (cell_dir.name, skill_dir.name)
                for f in sorted(skill_dir.glob("r*.json")):
                    m = _RELEASE.fullmatch(f.name)
                    if m is None:
                        continue
                    number = int(m.group(1))
                    self._highest[key] = max(self._highest.get(key, 0), number)
                    try:
                        prov = SkillProvenance.model_validate_json(f.read_bytes())
                        raw = f.with_suffix(".zip").read_bytes()
                    except (OSError, ValidationError, ValueError) as exc:
                        self.skipped += 1
                        log.error("library: release %s skipped: %s", f, str(exc)[:300])
                        continue
                    if (prov.source_cell, prov.skill, prov.release) != (*key, number) or (
                        content_sha256(raw) != prov.content_sha256
                    ):
                        self.skipped += 1
                        log.error("library: release %s skipped: it does not match its "
                                  "folder, number or archive", f)  # fmt: skip
                        continue
                    self._releases.setdefault(key, []).append(prov)
        n = sum(len(v) for v in self._releases.values())
        log.info("library %s: %d release(s) of %d skill(s), %d skipped", self.root, n,
                 len(self._releases), self.skipped)  # fmt: skip

    def _dir(self, cell: str, skill: str) -> Path:
        return self.root / cell / skill

    def publish(
        self, prov: SkillProvenance, raw: bytes, now: float
    ) -> tuple[SkillProvenance, bool]:
        """Store ``raw`` (checked by the caller) as the next release of its skill; the
        stored provenance (release set, ``published_s`` the library's ``now``) and whether
        it is new (False: the latest release holds the same content already)."""
        key = (prov.source_cell, prov.skill)
        with self._lock:
            have = self._releases.get(key, [])
            if have and have[-1].content_sha256 == prov.content_sha256:
                return have[-1], False
            number = self._highest.get(key, 0) + 1
            if number > MAX_RELEASES:
                raise LibraryStoreError(
                    f"{prov.source_cell}/{prov.skill} has {MAX_RELEASES} releases, the most "
                    "the library keeps of one skill"
                )
            stored = prov.model_copy(update={"release": number, "published_s": now})
            d = self._dir(*key)
            try:
                atomic_write(d / f"r{number:04d}.zip", raw)
                atomic_write(d / f"r{number:04d}.json", stored.model_dump_json().encode())
            except OSError as exc:
                raise LibraryStoreError(
                    f"cannot write release {number} of {prov.source_cell}/{prov.skill}: "
                    f"{exc.strerror or exc}; nothing was published"
                ) from None
            self._highest[key] = number
            self._releases.setdefault(key, []).append(stored)
            return stored, True

    def get(self, cell: str, skill: str, release: int | None) -> tuple[SkillProvenance, bytes]:
        with self._lock:
            have = self._releases.get((cell, skill), [])
            if not have:
                raise LibraryStoreError(
                    f"the library has no skill {skill!r} of cell {cell!r}", not_found=True
                )
            if release is None:
                prov = have[-1]
            else:
                found = [p for p in have if p.release == release]
                if not found:
                    numbers = ", ".join(str(p.release) for p in have)
                    raise LibraryStoreError(
                        f"{cell}/{skill} has no release {release} (releases: {numbers})",
                        not_found=True,
                    )
                prov = found[0]
            path = self._dir(cell, skill) / f"r{prov.release:04d}.zip"
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise LibraryStoreError(f"cannot read {path.name} of {cell}/{skill}: "
                                    f"{exc.strerror or exc}") from None  # fmt: skip
        if content_sha256(raw) != prov.content_sha256:
            raise LibraryStoreError(f"release {prov.release} of {cell}/{skill} is damaged on "
                                    "disk (its SHA-256 differs); not sent")  # fmt: skip
        return prov, raw

    def releases(self, cell: str | None = None, skill: str | None = None) -> list[SkillProvenance]:
        with self._lock:
            return [
                p
                for (c, s), have in sorted(self._releases.items())
                if (cell is None or c == cell) and (skill is None or s == skill)
                for p in have
            ]
