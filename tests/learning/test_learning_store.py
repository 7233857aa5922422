"""The skill store: versions, accept / undo / redo, atomic files, reload, export / import."""

from __future__ import annotations

import base64
import io
import json
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest

from lap_common.bus.files import atomic_write
from lap_common.bus.messages import Splice
from lap_common.core.examples import EightSpec, eight_correction, eight_demo
from lap_common.core.trajectory import Trajectory
from services.learning import logic
from services.learning.store import SkillStore, StoreError


@pytest.fixture(scope="module")
def data() -> tuple[logic.Learned, logic.Adapted]:
    spec = EightSpec(duration_s=5.0, rate_hz=250.0)
    d1 = eight_demo(spec)
    d2, _ = eight_correction(spec)
    l1 = logic.learn_version(d1, "d0001")
    l2 = logic.adapt_version(l1.dmp, 1, d2, "d0002", Splice.SMOOTH)
    return l1, l2


def _fill(store: SkillStore, data: tuple[logic.Learned, logic.Adapted]) -> None:
    l1, l2 = data
    store.create("eight", l1.dmp, l1.trajectory, l1.info, splice=Splice.HARD)
    store.add_version("eight", l2.dmp, l2.trajectory, l2.info)


def test_versions_move_and_survive_a_reload(
    tmp_path: Path, data: tuple[logic.Learned, logic.Adapted]
) -> None:
    store = SkillStore(tmp_path)
    _fill(store, data)
    skill = store.skill("eight")
    assert [v.version for v in skill.versions] == [1, 2]
    assert skill.current == 2 and skill.splice == Splice.HARD
    assert skill.versions[1].parent == 1 and skill.versions[1].segment is not None
    assert store.undo("eight").version == 1
    with pytest.raises(StoreError, match="nothing to undo"):
        store.undo("eight")
    assert store.redo("eight").version == 2
    with pytest.raises(StoreError, match="nothing to redo"):
        store.redo("eight")
    assert store.accept("eight").accepted
    before = store.get("eight", 2)
    again = SkillStore(tmp_path)  # a restart
    assert again.names() == ["eight"]
    assert again.skill("eight").to_json() == store.skill("eight").to_json()
    after = again.get("eight", 2)
    np.testing.assert_array_equal(after.trajectory.y, before.trajectory.y)
    np.testing.assert_allclose(after.dmp.rollout().y, before.dmp.rollout().y, atol=1e-12, rtol=0)
    with pytest.raises(StoreError, match="no version 7"):
        again.get("eight", 7)
    with pytest.raises(StoreError, match="no skill named 'nope'"):
        again.get("nope")


def test_a_crash_between_files_leaves_the_acknowledged_state(
    tmp_path: Path, data: tuple[logic.Learned, logic.Adapted]
) -> None:
    store = SkillStore(tmp_path)
    l1, _ = data
    store.create("eight", l1.dmp, l1.trajectory, l1.info)
    d = tmp_path / "eight"
    # a version file written but its index update never happened, plus stray temp files
    (d / "v0002.npz").write_bytes(b"half a file")
    (d / ".skill.json.123.tmp").write_text("{")
    (tmp_path / ".deleted-old-1-2").mkdir()
    (tmp_path / ".deleted-old-1-2" / "skill.json").write_text("{}")
    again = SkillStore(tmp_path)
    assert again.names() == ["eight"]
    assert [v.version for v in again.skill("eight").versions] == [1]
    assert not (tmp_path / ".deleted-old-1-2").exists()
    again.add_version("eight", l1.dmp, l1.trajectory, l1.info.model_copy(update={"parent": 1}))
    assert SkillStore(tmp_path).get("eight", 2).info.parent == 1


def test_atomic_write_replaces_whole_files(tmp_path: Path) -> None:
    p = tmp_path / "a" / "f.json"
    atomic_write(p, b'{"x": 1}')
    atomic_write(p, b'{"x": 2}')
    assert json.loads(p.read_text()) == {"x": 2}
    assert [f.name for f in p.parent.iterdir()] == ["f.json"]


