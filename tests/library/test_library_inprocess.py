"""The skill library in-process (issue 16 item 2): the real ``Library`` and two cells' real
``Learning`` on fake buses (one per cell, one for the library's space ``lap/library``),
each cell with a fake robot. A skill taught, corrected and accepted in cell a is published
with its provenance and fetched into cell b; refusals (not accepted, a name collision, a
forged or altered release, a trajectory the robot cannot run, bad payloads) change
nothing and never reach a robot."""

from __future__ import annotations

import base64
import io
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lap_common.bus import keys, library
from lap_common.bus import messages as m
from lap_common.bus.fake import FakeBus, FakeService
from lap_common.bus.runtime import RemoteError
from lap_common.core.examples import EightSpec, eight_correction, eight_demo
from services.learning.service import Learning
from services.learning.store import SkillStore
from services.library.service import Library
from services.library.store import LibraryStore
from tests.learning.fake_robot import FakeRobot

SPEC = EightSpec(duration_s=4.0, rate_hz=100.0, width_m=0.08, height_m=0.05)


@dataclass
class Cell:
    name: str
    bus: FakeBus
    robot: FakeRobot
    learning: Learning
    client: FakeService
    store: SkillStore

    def ask(self, req: Any) -> m.LearningReply:
        return self.client.request(keys.LEARNING_COMMAND, m.LearningCommand(req),
                                   m.LearningReply, timeout=60)  # fmt: skip

    def refused(self, req: Any) -> m.ErrorReply:
        with pytest.raises(RemoteError) as info:
            self.ask(req)
        return info.value.reply


@dataclass
class Rig:
    lib_bus: FakeBus
    library: LibraryStore
    raw: FakeService  # a client of the library's space that is no learning service
    a: Cell
    b: Cell


def _cell(name: str, root: Path, lib_bus: FakeBus) -> Cell:
    bus = FakeBus()
    robot = FakeRobot(bus)
    origin = {"cell": name, "session": f"s-{name}", "software": "test"}
    store = SkillStore(root / name / "skills", origin=origin)
    # robot_silence_s=None: the fake robot sends states only when a test advances it
    learning = Learning(bus.service("learning"), store, rerun=False,
                        library=lib_bus.service(f"learning-{name}"), cell=name,
                        robot_silence_s=None)  # fmt: skip
    return Cell(name, bus, robot, learning, bus.service("client"), store)


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    lib_bus = FakeBus()
    buses = [lib_bus]
    try:
        store = LibraryStore(tmp_path / "library")
        Library(lib_bus.service("library"), store)
        a = _cell("a", tmp_path, lib_bus)
        b = _cell("b", tmp_path, lib_bus)
        buses += [a.bus, b.bus]
        yield Rig(lib_bus, store, lib_bus.service("raw"), a, b)
    finally:
        for bus in buses:
            bus.close()


def _teach_and_correct(cell: Cell, name: str = "eight", accept: bool = True) -> None:
    cell.ask(m.LearnRequest(skill=name, demonstration=m.TrajectoryMsg.from_trajectory(
        eight_demo(SPEC))))  # fmt: skip
    d2, _ = eight_correction(SPEC)
    cell.ask(m.AdaptRequest(skill=name, correction=m.TrajectoryMsg.from_trajectory(d2)))
    if accept:
        cell.ask(m.ActionRequest(command="accept", skill=name))


