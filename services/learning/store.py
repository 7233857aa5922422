"""The persisted, versioned skill store (atomic writes under ``LAP_DATA_DIR``).

Layout::

    <data>/skills/<name>/skill.json           index: settings, versions, current, redo stack
    <data>/skills/<name>/v0001.npz            L1: DMP arrays + rollout (t, y) + forcing term
    <data>/skills/<name>/demos/d0001.npz      D1, D2, ... (t, y[, orientation, impedance, ref_t])

Every file is written to a temporary file in the same directory, fsync'ed, and
renamed over the target (``os.replace``), then the directory is fsync'ed. A
version's ``.npz`` is written before the index that names it, so the index never
points at a missing file; a file the index does not name (a crash between the two)
is ignored on load and overwritten later. A new skill is assembled in a hidden
staging folder and renamed into place whole. An operation is acknowledged only after
the index is on disk: killed at any moment, the store loses nothing acknowledged.

The skill in memory changes only once its index is on disk: a failed write (disk full)
leaves memory as the disk says. A folder that cannot be loaded (a damaged index, a name
that is no skill name) is *quarantined*: reported by :meth:`SkillStore.damaged`, never
listed as a skill, never written to (teaching or importing its name is refused) until it
is deleted; it never stops the store from starting.

Errors are typed (:class:`StoreError` and its subclasses, each with its error ``code``).
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import dataclasses
import errno
import io
import json
import logging
import os
import re
import shutil
import stat
import tempfile
import threading
import time
import zipfile
import zlib
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from lap_common.bus import library
from lap_common.bus.files import atomic_write, fsync_dir
from lap_common.bus.messages import (
    ARCHIVE_PART_BYTES,
    MAX_ARCHIVE_BYTES,
    DamagedSkill,
    ErrorCode,
    SkillInfo,
    SkillProvenance,
    Splice,
    VersionInfo,
    is_name,
)
from lap_common.core.dmp import DMP
from lap_common.core.serialize import dmp_from_arrays, dmp_to_arrays
from lap_common.core.trajectory import Trajectory
from services.learning.errors import DomainError

log = logging.getLogger("lap.learning.store")

INDEX = "skill.json"
FORMAT = 1
#: Samples of the forcing term stored with each version (over u in [0, 1]).
FORCING_SAMPLES = 501
#: Versions kept decoded in memory (the rest are read from disk when asked for), so that
#: memory stays flat however many versions a skill accumulates.
CACHE_VERSIONS = 16

#: An archive to import holds at most this many files, this many bytes per file and in
#: all (uncompressed; written to disk one file at a time): a zip bomb is refused unread.
#: ``export`` checks its own archive against the same bounds and ``MAX_ARCHIVE_BYTES``.
MAX_ARCHIVE_MEMBERS = 10_000
MAX_MEMBER_BYTES = 64 << 20
MAX_UNPACKED_BYTES = 4 * MAX_ARCHIVE_BYTES
#: The largest index (skill.json) read, bytes.
MAX_INDEX_BYTES = 16 << 20
#: The files of a skill folder (and of an archive): the index, versions, demonstrations.
_MEMBER = re.compile(r"skill\.json|v[0-9]{4,6}\.npz|demos/d[0-9]{4,6}\.npz")
#: Hidden folders the store makes (staging, trash): removed on start.
_HIDDEN = (".new-", ".import-", ".deleted-", ".upload-")
#: Uploads in parts (``upload_part``): at most this many at once; one not finished within
#: this long is dropped, s.
MAX_UPLOADS = 4
UPLOAD_TTL_S = 600.0


# ================================================================ errors


class StoreError(DomainError):
    """A store operation that cannot be done; ``code`` is the reply's error code."""

    code: ClassVar[ErrorCode] = ErrorCode.INVALID_REQUEST
    field: ClassVar[str | None] = "skill"


class NotFoundError(StoreError):
    """No such skill, version or demonstration."""

    code = ErrorCode.NOT_FOUND


class SkillExistsError(StoreError):
    """The skill exists (import without replace)."""


class QuarantinedError(StoreError):
    """The skill's folder is quarantined: it cannot be loaded, and is never overwritten."""


class NothingToDoError(StoreError):
    """Undo at L1, redo with nothing undone."""

    field = "command"


class MissingFileError(NotFoundError):
    """A file the index names is not on disk."""

    field = None


class BadSkillFileError(StoreError):
    """A version or demonstration file that is not one the store wrote."""

    code = ErrorCode.INTERNAL
    field = None


class BadArchiveError(StoreError):
    """An archive to import that is not one ``export`` wrote."""

    field = "archive"

    def __init__(self, why: str) -> None:
        super().__init__(f"not a LAP archive: {why}")


class TooBigError(StoreError):
    """A skill too big to export (import would refuse the archive)."""


class UploadError(StoreError):
    """A part of an upload out of order, an unknown upload, too many at once."""

    field = "part"


class StorageError(StoreError):
    """Writing failed on the service's side (disk full, read-only, permissions)."""

    code = ErrorCode.INTERNAL
    field = None