def test_export_import_delete(tmp_path: Path, data: tuple[logic.Learned, logic.Adapted]) -> None:
    store = SkillStore(tmp_path / "one")
    _fill(store, data)
    store.add_demonstration("eight", data[0].trajectory, "D1")
    archive = store.export("eight")
    other = SkillStore(tmp_path / "two")
    other.import_(archive)
    other.import_(archive, name="copy")
    assert other.names() == ["copy", "eight"]
    with pytest.raises(StoreError, match="exists"):
        other.import_(archive)
    np.testing.assert_array_equal(
        other.get("copy", 2).trajectory.y, store.get("eight", 2).trajectory.y
    )
    assert other.demonstration("copy", "d0001").n == data[0].trajectory.n
    with pytest.raises(StoreError, match="not a LAP archive: not a zip"):
        other.import_("bm90IGEgemlw")
    other.delete("eight")
    assert SkillStore(tmp_path / "two").names() == ["copy"]
    with pytest.raises(StoreError, match="no skill"):
        other.delete("eight")


def test_memory_holds_a_bounded_number_of_versions(
    tmp_path: Path, data: tuple[logic.Learned, logic.Adapted]
) -> None:
    from services.learning.store import CACHE_VERSIONS

    store = SkillStore(tmp_path)
    _fill(store, data)
    l2 = data[1]
    for _ in range(CACHE_VERSIONS + 8):  # each becomes the next version number
        store.add_version("eight", l2.dmp, l2.trajectory, l2.info)
    assert len(store._cache) == CACHE_VERSIONS
    first = store.get("eight", 1)  # long evicted: read back from disk, exactly
    np.testing.assert_array_equal(first.trajectory.y, data[0].trajectory.y)


def test_a_reload_removes_what_an_interrupted_write_left(
    tmp_path: Path, data: tuple[logic.Learned, logic.Adapted]
) -> None:
    store = SkillStore(tmp_path)
    _fill(store, data)
    leftover = tmp_path / "eight" / ".v0003.npz.abc123.tmp"  # as atomic_write names them
    leftover.write_bytes(b"half a file")
    again = SkillStore(tmp_path)
    assert not leftover.exists()
    assert [v.version for v in again.skill("eight").versions] == [1, 2]


# ---------------------------------------------------------------- issue 17: V1, D3, D4


def _zip(members: dict[str, bytes], links: tuple[str, ...] = ()) -> str:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            info = zipfile.ZipInfo(name)
            if name in links:
                info.external_attr = (stat.S_IFLNK | 0o777) << 16
            z.writestr(info, data)
    return base64.b64encode(buf.getvalue()).decode()


def _members(archive: str) -> dict[str, bytes]:
    z = zipfile.ZipFile(io.BytesIO(base64.b64decode(archive)))
    return {i.filename: z.read(i) for i in z.infolist()}


def _lying(archive: str, member: str, size: int) -> str:
    """The archive with ``member``'s size header rewritten to ``size`` bytes."""
    buf = io.BytesIO(base64.b64decode(archive))
    with zipfile.ZipFile(buf, "a") as z:
        z.getinfo(member).file_size = size
        z._didModify = True  # rewrite the central directory with the lie
    return base64.b64encode(buf.getvalue()).decode()


def test_d4_bad_archives_are_not_lap_archives_and_leave_nothing(
    tmp_path: Path, data: tuple[logic.Learned, logic.Adapted]
) -> None:
    store = SkillStore(tmp_path / "one")
    _fill(store, data)
    good = store.export("eight")
    files = _members(good)
    index = files["skill.json"]
    other = SkillStore(tmp_path / "two")
    cases = {
        "a lying size header": (_lying(good, "v0002.npz", 1000), "v0002.npz: "),
        "a file as a folder": (_zip({**files, "v0001.npz/x": b"x"}), "unexpected member"),
        "a file under a file": (_zip({**files, "demos": b"x"}), "unexpected member 'demos'"),
        "a symlinked folder": (_zip({"demos/": b"/etc", **files}, links=("demos/",)),
                               "member 'demos/' is a symbolic link"),
        "deeply nested JSON": (_zip({**files, "skill.json": b"[" * 200_000 + b"]" * 200_000}),
                               "skill.json: nested too deeply"),
        "a traversal": (_zip({**files, "../../x.npz": b"x"}), "unexpected member"),
        "a missing version": (_zip({k: v for k, v in files.items() if k != "v0001.npz"}),
                              "skill.json names v0001.npz, which it does not hold"),
        "a pickled npz": (_zip({**files, "v0001.npz": _pickled()}),
                          "v0001.npz: not a LAP skill file"),
        "not base64": ("no base64!", "not base64"),
    }  # fmt: skip
    for what, (archive, text) in cases.items():
        with pytest.raises(StoreError) as info:
            other.import_(archive, "x")
        assert str(info.value).startswith("not a LAP archive: "), what
        assert text in str(info.value), (what, str(info.value))
        assert list(other.root.iterdir()) == [], what  # no .import-* left behind
    assert index in files.values() and other.names() == []
    other.import_(good, "x")  # the good one still imports
    assert other.names() == ["x"]