def test_taught_in_a_fetched_into_b_with_its_provenance(rig: Rig) -> None:
    _teach_and_correct(rig.a)
    reply = rig.a.ask(m.PublishSkillRequest(skill="eight"))
    assert "published a/eight release 1 (L2" in reply.message
    assert rig.b.store.names() == []

    got = rig.b.ask(m.FetchSkillRequest(skill="eight"))  # the only cell that published it
    assert "fetched a/eight release 1: L2" in got.message
    info = rig.b.ask(m.ListSkillsRequest()).skills[0]
    prov = info.provenance
    assert prov is not None and info.skill == "eight" and info.version == 2
    assert (prov.source_cell, prov.skill, prov.version, prov.release) == ("a", "eight", 2, 1)
    assert prov.software and prov.host  # the session: LAP_SESSION (none here)
    assert [v.version for v in prov.lineage] == [1, 2]
    l1, l2 = prov.lineage
    assert l1.parent is None and l2.parent == 1 and l2.splice == m.Splice.SMOOTH
    assert l2.accepted and l2.accepted_s is not None and prov.accepted_s == l2.accepted_s
    assert prov.taught_s == l1.created_s and prov.corrected_s == (l2.created_s,)
    assert l2.metrics.mse_after_full_mm2 and l1.metrics.fit_rmse_mm is not None
    assert (l1.cell, l1.session, l2.cell) == ("a", "s-a", "a")
    assert prov.demonstrations == 2 and prov.fetched_s is not None
    # what b stored is what a has: the same trajectory of L2
    ta = rig.a.ask(m.GetSkillRequest(skill="eight")).trajectory
    tb = rig.b.ask(m.GetSkillRequest(skill="eight")).trajectory
    assert ta is not None and tb is not None
    np.testing.assert_array_equal(ta.trajectory.y, tb.trajectory.y)
    # the provenance survives a restart of b's store
    assert SkillStore(rig.b.store.root).skill("eight").provenance == prov
    # fetching or publishing the same content again changes nothing
    assert "nothing changed" in rig.b.ask(m.FetchSkillRequest(skill="eight")).message
    assert "already published" in rig.a.ask(m.PublishSkillRequest(skill="eight")).message
    assert len(rig.library.releases()) == 1
    # the robots never moved
    assert rig.b.robot.calls == [] and rig.a.robot.calls == []


def test_a_new_correction_is_a_new_release_and_b_replaces_on_request(rig: Rig) -> None:
    _teach_and_correct(rig.a)
    rig.a.ask(m.PublishSkillRequest(skill="eight", demonstrations=False))
    rig.b.ask(m.FetchSkillRequest(skill="eight", source_cell="a"))
    d2, _ = eight_correction(SPEC)
    rig.a.ask(m.AdaptRequest(skill="eight", correction=m.TrajectoryMsg.from_trajectory(d2)))
    rig.a.ask(m.ActionRequest(command="accept", skill="eight"))
    assert "release 2 (L3" in rig.a.ask(m.PublishSkillRequest(skill="eight")).message
    err = rig.b.refused(m.FetchSkillRequest(skill="eight"))
    assert "cell b has a skill 'eight' already" in err.message
    assert "fetched from a/eight release 1" in err.message and "--replace" in err.message
    assert rig.b.store.skill("eight").current == 2  # unchanged
    # release 1 is still there, and b can take release 2 under another name, or replace
    assert [p.release for p in rig.library.releases("a", "eight")] == [1, 2]
    rig.b.ask(m.FetchSkillRequest(skill="eight", release=2, name="eight-v3"))
    assert rig.b.store.skill("eight-v3").lineage()[-1].version == 3
    rig.b.ask(m.FetchSkillRequest(skill="eight", replace=True))
    assert rig.b.store.skill("eight").provenance.release == 2  # type: ignore[union-attr]


def test_only_accepted_versions_are_published_and_collisions_name_the_conflict(
    rig: Rig,
) -> None:
    _teach_and_correct(rig.a, accept=False)
    err = rig.a.refused(m.PublishSkillRequest(skill="eight"))
    assert "L2 is not accepted" in err.message and err.field == "version"
    assert rig.library.releases() == []
    rig.a.ask(m.ActionRequest(command="accept", skill="eight"))
    rig.a.ask(m.PublishSkillRequest(skill="eight"))
    _teach_and_correct(rig.b)  # b has its own eight
    err = rig.b.refused(m.FetchSkillRequest(skill="eight"))
    assert "taught or imported here" in err.message and "--name NEW" in err.message
    assert rig.b.store.skill("eight").provenance is None
    # not published anywhere, published by two cells
    err = rig.b.refused(m.FetchSkillRequest(skill="circle"))
    assert err.code == m.ErrorCode.NOT_FOUND and "no skill 'circle'" in err.message
    rig.b.ask(m.PublishSkillRequest(skill="eight"))
    err = rig.a.refused(m.FetchSkillRequest(skill="eight", name="other"))
    assert "published by the cells a, b" in err.message


