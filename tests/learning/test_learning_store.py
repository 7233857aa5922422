"""The skill store: versions, accept / undo / redo, atomic files, reload, export / import."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lap_common.bus.messages import Splice
from lap_common.core.examples import EightSpec, eight_correction, eight_demo
from services.learning import logic
from services.learning.store import SkillStore, StoreError, atomic_write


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