def _pickled() -> bytes:
    buf = io.BytesIO()
    np.savez(buf, x=np.array([object()], dtype=object))
    return buf.getvalue()


def test_v1_names_are_checked_by_a_full_match_before_anything_is_written(
    tmp_path: Path, data: tuple[logic.Learned, logic.Adapted]
) -> None:
    store = SkillStore(tmp_path)
    _fill(store, data)
    index = json.loads(_members(store.export("eight"))["skill.json"])
    index["name"] = "evil\n"
    archive = _zip({**_members(store.export("eight")), "skill.json": json.dumps(index).encode()})
    with pytest.raises(StoreError, match=r"^'evil\\n' is not a valid skill name"):
        store.import_(archive)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eight"]
    l1 = data[0]
    for bad in ("evil\n", "a/b", ".hidden", "x" * 65, ""):
        with pytest.raises(StoreError, match="not a valid skill name"):
            store.create(bad, l1.dmp, l1.trajectory, l1.info)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eight"]
    # one definition: keys, recordings and messages use it too
    from lap_common.bus import keys, recording
    from lap_common.bus.messages import Name, is_name

    assert not is_name("evil\n") and is_name("evil")
    with pytest.raises(ValueError, match="not a valid name"):
        keys.robot_execution("evil\n")
    with pytest.raises(ValueError, match="session id"):
        recording.check_session_id("evil\n")
    from pydantic import TypeAdapter, ValidationError

    with pytest.raises(ValidationError):
        TypeAdapter(Name).validate_python("evil\n")
    # a folder of that name (as the old bug left it) is quarantined, never fatal
    (tmp_path / "evil\n").mkdir()
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "skill.json").write_text('{"format": 1, "name": "broken"}')
    (tmp_path / "stray.txt").write_text("x")
    again = SkillStore(tmp_path)
    assert again.names() == ["eight"]
    assert {d.folder: d.problem.split(" (")[0] for d in again.damaged()} == {
        "'evil\\n'": "not a valid skill name",
        "broken": "skill.json: no 'created_s'",
        "stray.txt": "not a folder",
    }