def _release(rig: Rig) -> tuple[m.SkillProvenance, bytes]:
    _teach_and_correct(rig.a)
    rig.a.ask(m.PublishSkillRequest(skill="eight"))
    return rig.library.get("a", "eight", None)


def _publish_raw(rig: Rig, key: str, prov: m.SkillProvenance, raw: bytes) -> m.ErrorReply:
    req = m.LibraryPublishRequest(provenance=prov, archive=base64.b64encode(raw).decode())
    with pytest.raises(RemoteError) as info:
        rig.raw.request(key, req, m.LibraryReply)
    return info.value.reply


def test_forged_altered_and_bad_releases_are_refused_naming_the_problem(rig: Rig) -> None:
    prov, raw = _release(rig)
    prov = prov.model_copy(update={"release": None})
    # published under another cell's key, or another skill's
    err = _publish_raw(rig, keys.library_publish("c", "eight"), prov, raw)
    assert "source_cell: 'a', but the release is of cell 'c'" in err.message
    err = _publish_raw(rig, keys.library_publish("a", "nine"), prov, raw)
    assert "provenance.skill: 'eight'" in err.message
    # altered on the way
    bad = bytearray(raw)
    bad[len(bad) // 2] ^= 0xFF
    err = _publish_raw(rig, keys.library_publish("a", "eight"), prov, bytes(bad))
    assert "SHA-256" in err.message
    # a lineage whose published version is not accepted
    last = prov.lineage[-1].model_copy(update={"accepted": False})
    fake = prov.model_copy(update={"lineage": (*prov.lineage[:-1], last)})
    assert (
        "not accepted" in _publish_raw(rig, keys.library_publish("a", "eight"), fake, raw).message
    )
    # an archive whose index names another skill (hash and size made to match)
    forged = _repack(raw, lambda n, d: d.replace(b'"name": "eight"', b'"name": "evil"')
                     if n == "skill.json" else d)  # fmt: skip
    fp = prov.model_copy(update={"archive_bytes": len(forged),
                                 "content_sha256": library.content_sha256(forged)})  # fmt: skip
    err = _publish_raw(rig, keys.library_publish("a", "eight"), fp, forged)
    assert "skill.json names the skill 'evil'" in err.message
    # garbage, a wrong schema, oversized
    with pytest.raises(RemoteError) as info:
        rig.raw.request_raw(keys.library_publish("a", "eight"), b"\x00garbage", m.LibraryReply)
    assert info.value.reply.code == m.ErrorCode.INVALID_PAYLOAD
    big = b"x" * (keys.BULK_COMMAND.max_bytes + 1)
    with pytest.raises(RemoteError) as info:
        rig.raw.request_raw(keys.library_publish("a", "eight"), big, m.LibraryReply)
    assert info.value.reply.code == m.ErrorCode.OVERSIZED
    assert [p.release for p in rig.library.releases()] == [1]  # nothing stored
    assert rig.a.robot.calls == [] and rig.b.robot.calls == []


def _repack(raw: bytes, change: Any) -> bytes:
    with zipfile.ZipFile(io.BytesIO(raw)) as z:
        files = {n: change(n, z.read(n)) for n in z.namelist()}
    return library.pack(files)


def _npz_arrays(data: bytes) -> dict[str, Any]:
    with np.load(io.BytesIO(data)) as z:
        return {k: z[k] for k in z.files}


def _npz(arrays: dict[str, Any]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def test_a_release_whose_version_file_is_no_trajectory_is_refused(rig: Rig) -> None:
    """Found by the fuzzing (lap_common.tools.reliability.fuzz): the library stored, for
    ever, a release whose version file was not an npz, held no trajectory, a pickled array,
    NaN, time running backwards or a header claiming 10^12 samples; it only checked the
    file's name. Each is now refused naming the file, under the field ``archive``."""
    prov, raw = _release(rig)
    prov = prov.model_copy(update={"release": None})

    def changed(fn: Any) -> dict[str, Any]:
        with zipfile.ZipFile(io.BytesIO(raw)) as z:
            arrays = _npz_arrays(z.read("v0002.npz"))
        fn(arrays)
        return arrays

    def nan(a: dict[str, Any]) -> None:
        a["traj/y"] = a["traj/y"].copy()
        a["traj/y"][7, 2] = np.nan

    def backwards(a: dict[str, Any]) -> None:
        a["traj/t"] = a["traj/t"][::-1].copy()

    def flat(a: dict[str, Any]) -> None:
        a["traj/y"] = a["traj/y"][:, :2].copy()

    def pickled(a: dict[str, Any]) -> None:
        a["traj/y"] = np.array([{"x": 1}], dtype=object)

    header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (1000000000000,), }"
    header += b" " * (63 - (len(header) + 10) % 64) + b"\n"
    claims = b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header
    bad = {
        "not an .npz": b"not a zip",
        "holds no traj/t": _npz({"x": np.zeros(3)}),
        "traj/y: element [7, 2] is nan, not a finite number": _npz(changed(nan)),
        "time must start at 0 s, starts at ": _npz(changed(backwards)),
        "2 position columns": _npz(changed(flat)),
        "dtype object": _npz(changed(pickled)),  # savez pickles it; np.load would refuse
        "header says shape": library.pack({"traj/t.npy": claims, "traj/y.npy": claims}),
    }  # fmt: skip
    for words, data in bad.items():
        forged = _repack(raw, lambda n, d, data=data: data if n == "v0002.npz" else d)
        fp = prov.model_copy(update={"archive_bytes": len(forged),
                                     "content_sha256": library.content_sha256(forged)})  # fmt: skip
        err = _publish_raw(rig, keys.library_publish("a", "eight"), fp, forged)
        assert "v0002.npz (L2)" in err.message and words in err.message, (words, err.message)
        assert "np." not in err.message  # numbers as numbers: nan, 10.0 (not np.float64(...))
        assert err.field == "archive" and err.code == m.ErrorCode.INVALID_REQUEST
    assert [p.release for p in rig.library.releases()] == [1]  # nothing stored


def test_the_key_names_the_problem_field_and_library_is_no_cell(rig: Rig) -> None:
    """Found by the fuzzing: every refused release said ``field="provenance"``, an archive's
    problem included; and a release could be published under the cell ``library`` (no
    cell may be named so). Now the field is the one the message names."""
    prov, raw = _release(rig)
    prov = prov.model_copy(update={"release": None})
    err = _publish_raw(rig, keys.library_publish("c", "eight"), prov, raw)
    assert err.field == "provenance.source_cell"
    bad = bytearray(raw)
    bad[len(bad) // 2] ^= 0xFF
    assert _publish_raw(rig, keys.library_publish("a", "eight"), prov, bytes(bad)).field == (
        "archive")  # fmt: skip
    lib_cell = prov.model_copy(update={"source_cell": "library"})
    err = _publish_raw(rig, keys.library_publish("library", "eight"), lib_cell, raw)
    assert "not a valid cell name" in err.message and "skill library" in err.message
    with pytest.raises(RemoteError, match="not a valid cell name"):
        rig.raw.request(keys.library_skill("library", "eight"), m.LibraryFetchRequest(),
                        m.LibraryReply)  # fmt: skip
    assert [p.release for p in rig.library.releases()] == [1]


def test_a_release_the_robot_cannot_run_is_not_fetched(rig: Rig) -> None:
    """A release whose L2 lies 0.5 m lower (under the plate, out of reach) passes the
    library's checks (it is consistent) but not the receiving cell's import checks."""
    prov, raw = _release(rig)

    def lower(name: str, data: bytes) -> bytes:
        if name != "v0002.npz":
            return data
        with np.load(io.BytesIO(data)) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["traj/y"] = arrays["traj/y"] - np.array([0.0, 0.0, 0.5])
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    bad = _repack(raw, lower)
    forged = prov.model_copy(update={"release": None, "archive_bytes": len(bad),
                                     "content_sha256": library.content_sha256(bad)})  # fmt: skip
    req = m.LibraryPublishRequest(provenance=forged, archive=base64.b64encode(bad).decode())
    rig.raw.request(keys.library_publish("a", "eight"), req, m.LibraryReply)
    err = rig.b.refused(m.FetchSkillRequest(skill="eight"))
    assert "L2 of 'eight'" in err.message and "could not run it" in err.message, err.message
    assert rig.b.store.names() == [] and rig.b.robot.calls == []


def test_the_library_keeps_its_releases_across_a_restart(rig: Rig) -> None:
    prov, raw = _release(rig)
    again = LibraryStore(rig.library.root)
    assert again.releases() == rig.library.releases()
    (rig.library.root / "a" / "eight" / "r0001.zip").write_bytes(b"damaged")
    third = LibraryStore(rig.library.root)
    assert third.releases() == [] and third.skipped == 1
    # its number is not given again
    stored, new = third.publish(prov.model_copy(update={"release": None}), raw, 1.0)
    assert new and stored.release == 2


def test_library_keys_and_the_reserved_cell_name() -> None:
    assert keys.spec_for("publish/a/eight").message == "LibraryPublishRequest"  # type: ignore[union-attr]
    assert keys.spec_for("lap/library/skills/a/eight").full == "lap/library/skills/<source>/<skill>"  # type: ignore[union-attr]
    with pytest.raises(keys.CellError, match="skill library"):
        keys.check_cell("library")


def test_without_a_library_publish_and_fetch_say_so_and_change_nothing(tmp_path: Path) -> None:
    """The library not running (nobody serves lap/library/...): a clear error naming what
    to start; the store is untouched."""
    empty = FakeBus()
    cell = _cell("a", tmp_path, empty)
    try:
        _teach_and_correct(cell)
        for req in (m.PublishSkillRequest(skill="eight"), m.FetchSkillRequest(skill="nine")):
            err = cell.refused(req)
            assert "the library does not answer" in err.message and "lap up --library" in (
                err.message
            ), err.message
        assert cell.store.names() == ["eight"] and cell.robot.calls == []
    finally:
        cell.bus.close()
        empty.close()


def test_a_full_pose_version_file_is_a_valid_release_file() -> None:
    """The library reads a version file's trajectory (x, y, z and, for a full-pose skill,
    the orientation) as the learning store writes it: a tilt skill's file passes, and a
    non-unit quaternion in it is refused naming the file and the array."""
    from lap_common.core.examples import TiltSpec
    from services.learning.store import _npz_bytes

    traj = eight_demo(tilt=TiltSpec())
    assert traj.orientation is not None
    arrays = {"traj/t": traj.t, "traj/y": traj.y, "traj/orientation": traj.orientation}
    library.check_version_file("v0001.npz", _npz_bytes(arrays))
    bad = traj.orientation.copy()
    bad[7] *= 2.0
    with pytest.raises(library.ReleaseError, match=r"v0001.npz.*(quaternion|unit|norm)"):
        library.check_version_file("v0001.npz", _npz_bytes({**arrays, "traj/orientation": bad}))