@contextlib.contextmanager
def _writing(what: str) -> Iterator[None]:
    """OSError while writing ``what`` → :class:`StorageError` naming the problem."""
    try:
        yield
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise StorageError(f"disk full: cannot write {what} ({exc.strerror}); "
                               "nothing was changed") from None  # fmt: skip
        if exc.errno == errno.EROFS:
            raise StorageError(f"the store is read-only: cannot write {what}") from None
        raise StorageError(f"cannot write {what}: {exc.strerror or exc}") from None


@contextlib.contextmanager
def _staged(root: Path, target: Path, what: str, *, replace: bool = False) -> Iterator[Path]:
    """A new directory in ``root`` to write ``target``'s files into; when the block ends
    without an error it becomes ``target`` in one rename (a reader sees the old skill or
    the new one, never half of it), otherwise it is removed and nothing changed.
    ``replace``: an existing ``target`` is moved aside and deleted first. OSErrors become
    :class:`StorageError` naming ``what``."""
    with _writing(what):
        staging = Path(tempfile.mkdtemp(prefix=".new-", dir=root))
    try:
        yield staging
        with _writing(what):
            if replace and (target.exists() or target.is_symlink()):
                trash = root / f".deleted-{os.getpid()}-{time.monotonic_ns()}"
                os.replace(target, trash)
                shutil.rmtree(trash, ignore_errors=True)
            os.replace(staging, target)
            fsync_dir(root)
    finally:
        if staging.exists():  # not moved into place: an error on the way
            shutil.rmtree(staging, ignore_errors=True)


# ================================================================ files


def data_dir() -> Path:
    return Path(os.environ.get("LAP_DATA_DIR", "data"))


