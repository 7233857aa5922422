"""The skill library's payloads: pure checks that a release is what its provenance says.

Shared by the library service (on publish) and a cell's learning service (on fetch), so
both refuse the same things with the same words. No Zenoh, no files: functions over a
:class:`~lap_common.bus.messages.SkillProvenance` and the archive's bytes, raising
:class:`ReleaseError` naming the problem.

What is checked here: the key's cell and skill are the provenance's (a release cannot be
put under another cell's or skill's name: the access control lets a cell's learning
service publish only under its own cell, and this makes the payload agree with the key);
the archive has the size and SHA-256 the provenance gives; the lineage is a chain from a
learned L1 to the published version, which is accepted; the archive is a zip of a skill
store's files, within bounds, whose index names that skill, that current version and
exactly the lineage's versions, and each version file of the lineage is an ``.npz`` whose
trajectory (``traj/t``, ``traj/y``, ``traj/orientation``) is one any trajectory message
must be (:class:`~lap_common.bus.messages.TrajectoryMsg`: finite, time increasing from
0, within the bounds of samples, duration and ±100 m) with x, y, z positions (a release
is kept for ever: a broken one would stay in the library). What is not: checking each
trajectory against a robot's reach, joint ranges and workspace, which depend on the robot
and which the receiving cell does when it imports (the same checks as ``lap skills
import``): the library runs no robot.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import io
import json
import re
import zipfile
from typing import Any

import numpy as np
from pydantic import ValidationError

from lap_common.bus import messages as msgs
from lap_common.bus.messages import MAX_LIBRARY_ARCHIVE_BYTES, SkillProvenance

#: The files of a skill archive (the store's: its index, versions, demonstrations).
MEMBER = re.compile(r"skill\.json|v[0-9]{4,6}\.npz|demos/d[0-9]{4,6}\.npz")
#: An archive holds at most this many files, this many bytes once unpacked.
MAX_MEMBERS = 10_000
MAX_UNPACKED_BYTES = 4 * MAX_LIBRARY_ARCHIVE_BYTES
#: The largest index read, bytes.
MAX_INDEX_BYTES = 16 << 20
#: The time stamp every member of a library archive carries, so that the same content
#: gives the same bytes (and the same SHA-256) whenever it is packed.
ZIP_TIME = (1980, 1, 1, 0, 0, 0)


class ReleaseError(ValueError):
    """A release that is not what its provenance (or its key) says."""

    @property
    def field(self) -> str:
        """What is wrong, as its message begins: ``provenance.source_cell``, ``archive``, ...
        (``provenance`` when it names no field)."""
        head = str(self).split(":", 1)[0]
        return head if head.startswith(("provenance", "archive")) and " " not in head else (
            "provenance")  # fmt: skip


def content_sha256(raw: bytes) -> str:
    return hashlib.sha256(raw).hexdigest()


def decode_archive(text: str) -> bytes:
    """The archive's bytes from base64, at most :data:`MAX_LIBRARY_ARCHIVE_BYTES`."""
    try:
        raw = base64.b64decode(text, validate=True)
    except (ValueError, binascii.Error) as exc:
        raise ReleaseError(f"archive: not base64 ({exc})") from None
    if len(raw) > MAX_LIBRARY_ARCHIVE_BYTES:
        raise ReleaseError(
            f"archive: {len(raw)} bytes; the library holds at most {MAX_LIBRARY_ARCHIVE_BYTES}"
        )
    return raw


def check_release(prov: SkillProvenance, raw: bytes, cell: str, skill: str) -> None:
    """``raw`` is the release ``prov`` describes, of ``skill`` of ``cell`` (the key's);
    else :class:`ReleaseError` naming the first problem."""
    if prov.source_cell != cell:
        raise ReleaseError(
            f"provenance.source_cell: {prov.source_cell!r}, but the release is of cell "
            f"{cell!r} (its key): a release is published under its own cell only"
        )
    if prov.skill != skill:
        raise ReleaseError(
            f"provenance.skill: {prov.skill!r}, but the release is of skill {skill!r} (its key)"
        )
    if len(raw) != prov.archive_bytes:
        raise ReleaseError(
            f"archive: {len(raw)} bytes, but provenance.archive_bytes says {prov.archive_bytes}"
        )
    digest = content_sha256(raw)
    if digest != prov.content_sha256:
        raise ReleaseError(
            f"archive: SHA-256 {digest}, but provenance.content_sha256 says "
            f"{prov.content_sha256} (altered on the way?)"
        )
    check_lineage(prov)
    check_index(prov, raw)