def _big_skill(store: SkillStore, data: tuple[logic.Learned, logic.Adapted], mib: int) -> None:
    """A skill whose export is about ``mib`` MiB zipped: versions with long, noisy (so
    incompressible) demonstrations, as many adaptation runs of a long skill make."""
    l1, l2 = data
    store.create("big", l1.dmp, l1.trajectory, l1.info)
    rng = np.random.default_rng(1)
    n = 100_000  # 3.2 MB of float64 (t, x, y, z) per demonstration
    t = np.linspace(0.0, 200.0, n)
    for _ in range(max(1, mib * 2**20 // (4 * 8 * n))):
        y = np.asarray(l1.trajectory.y[0]) + rng.normal(0.0, 1e-3, (n, 3))
        store.add_version("big", l2.dmp, l2.trajectory, l2.info, demo=Trajectory(t, y))


def test_d3_uploads_in_parts_come_in_order_and_are_bounded(
    tmp_path: Path, data: tuple[logic.Learned, logic.Adapted], monkeypatch: pytest.MonkeyPatch
) -> None:
    from services.learning import store as store_module

    store = SkillStore(tmp_path / "one")
    _fill(store, data)
    raw = base64.b64decode(store.export("eight"))
    other = SkillStore(tmp_path / "two")
    third = len(raw) // 3 + 1
    parts = [base64.b64encode(raw[i : i + third]).decode() for i in range(0, len(raw), third)]
    assert len(parts) == 3
    with pytest.raises(StoreError, match="part 1 out of order"):
        other.upload_part("u", 1, parts[1])
    assert other.upload_part("u", 0, parts[0]) == third
    with pytest.raises(StoreError, match=r"part 2 out of order \(expected part 1"):
        other.upload_part("u", 2, parts[2])
    other.upload_part("u", 1, parts[1])
    other.upload_part("u", 2, parts[2])
    assert other.import_upload("u", "copy").versions == store.skill("eight").versions
    assert [p.name for p in other.root.iterdir()] == ["copy"]  # the upload is gone
    with pytest.raises(StoreError, match="no upload 'u'"):
        other.import_upload("u")
    monkeypatch.setattr(store_module, "MAX_ARCHIVE_BYTES", 2 * third)
    other.upload_part("v", 0, parts[0])
    other.upload_part("v", 1, parts[1])
    with pytest.raises(StoreError, match="not a LAP archive: more than"):
        other.upload_part("v", 2, parts[2])
    assert [p.name for p in other.root.iterdir()] == ["copy"]
    with pytest.raises(StoreError, match="not a valid upload id"):
        other.upload_part("../x", 0, parts[0])


def test_d3_export_refuses_what_import_would_refuse(
    tmp_path: Path, data: tuple[logic.Learned, logic.Adapted], monkeypatch: pytest.MonkeyPatch
) -> None:
    from lap_common.bus import messages as m
    from services.learning import store as store_module

    store = SkillStore(tmp_path)
    _big_skill(store, data, 4)
    monkeypatch.setattr(store_module, "MAX_ARCHIVE_BYTES", 2 << 20)
    with pytest.raises(StoreError, match=r"too big to export: .* MiB zipped; import reads at"):
        store.export("big")
    # a part's base64 fits the schema, and a part's request the key's payload limit
    from lap_common.bus import keys

    b64 = (m.ARCHIVE_PART_BYTES + 2) // 3 * 4
    assert m.ImportSkillRequest.model_fields["archive"].metadata[0].max_length == b64
    assert b64 + 4096 < keys.qos_for(keys.LEARNING_COMMAND).max_bytes


def test_d4_disk_full_is_named_and_changes_nothing(
    tmp_path: Path, data: tuple[logic.Learned, logic.Adapted], monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno
    import os

    store = SkillStore(tmp_path)
    _fill(store, data)
    before = store.skill("eight")

    def enospc(*_a: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", enospc)
    for op in (store.undo, store.accept, lambda n: store.configure(n, Splice.SMOOTH)):
        with pytest.raises(StoreError, match=r"^disk full: cannot write the index of 'eight'"):
            op("eight")
    with pytest.raises(StoreError, match=r"^disk full: "):
        store.add_version("eight", data[1].dmp, data[1].trajectory, data[1].info)
    assert store.skill("eight") == before
    monkeypatch.undo()
    assert SkillStore(tmp_path).skill("eight") == before


def test_a_write_that_fails_half_way_leaves_no_staging_and_the_old_skill(
    tmp_path: Path, data: tuple[logic.Learned, logic.Adapted], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A new skill and an import (replacing one) are written into a staging folder that is
    renamed into place; a disk that fills on the last file leaves neither a half skill
    nor the staging folder, and what was there stays."""
    import errno

    from services.learning import store as store_module

    store = SkillStore(tmp_path / "one")
    _fill(store, data)
    archive = store.export("eight")
    other = SkillStore(tmp_path / "two")
    other.import_(archive)
    before = other.skill("eight")
    real = store_module.atomic_write

    def full_at_the_index(path: Path, payload: bytes) -> None:
        if path.name == store_module.INDEX:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, payload)

    monkeypatch.setattr(store_module, "atomic_write", full_at_the_index)
    l1 = data[0]
    with pytest.raises(StoreError, match=r"^disk full: cannot write the new skill 'new'"):
        other.create("new", l1.dmp, l1.trajectory, l1.info, demo=l1.trajectory)
    with pytest.raises(StoreError, match=r"^disk full: cannot write the imported skill 'eight'"):
        other.import_(archive, replace=True)
    monkeypatch.undo()
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == ["eight"]  # nothing staged
    assert SkillStore(tmp_path / "two").skill("eight") == before
    assert SkillStore(tmp_path / "two").names() == ["eight"]