def _npz_bytes(arrays: dict[str, NDArray[Any]]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def _load_npz(path: Path | io.BytesIO) -> dict[str, NDArray[Any]]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _version_file(n: int) -> str:
    return f"v{n:04d}.npz"


def _decode_version(arrays: dict[str, NDArray[Any]]) -> tuple[DMP, Trajectory]:
    """A version file's arrays → (DMP, rollout); raises (ValueError, KeyError) if not one."""
    dmp = dmp_from_arrays({k[4:]: v for k, v in arrays.items() if k.startswith("dmp/")})
    quat = arrays.get("traj/orientation")
    return dmp, Trajectory(arrays["traj/t"], arrays["traj/y"], orientation=quat)


def _demo_arrays(traj: Trajectory, kind: str) -> dict[str, NDArray[Any]]:
    arrays: dict[str, NDArray[Any]] = {"t": traj.t, "y": traj.y}
    if traj.impedance is not None:
        arrays["impedance"] = traj.impedance.astype(np.uint8)
    if traj.orientation is not None:
        arrays["orientation"] = traj.orientation
    if traj.ref_t is not None:
        arrays["ref_t"] = traj.ref_t
    arrays["kind"] = np.frombuffer(kind.encode(), dtype=np.uint8).copy()
    return arrays


def _demo_from_arrays(a: dict[str, NDArray[Any]]) -> Trajectory:
    """A demonstration file's arrays → Trajectory; raises (ValueError, KeyError) if not one."""
    imp = a["impedance"].astype(bool) if "impedance" in a else None
    quat = a["orientation"].astype(np.float64) if "orientation" in a else None
    ref = a["ref_t"].astype(np.float64) if "ref_t" in a else None
    return Trajectory.from_arrays(a["t"], a["y"], imp, orientation=quat, ref_t=ref)


def _version_arrays(dmp: DMP, traj: Trajectory) -> dict[str, NDArray[Any]]:
    arrays = {f"dmp/{k}": v for k, v in dmp_to_arrays(dmp).items()}
    arrays["traj/t"] = traj.t
    arrays["traj/y"] = traj.y
    if traj.orientation is not None:
        arrays["traj/orientation"] = traj.orientation
    u = np.linspace(0.0, 1.0, FORCING_SAMPLES)
    arrays["forcing/u"] = u
    arrays["forcing/f"] = dmp.forcing_term(u)
    return arrays


#: A check of an imported version's trajectory (``what`` names it): raises a
#: :class:`DomainError` (or a LearningError) naming the problem.
Verify = Callable[[str, Trajectory], None]


# ================================================================ the index


@dataclass(frozen=True)
class Skill:
    """One skill's index. Frozen: a change is a new Skill, swapped in once it is on disk."""

    name: str
    created_s: float
    splice: Splice = Splice.SMOOTH
    n_kernels: int | None = None
    versions: tuple[VersionInfo, ...] = ()
    current: int = 1
    redo: tuple[int, ...] = ()
    demos: tuple[str, ...] = ()
    #: fetched from the library: where it comes from (None: taught here, or imported)
    provenance: SkillProvenance | None = None

    def version(self, n: int | None = None) -> VersionInfo:
        n = self.current if n is None else n
        for v in self.versions:
            if v.version == n:
                return v
        raise NotFoundError(f"skill {self.name!r} has no version {n}")

    def next_version(self) -> int:
        return max((v.version for v in self.versions), default=0) + 1

    def info(self) -> SkillInfo:
        cur = self.version()
        return SkillInfo(
            skill=self.name,
            version=self.current,
            duration_s=cur.duration_s,
            created_s=self.created_s,
            splice=self.splice,
            versions=self.versions,
            provenance=self.provenance,
        )

    def lineage(self, n: int | None = None) -> tuple[VersionInfo, ...]:
        """The versions from L1 to L``n`` (default: the current one), parent by parent."""
        chain = [self.version(n)]
        while chain[-1].parent is not None:
            chain.append(self.version(chain[-1].parent))
        return tuple(reversed(chain))

    def to_json(self) -> dict[str, Any]:
        extra: dict[str, Any] = {}
        if self.provenance is not None:
            extra["provenance"] = self.provenance.model_dump(mode="json")
        return {
            **extra,
            "format": FORMAT,
            "name": self.name,
            "created_s": self.created_s,
            "splice": self.splice.value,
            "n_kernels": self.n_kernels,
            "current": self.current,
            "redo": list(self.redo),
            "demos": list(self.demos),
            "versions": [v.model_dump(mode="json") for v in self.versions],
        }

    def to_bytes(self) -> bytes:
        return json.dumps(self.to_json(), indent=1).encode("utf-8")

    @classmethod
    def from_bytes(cls, data: bytes) -> Skill:
        """Parse and check an index; raises :class:`ValueError` naming the problem."""
        if len(data) > MAX_INDEX_BYTES:
            raise ValueError(f"{len(data)} bytes; at most {MAX_INDEX_BYTES}")
        try:
            obj = json.loads(data)
        except RecursionError:
            raise ValueError("nested too deeply to be an index") from None
        except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
            raise ValueError(f"not JSON ({exc})") from None
        if not isinstance(obj, dict):
            raise ValueError(f"a JSON object, not {type(obj).__name__}")
        if obj.get("format") != FORMAT:
            raise ValueError(f"unsupported format {obj.get('format')!r}")
        try:
            skill = cls(
                name=str(obj["name"]),
                created_s=float(obj["created_s"]),
                splice=Splice(obj.get("splice", "smooth")),
                n_kernels=None if obj.get("n_kernels") is None else int(obj["n_kernels"]),
                versions=tuple(VersionInfo.model_validate(v) for v in obj["versions"]),
                current=int(obj["current"]),
                redo=tuple(int(v) for v in obj.get("redo", [])),
                demos=tuple(str(d) for d in obj.get("demos", [])),
                provenance=None
                if obj.get("provenance") is None
                else SkillProvenance.model_validate(obj["provenance"]),
            )
        except KeyError as exc:
            raise ValueError(f"no {exc.args[0]!r}") from None
        except ValidationError as exc:
            raise ValueError(f"a bad version ({exc.errors()[0]['msg']})") from None
        except (TypeError, AttributeError) as exc:
            raise ValueError(str(exc)) from None
        _check_index(skill)
        return skill


def _check_index(skill: Skill) -> None:
    """Every version the index points at (current, redo, parents) is in it, once."""
    numbers = [v.version for v in skill.versions]
    if not numbers:
        raise ValueError("no versions")
    if len(set(numbers)) != len(numbers):
        raise ValueError("a version number appears twice")
    for what, n in [
        ("current", skill.current),
        *(("redo", r) for r in skill.redo),
        *(("parent", v.parent) for v in skill.versions if v.parent is not None),
    ]:
        if n not in numbers:
            raise ValueError(f"{what} version {n} is not among the versions {sorted(numbers)}")
    for d in skill.demos:
        if not _MEMBER.fullmatch(f"demos/{d}.npz"):
            raise ValueError(f"{d!r} is not a demonstration id")


@dataclass(frozen=True)
class StoredVersion:
    info: VersionInfo
    dmp: DMP
    trajectory: Trajectory


# ================================================================ the store


class SkillStore:
    """All skills under ``root`` (default ``$LAP_DATA_DIR/skills``); thread-safe."""

    def __init__(self, root: Path | None = None, origin: Mapping[str, Any] | None = None) -> None:
        """``origin``: the fields of :class:`VersionInfo` stamped on every version made here
        (``cell``, ``session``, ``software``: where, in which session, by which LAP)."""
        self.origin = dict(origin or {})
        self.root = (root or data_dir() / "skills").resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._skills: dict[str, Skill] = {}
        self._damaged: dict[str, str] = {}
        #: the versions used last (least recently used first), at most CACHE_VERSIONS
        self._cache: OrderedDict[tuple[str, int], StoredVersion] = OrderedDict()
        self.reload()

    # ------------------------------------------------------------ loading

    def reload(self) -> None:
        """Load every skill folder; a folder that cannot be loaded is quarantined."""
        with self._lock:
            self._skills.clear()
            self._damaged.clear()
            self._cache.clear()
            for d in sorted(self.root.iterdir()):
                if d.name.startswith(_HIDDEN):  # an interrupted create, import or delete
                    shutil.rmtree(d, ignore_errors=True)
                    continue
                if d.name.startswith("."):
                    continue
                try:
                    self._skills[d.name] = self._load(d)
                except Exception as exc:  # noqa: BLE001 - whatever a folder holds: never fatal
                    why = str(exc) or type(exc).__name__
                    self._damaged[d.name] = why
                    log.error("skill folder %r quarantined: %s", d.name, why)
            log.info("store %s: %d skill(s), %d quarantined", self.root, len(self._skills),
                     len(self._damaged))  # fmt: skip

    @staticmethod
    def _load(d: Path) -> Skill:
        if not is_name(d.name):
            raise ValueError("not a valid skill name (letters, digits, _ . -, at most 64, "
                             "not starting with . or -): rename or delete the folder")  # fmt: skip
        if not d.is_dir() or d.is_symlink():
            raise ValueError("not a folder")
        index = d / INDEX
        if not index.is_file():
            raise ValueError(f"{INDEX} is missing")
        try:
            skill = Skill.from_bytes(index.read_bytes())
        except ValueError as exc:
            raise ValueError(f"{INDEX}: {exc}") from None
        if skill.name != d.name:
            raise ValueError(f"{INDEX} names the skill {skill.name!r}, not its folder's")
        for tmp in d.rglob(".*.tmp"):  # an atomic write interrupted by a crash
            tmp.unlink(missing_ok=True)
        return skill

    def _dir(self, name: str) -> Path:
        if not is_name(name):
            raise StoreError(f"{name!r} is not a valid skill name")
        return self.root / name

    def writable(self, name: str) -> None:
        """Refuse now what writing ``name`` would refuse (a bad name, a quarantined folder)."""
        with self._lock:
            self._writable(name)

    def _writable(self, name: str) -> Path:
        """The folder of ``name`` if it may be written (a valid name, not quarantined)."""
        d = self._dir(name)
        if name in self._damaged:
            raise QuarantinedError(
                f"skill {name!r} is damaged and quarantined ({self._damaged[name]}); it is "
                "not overwritten: repair or delete it first"
            )
        return d

    def _commit(self, skill: Skill) -> Skill:
        """Write ``skill``'s index, then (only then) make it the one in memory."""
        with _writing(f"the index of {skill.name!r}"):
            atomic_write(self._dir(skill.name) / INDEX, skill.to_bytes())
        self._skills[skill.name] = skill
        return skill

    # ------------------------------------------------------------ queries

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._skills)

    def has(self, name: str) -> bool:
        with self._lock:
            return name in self._skills

    def skill(self, name: str) -> Skill:
        with self._lock:
            try:
                return self._skills[name]
            except KeyError:
                if name in self._damaged:
                    raise QuarantinedError(f"skill {name!r} is damaged and quarantined: "
                                  f"{self._damaged[name]}") from None  # fmt: skip
                raise NotFoundError(f"no skill named {name!r}") from None

    def infos(self) -> list[SkillInfo]:
        with self._lock:
            return [self._skills[n].info() for n in sorted(self._skills)]

    def damaged(self) -> list[DamagedSkill]:
        """The quarantined folders, with why."""
        with self._lock:
            return [
                DamagedSkill(folder=n if is_name(n) else repr(n)[:300], problem=why[:2000])
                for n, why in sorted(self._damaged.items())
            ]

    def get(self, name: str, version: int | None = None) -> StoredVersion:
        with self._lock:
            skill = self.skill(name)
            info = skill.version(version)
            key = (name, info.version)
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
            path = self._dir(name) / _version_file(info.version)
            try:
                dmp, traj = _decode_version(_load_npz(path))
            except FileNotFoundError:
                raise MissingFileError(f"skill {name!r}: version {info.version}'s file is missing "
                                  f"({path.name})") from None  # fmt: skip
            except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
                raise BadSkillFileError(
                    f"not a LAP skill file: {name}/{path.name} ({exc})"
                ) from None
            out = StoredVersion(info, dmp, traj)
            self._remember(key, out)
            return out

    def _remember(self, key: tuple[str, int], version: StoredVersion) -> None:
        """Keep ``version`` in the bounded cache (the least recently used one goes)."""
        self._cache[key] = version
        self._cache.move_to_end(key)
        while len(self._cache) > CACHE_VERSIONS:
            self._cache.popitem(last=False)

    def demonstration(self, name: str, demo_id: str) -> Trajectory:
        self.skill(name)
        path = self._dir(name) / "demos" / f"{demo_id}.npz"
        if not _MEMBER.fullmatch(f"demos/{demo_id}.npz"):
            raise NotFoundError(f"skill {name!r} has no demonstration {demo_id!r}")
        try:
            return _demo_from_arrays(_load_npz(path))
        except FileNotFoundError:
            raise NotFoundError(f"skill {name!r} has no demonstration {demo_id!r}") from None
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
            raise BadSkillFileError(
                f"not a LAP skill file: {name}/demos/{demo_id}.npz ({exc})"
            ) from None

    # ------------------------------------------------------------ writes

    @staticmethod
    def _new_demo(skill: Skill | None, ddir: Path) -> str:
        existing = set(skill.demos) if skill else set()
        n = len(existing) + 1
        while f"d{n:04d}" in existing or (ddir / f"d{n:04d}.npz").exists():
            n += 1
        return f"d{n:04d}"

    def add_demonstration(self, name: str, traj: Trajectory, kind: str) -> str:
        """Persist a demonstration (e.g. an executed run) of skill ``name``; its id."""
        with self._lock:
            skill = self.skill(name)
            ddir = self._writable(name) / "demos"
            demo_id = self._new_demo(skill, ddir)
            with _writing(f"a demonstration of {name!r}"):
                atomic_write(ddir / f"{demo_id}.npz", _npz_bytes(_demo_arrays(traj, kind)))
            self._commit(dataclasses.replace(skill, demos=(*skill.demos, demo_id)))
            return demo_id

    def create(
        self,
        name: str,
        dmp: DMP,
        traj: Trajectory,
        info: VersionInfo,
        demo: Trajectory | None = None,
        splice: Splice | None = None,
        n_kernels: int | None = None,
    ) -> Skill:
        """A new skill with L1 learned from ``demo`` (stored as D1), or a new L1 of an
        existing skill (re-teaching: appended, made current; ``splice`` changes the
        skill's setting when given)."""
        info = info.model_copy(update=self.origin)
        with self._lock:
            d = self._writable(name)
            old = self._skills.get(name)
            if old is None:
                return self._create_new(name, d, dmp, traj, info, demo, splice, n_kernels)
            number = old.next_version()
            demos = old.demos
            if demo is not None:
                demo_id = self._new_demo(old, d / "demos")
                with _writing(f"a demonstration of {name!r}"):
                    atomic_write(d / "demos" / f"{demo_id}.npz",
                                 _npz_bytes(_demo_arrays(demo, "D1")))  # fmt: skip
                demos = (*demos, demo_id)
                info = info.model_copy(update={"demonstration": demo_id})
            info = info.model_copy(update={"version": number})
            with _writing(f"version {number} of {name!r}"):
                atomic_write(d / _version_file(number), _npz_bytes(_version_arrays(dmp, traj)))
            new = dataclasses.replace(
                old,
                splice=splice or old.splice,
                versions=(*old.versions, info),
                current=number,
                redo=(),
                demos=demos,
            )
            self._commit(new)
            self._remember((name, number), StoredVersion(info, dmp, traj))
            return new

    def _create_new(
        self,
        name: str,
        d: Path,
        dmp: DMP,
        traj: Trajectory,
        info: VersionInfo,
        demo: Trajectory | None,
        splice: Splice | None,
        n_kernels: int | None,
    ) -> Skill:
        """Assemble the folder in a hidden staging folder, then rename it into place."""
        if d.exists() or d.is_symlink():  # not loaded, not quarantined: appeared meanwhile
            raise QuarantinedError(
                f"skill folder {name!r} exists but was not loaded; not overwritten"
            )
        demos: tuple[str, ...] = ()
        if demo is not None:
            demos = ("d0001",)
            info = info.model_copy(update={"demonstration": "d0001"})
        info = info.model_copy(update={"version": 1})
        skill = Skill(name, time.time(), splice or Splice.SMOOTH, n_kernels, (info,), 1, (), demos)
        what = f"the new skill {name!r}"
        with _staged(self.root, d, what) as staging, _writing(what):
            if demo is not None:
                atomic_write(staging / "demos" / "d0001.npz",
                             _npz_bytes(_demo_arrays(demo, "D1")))  # fmt: skip
            atomic_write(staging / _version_file(1), _npz_bytes(_version_arrays(dmp, traj)))
            atomic_write(staging / INDEX, skill.to_bytes())
        self._skills[name] = skill
        self._remember((name, 1), StoredVersion(info, dmp, traj))
        return skill

    def add_version(
        self,
        name: str,
        dmp: DMP,
        traj: Trajectory,
        info: VersionInfo,
        demo: Trajectory | None = None,
        demo_kind: str = "D2",
    ) -> VersionInfo:
        """Append L(n+1) (adapted to ``demo``, stored with it) and make it current (the
        redo stack is cleared)."""
        info = info.model_copy(update=self.origin)
        with self._lock:
            skill = self.skill(name)
            d = self._writable(name)
            demos = skill.demos
            if demo is not None:
                demo_id = self._new_demo(skill, d / "demos")
                with _writing(f"a demonstration of {name!r}"):
                    atomic_write(d / "demos" / f"{demo_id}.npz",
                                 _npz_bytes(_demo_arrays(demo, demo_kind)))  # fmt: skip
                demos = (*demos, demo_id)
                info = info.model_copy(update={"demonstration": demo_id})
            number = skill.next_version()
            info = info.model_copy(update={"version": number})
            with _writing(f"version {number} of {name!r}"):
                atomic_write(d / _version_file(number), _npz_bytes(_version_arrays(dmp, traj)))
            self._commit(dataclasses.replace(skill, versions=(*skill.versions, info),
                                             current=number, redo=(), demos=demos))  # fmt: skip
            self._remember((name, number), StoredVersion(info, dmp, traj))
            return info

    def accept(self, name: str) -> VersionInfo:
        with self._lock:
            skill = self.skill(name)
            self._writable(name)
            cur = skill.version()
            when = cur.accepted_s if cur.accepted and cur.accepted_s else time.time()
            new = cur.model_copy(update={"accepted": True, "accepted_s": when})
            versions = tuple(new if v.version == cur.version else v for v in skill.versions)
            self._commit(dataclasses.replace(skill, versions=versions, redo=()))
            return new

    def undo(self, name: str) -> VersionInfo:
        with self._lock:
            skill = self.skill(name)
            self._writable(name)
            cur = skill.version()
            if cur.parent is None:
                raise NothingToDoError(
                    f"skill {name!r}: nothing to undo (L{cur.version} is learned)"
                )
            new = dataclasses.replace(skill, redo=(*skill.redo, cur.version), current=cur.parent)
            return self._commit(new).version()

    def reset(self, name: str) -> VersionInfo:
        """Start over: current = the learned L1 the current version descends from (the
        versions after it stay; redo returns to the one current before)."""
        with self._lock:
            skill = self.skill(name)
            self._writable(name)
            cur = root = skill.version()
            while root.parent is not None:
                root = skill.version(root.parent)
            if root.version == cur.version:
                raise NothingToDoError(
                    f"skill {name!r}: nothing to reset (L{cur.version} is learned)"
                )
            new = dataclasses.replace(skill, redo=(*skill.redo, cur.version), current=root.version)
            return self._commit(new).version()

    def free_name(self, base: str) -> str:
        """``base``, else ``base-2``, ``base-3``, …: the first name no skill (nor a
        quarantined folder) has."""
        with self._lock:
            n = 1
            while True:
                name = base if n == 1 else f"{base}-{n}"
                if not self.has(name) and not (self.root / name).exists():
                    return name
                n += 1

    def redo(self, name: str) -> VersionInfo:
        with self._lock:
            skill = self.skill(name)
            self._writable(name)
            if not skill.redo:
                raise NothingToDoError(f"skill {name!r}: nothing to redo")
            new = dataclasses.replace(skill, current=skill.redo[-1], redo=skill.redo[:-1])
            return self._commit(new).version()

    def configure(self, name: str, splice: Splice | None) -> Skill:
        with self._lock:
            skill = self.skill(name)
            self._writable(name)
            return self._commit(dataclasses.replace(skill, splice=splice or skill.splice))

    def delete(self, name: str) -> None:
        """Delete a skill, or a quarantined folder of that name."""
        with self._lock:
            d = self._dir(name)
            if name not in self._damaged:
                self.skill(name)
            # rename first (atomic), then remove: a crash leaves no half-deleted skill
            trash = self.root / f".deleted-{os.getpid()}-{time.monotonic_ns()}"
            with _writing(f"the store (deleting {name!r})"):
                os.replace(d, trash)
                fsync_dir(self.root)
            self._skills.pop(name, None)
            self._damaged.pop(name, None)
            for key in [k for k in self._cache if k[0] == name]:
                del self._cache[key]
            shutil.rmtree(trash, ignore_errors=True)

    # ------------------------------------------------------------ export / import

    def export(self, name: str) -> str:
        """The skill as a zip archive, base64: its index and every file the index names.

        Refused (:class:`TooBig`) when import would refuse it: what export writes, import
        reads."""
        with self._lock:
            skill = self.skill(name)
            d = self._dir(name)
            files = [INDEX, *(_version_file(v.version) for v in skill.versions),
                     *(f"demos/{x}.npz" for x in skill.demos)]  # fmt: skip
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
                for f in files:
                    try:
                        z.write(d / f, f)
                    except FileNotFoundError:
                        raise MissingFileError(f"skill {name!r}: {f} is missing; cannot export "
                                          "it") from None  # fmt: skip
                try:
                    _check_sizes(z)
                except BadArchiveError as exc:
                    raise TooBigError(f"skill {name!r} is too big to export: {exc}") from None
            size = buf.tell()
        if size > MAX_ARCHIVE_BYTES:
            raise TooBigError(
                f"skill {name!r} is too big to export: {size / 2**20:.1f} MiB zipped; import "
                f"reads at most {MAX_ARCHIVE_BYTES / 2**20:.0f} MiB (delete some versions)"
            )
        return base64.b64encode(buf.getbuffer()).decode("ascii")

    def import_(
        self, archive: str, name: str | None = None, replace: bool = False,
        verify: Verify | None = None,
    ) -> Skill:  # fmt: skip
        """Import an archive ``export`` wrote. Everything is checked before anything is
        written (with ``verify``: each version's trajectory too); the skill becomes visible
        whole (a staging folder renamed into place)."""
        return self._import(_b64(archive), name, replace, verify)

    def import_release(
        self, raw: bytes, provenance: SkillProvenance, name: str | None, replace: bool,
        verify: Verify | None,
    ) -> Skill:  # fmt: skip
        """Import a library release (an archive's bytes) with its provenance, checked as
        :meth:`import_` checks an archive."""
        return self._import(raw, name, replace, verify, provenance)

    def library_archive(
        self, name: str, version: int, demonstrations: bool = True
    ) -> tuple[bytes, tuple[VersionInfo, ...], int]:
        """The archive of L``version``'s lineage (L1 → it) for the library: its index (the
        lineage's versions only, ``version`` current) and files, packed deterministically
        (the same content gives the same bytes); the lineage and the demonstrations held."""
        with self._lock:
            skill = self.skill(name)
            chain = skill.lineage(version)
            d = self._dir(name)
            demos = sorted({v.demonstration for v in chain} & set(skill.demos)) \
                if demonstrations else []  # fmt: skip
            index = dataclasses.replace(skill, versions=chain, current=version, redo=(),
                                        demos=tuple(demos))  # fmt: skip
            files = {INDEX: index.to_bytes()}
            members = [_version_file(v.version) for v in chain]
            members += [f"demos/{x}.npz" for x in demos]
            for f in members:
                try:
                    files[f] = (d / f).read_bytes()
                except FileNotFoundError:
                    raise MissingFileError(f"skill {name!r}: {f} is missing; cannot publish "
                                           "it") from None  # fmt: skip
        return library.pack(files), chain, len(demos)

    def upload_part(self, upload: str, part: int, archive: str) -> int:
        """Keep ``part`` (base64) of the archive being uploaded as ``upload``; the bytes
        received so far. Parts come in order from 0; part 0 starts the upload afresh."""
        raw = _b64(archive)
        if len(raw) > ARCHIVE_PART_BYTES:
            raise BadArchiveError(f"part {part}: {len(raw)} bytes; at most {ARCHIVE_PART_BYTES}")
        with self._lock:
            d = self._upload_dir(upload)
            now = time.time()
            for old in self.root.glob(".upload-*"):  # abandoned uploads
                with contextlib.suppress(OSError):
                    if now - old.stat().st_mtime > UPLOAD_TTL_S:
                        shutil.rmtree(old, ignore_errors=True)
            if part == 0:
                shutil.rmtree(d, ignore_errors=True)
                if len(list(self.root.glob(".upload-*"))) >= MAX_UPLOADS:
                    raise UploadError(f"{MAX_UPLOADS} uploads are in progress; retry later")
                with _writing(f"upload {upload!r}"):
                    d.mkdir()
            have = _parts(d)
            if len(have) != part:
                raise UploadError(f"upload {upload!r}: part {part} out of order (expected "
                                  f"part {len(have)}; start again from part 0)")  # fmt: skip
            total = sum(f.stat().st_size for f in have) + len(raw)
            if total > MAX_ARCHIVE_BYTES:
                shutil.rmtree(d, ignore_errors=True)
                raise BadArchiveError(f"more than {MAX_ARCHIVE_BYTES} bytes")
            try:
                with _writing(f"upload {upload!r}"):
                    atomic_write(d / f"{part:04d}", raw)
            except StorageError:
                shutil.rmtree(d, ignore_errors=True)
                raise
            return total

    def import_upload(
        self, upload: str, name: str | None = None, replace: bool = False,
        verify: Verify | None = None,
    ) -> Skill:  # fmt: skip
        """Import the archive uploaded in parts as ``upload`` (the upload is removed)."""
        with self._lock:
            d = self._upload_dir(upload)
            if not d.is_dir():
                raise UploadError(f"no upload {upload!r} (start with part 0)")
            try:
                raw = b"".join(f.read_bytes() for f in _parts(d))
                return self._import(raw, name, replace, verify)
            finally:
                shutil.rmtree(d, ignore_errors=True)

    def _upload_dir(self, upload: str) -> Path:
        if not is_name(upload):
            raise UploadError(f"{upload!r} is not a valid upload id")
        return self.root / f".upload-{upload}"

    def _import(
        self, raw: bytes, name: str | None, replace: bool, verify: Verify | None = None,
        provenance: SkillProvenance | None = None,
    ) -> Skill:  # fmt: skip
        if len(raw) > MAX_ARCHIVE_BYTES:
            raise BadArchiveError(f"{len(raw)} bytes; at most {MAX_ARCHIVE_BYTES}")
        try:
            z = zipfile.ZipFile(io.BytesIO(raw))
        except (zipfile.BadZipFile, ValueError, EOFError) as exc:
            raise BadArchiveError(f"not a zip archive ({exc})") from None
        with z:
            members = _check_members(z)
            try:
                skill = Skill.from_bytes(_read_member(z, members[INDEX]))
            except ValueError as exc:
                raise BadArchiveError(f"{INDEX}: {exc}") from None
            target = name or skill.name
            if not is_name(target):
                raise StoreError(
                    f"{target!r} is not a valid skill name (letters, digits, "
                    "_ . -, at most 64, not starting with . or -)"
                )
            skill = dataclasses.replace(skill, name=target)
            if provenance is not None:
                skill = dataclasses.replace(skill, provenance=provenance)
            needed = {_version_file(v.version) for v in skill.versions}
            needed |= {f"demos/{x}.npz" for x in skill.demos}
            missing = sorted(needed - set(members))
            if missing:
                raise BadArchiveError(f"{INDEX} names {missing[0]}, which it does not hold")
            if verify is not None:  # every version's trajectory, before anything is written
                for v in skill.versions:
                    member = _version_file(v.version)
                    _check_file(member, data := _read_member(z, members[member]))
                    _, traj = _decode_version(_load_npz(io.BytesIO(data)))
                    verify(f"L{v.version} of {target!r}", traj)
            with self._lock:
                if target in self._skills and not replace:
                    raise SkillExistsError(f"skill {target!r} exists (set replace to overwrite)")
                d = self._writable(target)
                self._unpack(z, members, needed, skill, d)
                self._skills[target] = skill
                for key in [k for k in self._cache if k[0] == target]:
                    del self._cache[key]
                return skill

    def _unpack(
        self,
        z: zipfile.ZipFile,
        members: dict[str, zipfile.ZipInfo],
        needed: set[str],
        skill: Skill,
        d: Path,
    ) -> None:
        what = f"the imported skill {skill.name!r}"
        with _staged(self.root, d, what, replace=True) as staging:
            for member in sorted(needed):
                data = _read_member(z, members[member])
                _check_file(member, data)
                with _writing(what):
                    atomic_write(staging / member, data)
            with _writing(what):
                atomic_write(staging / INDEX, skill.to_bytes())