def check_lineage(prov: SkillProvenance) -> None:
    """The lineage runs from a learned L1 (no parent) to the published version, each
    version the parent of the next; the published version is accepted."""
    first, last = prov.lineage[0], prov.lineage[-1]
    if first.parent is not None:
        raise ReleaseError(
            f"provenance.lineage: starts at L{first.version}, adapted from L{first.parent}; "
            "a lineage starts at a learned L1"
        )
    for prev, v in zip(prov.lineage, prov.lineage[1:], strict=False):
        if v.parent != prev.version:
            raise ReleaseError(
                f"provenance.lineage: L{v.version} follows L{prev.version} but its parent is "
                f"{'none' if v.parent is None else f'L{v.parent}'}"
            )
    if last.version != prov.version:
        raise ReleaseError(
            f"provenance.lineage: ends at L{last.version}, but the published version is "
            f"L{prov.version}"
        )
    if not last.accepted:
        raise ReleaseError(
            f"provenance: L{prov.version} is not accepted; only accepted versions are published"
        )


def check_index(prov: SkillProvenance, raw: bytes) -> None:
    """The archive is a zip of a skill store's files whose index (``skill.json``) names
    ``prov``'s skill, its version as current, and exactly the lineage's versions."""
    try:
        z = zipfile.ZipFile(io.BytesIO(raw))
    except (zipfile.BadZipFile, ValueError, EOFError) as exc:
        raise ReleaseError(f"archive: not a zip archive ({exc})") from None
    with z:
        infos = z.infolist()
        if len(infos) > MAX_MEMBERS:
            raise ReleaseError(f"archive: {len(infos)} files; at most {MAX_MEMBERS}")
        if sum(i.file_size for i in infos) > MAX_UNPACKED_BYTES:
            raise ReleaseError(f"archive: more than {MAX_UNPACKED_BYTES} bytes unpacked")
        names = [i.filename for i in infos]
        bad = [n for n in names if not MEMBER.fullmatch(n)]
        if bad:
            raise ReleaseError(f"archive: unexpected member {bad[0][:200]!r} (a skill archive "
                               "holds skill.json, vNNNN.npz and demos/dNNNN.npz)")  # fmt: skip
        if len(set(names)) != len(names):
            raise ReleaseError("archive: a member appears twice")
        if "skill.json" not in names:
            raise ReleaseError("archive: no skill.json")
        info = z.getinfo("skill.json")
        if info.file_size > MAX_INDEX_BYTES:
            raise ReleaseError(f"archive: skill.json is {info.file_size} bytes; at most "
                               f"{MAX_INDEX_BYTES}")  # fmt: skip
        try:
            index = json.loads(z.read(info))
        except (ValueError, RecursionError, zipfile.BadZipFile, OSError) as exc:
            raise ReleaseError(f"archive: skill.json is not JSON ({str(exc)[:200]})") from None
    if not isinstance(index, dict):
        raise ReleaseError("archive: skill.json is not a JSON object")
    if index.get("name") != prov.skill:
        raise ReleaseError(f"archive: skill.json names the skill {str(index.get('name'))[:80]!r}, "
                           f"not {prov.skill!r}")  # fmt: skip
    if index.get("current") != prov.version:
        raise ReleaseError(f"archive: its current version is {str(index.get('current'))[:20]}, "
                           f"not the published L{prov.version}")  # fmt: skip
    versions = index.get("versions")
    numbers: list[object] | None = None
    if isinstance(versions, list):
        numbers = [v.get("version") if isinstance(v, dict) else None for v in versions]
        numbers.sort(key=str)
    wanted = sorted(v.version for v in prov.lineage)
    if numbers != sorted(wanted, key=str):
        raise ReleaseError(f"archive: holds the versions {str(numbers)[:200]}, but the lineage is "
                           f"{wanted}")  # fmt: skip
    missing = [f"v{n:04d}.npz" for n in wanted if f"v{n:04d}.npz" not in names]
    if missing:
        raise ReleaseError(f"archive: {missing[0]} (a version of the lineage) is missing")
    with zipfile.ZipFile(io.BytesIO(raw)) as z:
        for n in wanted:
            member = f"v{n:04d}.npz"
            try:
                data = z.read(member)
            except (zipfile.BadZipFile, ValueError, EOFError, OSError) as exc:
                raise ReleaseError(f"archive: {member} cannot be read ({exc})") from None
            check_version_file(f"archive: {member} (L{n})", data)


