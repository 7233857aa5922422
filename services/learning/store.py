"""The persisted, versioned skill store (atomic writes under ``LAP_DATA_DIR``).

Layout::

    <data>/skills/<name>/skill.json           index: settings, versions, current, redo stack
    <data>/skills/<name>/v0001.npz            L1: DMP arrays + rollout (t, y) + forcing term
    <data>/skills/<name>/demos/d0001.npz      D1, D2, ... (t, y, impedance)

Every file is written to a temporary file in the same directory, fsync'ed, and
renamed over the target (``os.replace``), then the directory is fsync'ed. A
version's ``.npz`` is written before the index that names it, so the index never
points at a missing file; a file the index does not name (a crash between the two)
is ignored on load and overwritten later. An operation is acknowledged only after
the index is on disk: killed at any moment, the store loses nothing acknowledged.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import logging
import os
import re
import shutil
import tempfile
import threading
import time
import zipfile
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lap_common.bus.messages import SkillInfo, Splice, VersionInfo
from lap_common.core.dmp import DMP
from lap_common.core.serialize import dmp_from_arrays, dmp_to_arrays
from lap_common.core.trajectory import Trajectory

log = logging.getLogger("lap.learning.store")

INDEX = "skill.json"
FORMAT = 1
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
#: Samples of the forcing term stored with each version (over u in [0, 1]).
FORCING_SAMPLES = 501
#: Versions kept decoded in memory (the rest are read from disk when asked for), so that
#: memory stays flat however many versions a skill accumulates.
CACHE_VERSIONS = 16


#: An archive to import holds at most this many files and bytes (uncompressed): an export
#: of a skill with hundreds of versions is a few tens of MB; a zip bomb is refused unread.
MAX_ARCHIVE_MEMBERS = 10_000
MAX_ARCHIVE_BYTES = 256 << 20


class StoreError(ValueError):
    """A store operation that cannot be done (unknown skill or version, bad archive)."""


def data_dir() -> Path:
    return Path(os.environ.get("LAP_DATA_DIR", "data"))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file + fsync + rename + dir fsync)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def _npz_bytes(arrays: dict[str, NDArray[Any]]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def _load_npz(path: Path) -> dict[str, NDArray[Any]]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@dataclass
class Skill:
    name: str
    created_s: float
    splice: Splice = Splice.SMOOTH
    n_kernels: int | None = None
    versions: list[VersionInfo] = field(default_factory=list)
    current: int = 1
    redo: list[int] = field(default_factory=list)
    demos: list[str] = field(default_factory=list)

    def version(self, n: int | None = None) -> VersionInfo:
        n = self.current if n is None else n
        for v in self.versions:
            if v.version == n:
                return v
        raise StoreError(f"skill {self.name!r} has no version {n}")

    def info(self) -> SkillInfo:
        cur = self.version()
        return SkillInfo(
            skill=self.name,
            version=self.current,
            duration_s=cur.duration_s,
            created_s=self.created_s,
            splice=self.splice,
            versions=tuple(self.versions),
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "name": self.name,
            "created_s": self.created_s,
            "splice": self.splice.value,
            "n_kernels": self.n_kernels,
            "current": self.current,
            "redo": self.redo,
            "demos": self.demos,
            "versions": [v.model_dump(mode="json") for v in self.versions],
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Skill:
        """Parse an index; raises ValueError (or KeyError, TypeError) when it is not one."""
        if not isinstance(data, dict):
            raise StoreError(f"a skill index is a JSON object, not {type(data).__name__}")
        if data.get("format") != FORMAT:
            raise StoreError(f"unsupported skill index format {data.get('format')!r}")
        return cls(
            name=str(data["name"]),
            created_s=float(data["created_s"]),
            splice=Splice(data.get("splice", "smooth")),
            n_kernels=data.get("n_kernels"),
            versions=[VersionInfo.model_validate(v) for v in data["versions"]],
            current=int(data["current"]),
            redo=[int(v) for v in data.get("redo", [])],
            demos=[str(d) for d in data.get("demos", [])],
        )


@dataclass(frozen=True)
class StoredVersion:
    info: VersionInfo
    dmp: DMP
    trajectory: Trajectory


class SkillStore:
    """All skills under ``root`` (default ``$LAP_DATA_DIR/skills``); thread-safe."""

    def __init__(self, root: Path | None = None) -> None:
        self.root = (root or data_dir() / "skills").resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._skills: dict[str, Skill] = {}
        #: the versions used last (least recently used first), at most CACHE_VERSIONS
        self._cache: OrderedDict[tuple[str, int], StoredVersion] = OrderedDict()
        self.reload()

    # ------------------------------------------------------------ loading

    def reload(self) -> None:
        with self._lock:
            self._skills.clear()
            self._cache.clear()
            for d in sorted(self.root.iterdir()):
                if d.name.startswith("."):  # an interrupted delete or import: finish it
                    shutil.rmtree(d, ignore_errors=True)
                    continue
                index = d / INDEX
                if not d.is_dir() or not index.exists():
                    continue
                for tmp in d.rglob(".*.tmp"):  # an atomic write interrupted by a crash
                    tmp.unlink(missing_ok=True)
                try:
                    skill = Skill.from_json(json.loads(index.read_text("utf-8")))
                except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
                    log.error("skipping %s: %s", index, exc)
                    continue
                self._skills[skill.name] = skill
            log.info("store %s: %d skill(s)", self.root, len(self._skills))

    def _dir(self, name: str) -> Path:
        if not _NAME.match(name):
            raise StoreError(f"{name!r} is not a valid skill name")
        return self.root / name

    def _save_index(self, skill: Skill) -> None:
        data = json.dumps(skill.to_json(), indent=1).encode("utf-8")
        atomic_write(self._dir(skill.name) / INDEX, data)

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
                raise StoreError(f"no skill named {name!r}") from None

    def infos(self) -> list[SkillInfo]:
        with self._lock:
            return [self._skills[n].info() for n in sorted(self._skills)]

    def get(self, name: str, version: int | None = None) -> StoredVersion:
        with self._lock:
            skill = self.skill(name)
            info = skill.version(version)
            key = (name, info.version)
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
            arrays = _load_npz(self._dir(name) / f"v{info.version:04d}.npz")
            dmp_arrays = {k[4:]: v for k, v in arrays.items() if k.startswith("dmp/")}
            out = StoredVersion(
                info, dmp_from_arrays(dmp_arrays), Trajectory(arrays["traj/t"], arrays["traj/y"])
            )
            self._remember(key, out)
            return out

    def _remember(self, key: tuple[str, int], version: StoredVersion) -> None:
        """Keep ``version`` in the bounded cache (the least recently used one goes)."""
        self._cache[key] = version
        self._cache.move_to_end(key)
        while len(self._cache) > CACHE_VERSIONS:
            self._cache.popitem(last=False)

    def demonstration(self, name: str, demo_id: str) -> Trajectory:
        path = self._dir(name) / "demos" / f"{demo_id}.npz"
        try:
            a = _load_npz(path)
        except FileNotFoundError:
            raise StoreError(f"skill {name!r} has no demonstration {demo_id!r}") from None
        imp = a["impedance"].astype(bool) if "impedance" in a else None
        return Trajectory(a["t"], a["y"], imp)

    # ------------------------------------------------------------ writes

    def add_demonstration(
        self, name: str, traj: Trajectory, kind: str, save_index: bool = True
    ) -> str:
        """Persist a demonstration (D1, D2, ...) of skill ``name``; returns its id.

        ``save_index=False``: the caller writes the index next (one fsync fewer)."""
        with self._lock:
            skill = self._skills.get(name)
            existing = set(skill.demos) if skill else set()
            ddir = self._dir(name) / "demos"
            ddir.mkdir(parents=True, exist_ok=True)
            n = len(existing) + 1
            while f"d{n:04d}" in existing or (ddir / f"d{n:04d}.npz").exists():
                n += 1
            demo_id = f"d{n:04d}"
            arrays: dict[str, NDArray[Any]] = {"t": traj.t, "y": traj.y}
            if traj.impedance is not None:
                arrays["impedance"] = traj.impedance.astype(np.uint8)
            arrays["kind"] = np.frombuffer(kind.encode(), dtype=np.uint8).copy()
            atomic_write(ddir / f"{demo_id}.npz", _npz_bytes(arrays))
            if skill is not None:
                skill.demos.append(demo_id)
                if save_index:
                    self._save_index(skill)
            return demo_id

    def _write_version(self, name: str, info: VersionInfo, dmp: DMP, traj: Trajectory) -> None:
        arrays = {f"dmp/{k}": v for k, v in dmp_to_arrays(dmp).items()}
        arrays["traj/t"] = traj.t
        arrays["traj/y"] = traj.y
        u = np.linspace(0.0, 1.0, FORCING_SAMPLES)
        arrays["forcing/u"] = u
        arrays["forcing/f"] = dmp.forcing_term(u)
        atomic_write(self._dir(name) / f"v{info.version:04d}.npz", _npz_bytes(arrays))
        self._remember((name, info.version), StoredVersion(info, dmp, traj))

    def create(
        self,
        name: str,
        dmp: DMP,
        traj: Trajectory,
        info: VersionInfo,
        splice: Splice = Splice.SMOOTH,
        n_kernels: int | None = None,
        demo_id: str | None = None,
    ) -> Skill:
        """A new skill with L1, or a new L1 appended to an existing skill (re-teaching)."""
        with self._lock:
            skill = self._skills.get(name)
            if skill is None:
                skill = Skill(name, time.time(), splice, n_kernels, demos=[])
                if demo_id is not None:
                    skill.demos.append(demo_id)
                number = 1
            else:
                number = max(v.version for v in skill.versions) + 1
                if demo_id is not None and demo_id not in skill.demos:
                    skill.demos.append(demo_id)
            info = info.model_copy(update={"version": number})
            self._write_version(name, info, dmp, traj)
            new = Skill(
                name,
                skill.created_s,
                splice if number == 1 else skill.splice,
                n_kernels if number == 1 else skill.n_kernels,
                [*skill.versions, info],
                number,
                [],
                list(skill.demos),
            )
            self._save_index(new)
            self._skills[name] = new
            return new

    def add_version(self, name: str, dmp: DMP, traj: Trajectory, info: VersionInfo) -> VersionInfo:
        """Append L(n+1) and make it current (the redo stack is cleared)."""
        with self._lock:
            skill = self.skill(name)
            number = max(v.version for v in skill.versions) + 1
            info = info.model_copy(update={"version": number})
            self._write_version(name, info, dmp, traj)
            skill.versions.append(info)
            skill.current = number
            skill.redo = []
            self._save_index(skill)
            return info

    def accept(self, name: str) -> VersionInfo:
        with self._lock:
            skill = self.skill(name)
            cur = skill.version()
            new = cur.model_copy(update={"accepted": True})
            skill.versions = [new if v.version == cur.version else v for v in skill.versions]
            skill.redo = []
            self._save_index(skill)
            return new

    def undo(self, name: str) -> VersionInfo:
        with self._lock:
            skill = self.skill(name)
            cur = skill.version()
            if cur.parent is None:
                raise StoreError(f"skill {name!r}: nothing to undo (L{cur.version} is learned)")
            skill.redo.append(cur.version)
            skill.current = cur.parent
            self._save_index(skill)
            return skill.version()

    def redo(self, name: str) -> VersionInfo:
        with self._lock:
            skill = self.skill(name)
            if not skill.redo:
                raise StoreError(f"skill {name!r}: nothing to redo")
            skill.current = skill.redo.pop()
            self._save_index(skill)
            return skill.version()

    def configure(self, name: str, splice: Splice | None) -> Skill:
        with self._lock:
            skill = self.skill(name)
            if splice is not None:
                skill.splice = splice
            self._save_index(skill)
            return skill

    def delete(self, name: str) -> None:
        with self._lock:
            self.skill(name)
            d = self._dir(name)
            # rename first (atomic), then remove: a crash leaves no half-deleted skill
            trash = self.root / f".deleted-{name}-{os.getpid()}-{time.monotonic_ns()}"
            os.replace(d, trash)
            _fsync_dir(self.root)
            del self._skills[name]
            for key in [k for k in self._cache if k[0] == name]:
                del self._cache[key]
            shutil.rmtree(trash, ignore_errors=True)

    def export(self, name: str) -> str:
        """The skill's directory as a zip archive, base64."""
        with self._lock:
            self.skill(name)
            d = self._dir(name)
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
                for f in sorted(d.rglob("*")):
                    if f.is_file() and not f.name.startswith("."):
                        z.write(f, f.relative_to(d).as_posix())
            return base64.b64encode(buf.getvalue()).decode("ascii")

    def import_(self, archive: str, name: str | None = None, replace: bool = False) -> Skill:
        try:
            raw = base64.b64decode(archive, validate=True)
            z = zipfile.ZipFile(io.BytesIO(raw))
        except (ValueError, zipfile.BadZipFile) as exc:
            raise StoreError(f"archive: not a base64 zip archive ({exc})") from None
        with z:
            members = z.namelist()
            if INDEX not in members:
                raise StoreError(f"archive: no {INDEX}")
            for m in members:
                if m.startswith("/") or ".." in Path(m).parts:
                    raise StoreError(f"archive: unsafe member {m!r}")
            _check_sizes(z, "archive")
            try:
                skill = Skill.from_json(json.loads(z.read(INDEX)))
                _check_index(skill)
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise StoreError(f"archive: bad {INDEX} ({exc})") from None
            skill.name = name or skill.name
            with self._lock:
                if skill.name in self._skills and not replace:
                    raise StoreError(f"skill {skill.name!r} exists (set replace to overwrite)")
                d = self._dir(skill.name)
                staging = Path(tempfile.mkdtemp(prefix=f".import-{skill.name}-", dir=self.root))
                for m in members:
                    if m == INDEX or m.endswith("/"):
                        continue
                    target = staging / m
                    target.parent.mkdir(parents=True, exist_ok=True)
                    target.write_bytes(z.read(m))
                atomic_write(staging / INDEX, json.dumps(skill.to_json(), indent=1).encode())
                # validate every version before it becomes visible
                for v in skill.versions:
                    try:
                        path = staging / f"v{v.version:04d}.npz"
                        with zipfile.ZipFile(path) as npz:  # an npz is a zip: no bomb inside
                            _check_sizes(npz, f"version {v.version}")
                        a = _load_npz(path)
                        dmp_from_arrays({k[4:]: x for k, x in a.items() if k.startswith("dmp/")})
                        Trajectory(a["traj/t"], a["traj/y"])
                    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
                        shutil.rmtree(staging, ignore_errors=True)
                        raise StoreError(f"archive: version {v.version}: {exc}") from None
                if d.exists():
                    trash = self.root / f".deleted-{skill.name}-{time.monotonic_ns()}"
                    os.replace(d, trash)
                    shutil.rmtree(trash, ignore_errors=True)
                os.replace(staging, d)
                _fsync_dir(self.root)
                self._skills[skill.name] = skill
                for key in [k for k in self._cache if k[0] == skill.name]:
                    del self._cache[key]
                return skill


def _check_sizes(z: zipfile.ZipFile, what: str) -> None:
    """Refuse a zip with too many members or too many bytes once uncompressed, unread."""
    infos = z.infolist()
    if len(infos) > MAX_ARCHIVE_MEMBERS:
        raise StoreError(f"{what}: {len(infos)} files; at most {MAX_ARCHIVE_MEMBERS}")
    total = sum(i.file_size for i in infos)
    if total > MAX_ARCHIVE_BYTES:
        raise StoreError(
            f"{what}: {total / 2**20:.0f} MiB uncompressed; at most "
            f"{MAX_ARCHIVE_BYTES / 2**20:.0f} MiB (a zip bomb?)"
        )


def _check_index(skill: Skill) -> None:
    """Every version the index points at (current, redo, parents) is in it."""
    numbers = {v.version for v in skill.versions}
    if not numbers:
        raise StoreError("no versions")
    for what, n in [
        ("current", skill.current),
        *(("redo", r) for r in skill.redo),
        *(("parent", v.parent) for v in skill.versions if v.parent is not None),
    ]:
        if n not in numbers:
            raise StoreError(f"{what} version {n} is not among the versions {sorted(numbers)}")