def _parts(d: Path) -> list[Path]:
    """The parts of an upload received so far, in order."""
    return sorted(f for f in d.iterdir() if f.name.isdigit()) if d.is_dir() else []


def _b64(archive: str) -> bytes:
    try:
        return base64.b64decode(archive, validate=True)
    except (ValueError, binascii.Error) as exc:
        raise BadArchiveError(f"not base64 ({exc})") from None


def _check_sizes(z: zipfile.ZipFile) -> None:
    """Refuse a zip with too many members or bytes once uncompressed, unread."""
    infos = z.infolist()
    if len(infos) > MAX_ARCHIVE_MEMBERS:
        raise BadArchiveError(f"{len(infos)} files; at most {MAX_ARCHIVE_MEMBERS}")
    for i in infos:
        if i.file_size > MAX_MEMBER_BYTES:
            raise BadArchiveError(
                f"{i.filename!r} is {i.file_size / 2**20:.0f} MiB uncompressed; at most "
                f"{MAX_MEMBER_BYTES / 2**20:.0f} MiB (a zip bomb?)"
            )
    total = sum(i.file_size for i in infos)
    if total > MAX_UNPACKED_BYTES:
        raise BadArchiveError(f"{total / 2**20:.0f} MiB uncompressed; at most "
                         f"{MAX_UNPACKED_BYTES / 2**20:.0f} MiB (a zip bomb?)")  # fmt: skip