#: The arrays of a version file the library reads (its trajectory); the others are the
#: cells' (the DMP, the forcing term).
TRAJECTORY_ARRAYS = ("traj/t", "traj/y", "traj/orientation")


def _npy(what: str, data: bytes) -> np.ndarray[Any, Any]:
    """A float64 array from the bytes of an ``.npy``, its header checked against its size
    before anything is allocated (a header may claim any shape), never unpickled."""
    f = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except (ValueError, EOFError, SyntaxError) as exc:
        raise ReleaseError(f"{what}: not an .npy array ({str(exc)[:200]})") from None
    if dtype != np.dtype("<f8"):
        raise ReleaseError(f"{what}: dtype {str(dtype)[:40]}; a trajectory is float64 (<f8)")
    count = 1
    for d in shape:
        count *= int(d)
    body = len(data) - f.tell()
    if count * 8 != body:
        raise ReleaseError(f"{what}: its header says shape {tuple(shape)} ({count * 8} bytes), "
                           f"it holds {body} bytes")  # fmt: skip
    arr = np.frombuffer(data, dtype="<f8", count=count, offset=f.tell())
    return arr.reshape(shape, order="F" if fortran else "C")


def check_version_file(what: str, data: bytes) -> None:
    """``data`` is a version file (``vNNNN.npz``) whose trajectory is a valid
    :class:`~lap_common.bus.messages.TrajectoryMsg` of x, y, z positions; else
    :class:`ReleaseError` naming ``what`` and the problem."""
    try:
        z = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, ValueError, EOFError) as exc:
        raise ReleaseError(f"{what}: not an .npz file ({exc})") from None
    arrays: dict[str, np.ndarray[Any, Any]] = {}
    with z:
        infos = z.infolist()
        if len(infos) > MAX_MEMBERS or sum(i.file_size for i in infos) > MAX_UNPACKED_BYTES:
            raise ReleaseError(f"{what}: more than {MAX_MEMBERS} arrays or "
                               f"{MAX_UNPACKED_BYTES} bytes unpacked")  # fmt: skip
        names = {i.filename for i in infos}
        for key in TRAJECTORY_ARRAYS:
            if f"{key}.npy" not in names:
                continue
            try:
                raw = z.read(f"{key}.npy")
            except (zipfile.BadZipFile, ValueError, EOFError, OSError) as exc:
                raise ReleaseError(f"{what}: {key} cannot be read ({exc})") from None
            arrays[key] = _npy(f"{what}: {key}", raw)
    for key in TRAJECTORY_ARRAYS[:2]:
        if key not in arrays:
            raise ReleaseError(f"{what}: holds no {key} (a version's trajectory)")
    encoded: dict[str, msgs.SampleFloat64Array] = {}
    kinds = {"traj/y": msgs.PositionArray, "traj/orientation": msgs.OrientationArray}
    for key, arr in arrays.items():
        kind = kinds.get(key, msgs.SampleFloat64Array)
        try:
            encoded[key] = kind.encode(arr)  # finite, at most 4 dimensions
        except ValueError as exc:
            raise ReleaseError(f"{what}: {key}: {exc}") from None
    try:
        msgs.TrajectoryMsg(t=encoded["traj/t"], y=encoded["traj/y"],
                           orientation=encoded.get("traj/orientation"))  # fmt: skip
    except ValidationError as exc:
        text = msgs.describe_error(exc)[0].replace("Value error, ", "")
        raise ReleaseError(f"{what}: its trajectory is no valid trajectory: {text}") from None
    y = arrays["traj/y"]
    if y.shape[1] != 3:
        raise ReleaseError(f"{what}: its trajectory has {y.shape[1]} position columns; a "
                           "skill's path is x, y, z (3)")  # fmt: skip


def pack(files: dict[str, bytes]) -> bytes:
    """A deterministic zip of ``files`` (name → bytes, packed in name order, fixed time
    stamps): the same content gives the same bytes."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name in sorted(files):
            info = zipfile.ZipInfo(name, date_time=ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, files[name])
    return buf.getvalue()