def _check_members(z: zipfile.ZipFile) -> dict[str, zipfile.ZipInfo]:
    """The archive's files by name: only the store's own (index, versions, demos), each
    once, none a link; folders (``demos/``) are allowed and skipped."""
    _check_sizes(z)
    out: dict[str, zipfile.ZipInfo] = {}
    for info in z.infolist():
        if stat.S_ISLNK(info.external_attr >> 16):
            raise BadArchiveError(f"member {info.filename!r} is a symbolic link")
        if info.filename == "demos/" and info.is_dir():
            continue
        if not _MEMBER.fullmatch(info.filename):
            raise BadArchiveError(f"unexpected member {info.filename!r} (a skill archive holds "
                             f"{INDEX}, vNNNN.npz and demos/dNNNN.npz)")  # fmt: skip
        if info.is_dir():
            raise BadArchiveError(f"member {info.filename!r} is a folder, not a file")
        if info.filename in out:
            raise BadArchiveError(f"member {info.filename!r} appears twice")
        out[info.filename] = info
    if INDEX not in out:
        raise BadArchiveError(f"no {INDEX}")
    return out


def _read_member(z: zipfile.ZipFile, info: zipfile.ZipInfo) -> bytes:
    """One member's bytes, at most what its header says (a lying header is refused)."""
    try:
        with z.open(info) as f:
            data = f.read(info.file_size + 1)
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, NotImplementedError,
            RuntimeError, OSError) as exc:  # fmt: skip
        raise BadArchiveError(f"{info.filename}: {exc}") from None
    if len(data) != info.file_size:
        raise BadArchiveError(f"{info.filename}: {len(data)} bytes, but its header says "
                         f"{info.file_size}")  # fmt: skip
    return data


def _check_file(member: str, data: bytes) -> None:
    """A version or demonstration file as the store writes them."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as npz:  # an npz is a zip: no bomb inside
            inner = sum(i.file_size for i in npz.infolist())
        if inner > MAX_MEMBER_BYTES:
            raise BadArchiveError(f"{member}: {inner / 2**20:.0f} MiB uncompressed; at most "
                             f"{MAX_MEMBER_BYTES / 2**20:.0f} MiB (a zip bomb?)")  # fmt: skip
        arrays = _load_npz(io.BytesIO(data))
        if member.startswith("demos/"):
            _demo_from_arrays(arrays)
        else:
            _decode_version(arrays)
    except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise BadArchiveError(f"{member}: not a LAP skill file ({exc})") from None
