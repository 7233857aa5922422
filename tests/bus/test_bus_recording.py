"""Rerun: two processes write one recording; the reader finds what each logged."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from lap_common.bus import recording
from lap_common.core.trajectory import Trajectory

REPO = Path(__file__).resolve().parents[2]


def _write(name: str, offset: float, env: dict[str, str]) -> None:
    env = {**env, "LAP_TEST_SERVICE": name, "LAP_TEST_OFFSET": str(offset)}
    subprocess.run(
        [sys.executable, "-m", "tests.bus.echo_service", "--record-only"],
        cwd=REPO, env=env, check=True, timeout=60,
    )  # fmt: skip


def test_two_processes_make_one_recording(clean_env: Path) -> None:
    env = {**os.environ, "LAP_SESSION": "rec-test", "PYTHONPATH": str(REPO)}
    _write("alpha", 0.0, env)
    _write("beta", 10.0, env)
    folder = clean_env / "recordings" / "rec-test"
    files = sorted(folder.glob("*.rrd"))
    assert [f.name for f in files] == ["alpha.rrd", "beta.rrd"]
    data = recording.read_rrd(files)
    assert (data.application_id, data.recording_id) == (recording.APPLICATION_ID, "rec-test")
    t = np.linspace(0.0, 1.0, 50)
    for name, offset in (("alpha", 0.0), ("beta", 10.0)):
        x = data.scalars(recording.entity("displacement", "x", name))
        np.testing.assert_allclose(x.index, t, atol=1e-9)
        np.testing.assert_allclose(x.values[:, 0], t + offset)
        assert recording.entity("shape2d", name) in data.entities
        assert recording.entity("path3d", name) in data.entities
    assert sorted(data.texts()) == ["alpha started", "beta started"]


def test_helpers_log_what_the_blueprint_shows(tmp_path: Path) -> None:
    rec = recording.open_recording("helpers", session="h-1", root=tmp_path)
    t = np.linspace(0.0, 2.0, 100)
    traj = Trajectory(t, np.stack([np.sin(t), np.cos(t), t], axis=1))
    recording.log_trajectory(rec, "L1", traj)
    recording.log_segment(rec, traj, [0.5, 1.5, 0.4, 1.6])
    phase = np.exp(-np.linspace(0.0, 3.0, 40))
    recording.log_forcing_term(rec, "L1", phase, np.ones((40, 3)))
    recording.log_mse(rec, "L2 vs D2", [4.4e-4, 2.7e-4, 0.0], iteration=2)
    recording.log_command(rec, "correct")
    recording.close_recording(rec)
    data = recording.read_rrd([tmp_path / "h-1" / "helpers.rrd"])
    seg = data.scalars(recording.entity("displacement", "y", "segment"))
    np.testing.assert_allclose(seg.index, [0.4, 0.5, 1.5, 1.6])
    np.testing.assert_allclose(seg.values[:, 0], np.interp(seg.index, t, np.cos(t)))
    f = data.scalars(recording.entity("forcing", "z", "L1"), recording.PHASE)
    assert f.values.shape == (40, 1)
    np.testing.assert_allclose(data.scalars("forcing/phase", recording.PHASE).values[:, 0], phase)
    mse = data.scalars(recording.entity("mse", "L2 vs D2", "y"), recording.ITERATION)
    assert mse.index.tolist() == [2.0]
    assert mse.values[0, 0] == pytest.approx(2.7e-4)
    assert data.texts() == ["correct"]
    assert recording.default_blueprint() is not None


def test_a_service_file_has_no_footer_and_reads_without_a_warning(tmp_path: Path) -> None:
    """rerun's file sink keeps the footer's manifest (a row per chunk) in memory until the
    file closes: a service's stream writes none (it would grow with every chunk logged)."""
    from rerun_bindings import check_for_rrd_footer

    rec = recording.open_recording("svc", session="f-1", root=tmp_path, blueprint=False)
    for n in range(3):
        recording.log_command(rec, f"line {n}")
    recording.close_recording(rec)
    path = tmp_path / "f-1" / "svc.rrd"
    assert not check_for_rrd_footer(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "RRD file has no footer" from the reader
        assert recording.read_rrd([path]).texts() == ["line 0", "line 1", "line 2"]
    rec = recording.open_recording("svc", session="f-2", root=tmp_path, footer=True)
    recording.log_command(rec, "with a footer")
    recording.close_recording(rec)
    assert check_for_rrd_footer(tmp_path / "f-2" / "svc.rrd")


def test_a_full_pose_is_recorded_with_its_orientation(tmp_path: Path) -> None:
    from lap_common.core.examples import EightSpec, TiltSpec, eight_demo

    d1 = eight_demo(EightSpec(duration_s=4.0, rate_hz=100.0), TiltSpec(tilt_deg=20.0, yaw_deg=0))
    rec = recording.open_recording("pose", session="p-1", root=tmp_path)
    recording.log_trajectory(rec, "D1", d1)
    recording.close_recording(rec)
    data = recording.read_rrd([tmp_path / "p-1" / "pose.rrd"])
    rx = data.scalars(recording.entity("displacement", "rx", "D1"))
    np.testing.assert_allclose(rx.index, d1.t, atol=1e-9)
    # the tilt about world x, from the tool pointing down: 0 on the upper loop, 20° below
    assert abs(rx.values[: d1.n // 4, 0]).max() < 1e-6
    assert rx.values[:, 0].max() == pytest.approx(20.0, abs=0.05)
    assert abs(data.scalars(recording.entity("displacement", "ry", "D1")).values).max() < 1e-6
    assert recording.entity("path3d", "D1 tool") in data.entities


def test_reader_refuses_mixed_recordings(tmp_path: Path) -> None:
    for sid in ("one", "two"):
        rec = recording.open_recording("svc", session=sid, root=tmp_path, blueprint=False)
        recording.log_command(rec, sid)
        recording.close_recording(rec)
    files = [tmp_path / "one" / "svc.rrd", tmp_path / "two" / "svc.rrd"]
    with pytest.raises(ValueError, match="2 recordings"):
        recording.read_rrd(files)
    assert recording.read_rrd(files, recording_id="two").texts() == ["two"]
    with pytest.raises(ValueError, match="no such file"):
        recording.read_rrd([tmp_path / "missing.rrd"])
    with pytest.raises(KeyError, match="no entity"):
        recording.read_rrd(files[:1]).scalars("nothing/here")


def test_session_ids() -> None:
    sid = recording.new_session_id()
    assert recording.check_session_id(sid) == sid
    with pytest.raises(ValueError, match="session id"):
        recording.check_session_id("../etc")


def test_session_comes_from_lap_session_then_the_file_then_a_new_id(
    clean_env: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from lap_common.bus import session as sessions

    file = clean_env / "SESSION"
    monkeypatch.setenv("LAP_SESSION_FILE", str(file))
    assert sessions.current_session() is None
    first = sessions.session_id()  # no file yet: a new id, exported
    assert os.environ["LAP_SESSION"] == first
    monkeypatch.delenv("LAP_SESSION")
    sessions.write_session_file(file, "stack-2")
    assert sessions.session_id() == "stack-2"  # the file (compose's session service)
    monkeypatch.setenv("LAP_SESSION", "given")
    assert sessions.session_id() == "given"  # an explicit id wins
    assert sessions.recordings_dir() == (clean_env / "recordings" / "given").resolve()
    file.write_text("../etc\n")
    monkeypatch.delenv("LAP_SESSION")
    with pytest.raises(ValueError, match="SESSION: session id"):
        sessions.session_id()
    assert sessions.new_session_id("demo-").startswith("demo-")


def test_live_streaming_to_a_viewer(tmp_path: Path) -> None:
    """``--rerun-connect``: the same data goes to the file and to a (headless) viewer."""
    from lap_common.tools.supervisor import free_port, spawn, stop, wait_for_port

    rerun_bin = Path(sys.executable).parent / "rerun"
    if not rerun_bin.exists():
        pytest.skip("the rerun CLI is not installed next to this interpreter")
    port = free_port()
    live = tmp_path / "live.rrd"
    viewer = spawn([str(rerun_bin), "--bind", "127.0.0.1", "--port", str(port),
                    "--save", str(live)])  # fmt: skip
    try:
        wait_for_port(port, timeout=30.0, proc=viewer)
        rec = recording.open_recording(
            "live", session="live-1", root=tmp_path, connect=f"rerun+http://127.0.0.1:{port}/proxy"
        )
        recording.log_command(rec, "over the wire")
        recording.close_recording(rec)
        assert recording.read_rrd([tmp_path / "live-1" / "live.rrd"]).texts() == ["over the wire"]
        # the viewer writes what it received as it arrives (a stream file, no footer)
        texts: list[str] = []
        deadline = time.monotonic() + 15.0
        while not texts and time.monotonic() < deadline:
            time.sleep(0.1)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    texts = recording.read_rrd([live]).texts()
                except (ValueError, KeyError, RuntimeError, OSError):  # partial file
                    continue
        assert texts == ["over the wire"]
    finally:
        stop(viewer)


def test_a_restarted_service_does_not_overwrite_its_recording(clean_env: Path) -> None:
    env = {**os.environ, "LAP_SESSION": "restart-test", "PYTHONPATH": str(REPO)}
    _write("gamma", 0.0, env)
    _write("gamma", 5.0, env)  # the same service again in the same session (a restart)
    folder = clean_env / "recordings" / "restart-test"
    files = sorted(folder.glob("*.rrd"))
    assert [f.name for f in files] == ["gamma.1.rrd", "gamma.rrd"]
    data = recording.read_rrd(files)
    assert data.texts() == ["gamma started", "gamma started"]  # both runs are there


def test_each_version_gets_the_papers_figures_on_one_time_axis(tmp_path: Path) -> None:
    """The learning service's report: Fig. 5 (displacement and forcing per axis over the
    trajectory's own time, the region's boundaries), Fig. 6 and the tables, per version."""
    from lap_common.bus import figures as fg
    from lap_common.bus.messages import Splice
    from lap_common.core.examples import (
        CorrectionSpec,
        EightSpec,
        TiltSpec,
        eight_correction,
        eight_demo,
    )
    from services.learning import logic
    from services.learning.report import Reporter

    spec = EightSpec(duration_s=4.0, rate_hz=250.0)
    d1 = eight_demo(spec, TiltSpec())
    d2, _ = eight_correction(spec, CorrectionSpec(rate_hz=250.0), TiltSpec(), ref_t=True)
    rec = recording.open_recording("learning", session="fig-1", root=tmp_path)
    report = Reporter(events=type("Sink", (), {"put": lambda self, ev: None})(),
                      recording=lambda: rec)  # fmt: skip
    l1 = logic.learn_version(d1, "d0001")
    report.learned("pen", d1, l1.dmp, l1.trajectory, 1, l1.info.metrics)
    l2 = logic.adapt_version(l1.dmp, 1, d2, "d0002", Splice.SMOOTH)
    report.adapted("pen", l2, l2.info, d2)
    recording.close_recording(rec)
    data = recording.read_rrd([tmp_path / "fig-1" / "learning.rrd"])

    def series(*parts: str) -> recording.Series:
        return data.scalars(fg.path("pen", 2, *parts))

    x = {label: series("fig5", "x", label) for label in ("D1", "L1", "D2 (aligned)", "L2")}
    tau = l1.dmp.duration_s
    for s in x.values():
        assert s.index[0] == 0.0 and abs(s.index[-1] - tau) < 0.05  # one time axis: L1's
    f = series("forcing", "y", "L2")
    assert abs(f.index[-1] - tau) < 1e-9  # the forcing term over time, not phase
    seg = l2.info.segment
    assert seg is not None
    start = series("fig5", "y", "segment start")
    assert np.allclose(start.index, [seg[0], seg[0] + 1e-6])
    assert start.values[0, 0] < start.values[1, 0]  # bottom to top of the axis
    rx = series("fig5", "rx", "L1")  # a full pose: the orientation's rows
    assert rx.values.max() > 15.0  # the 20° tilt, degrees
    assert fg.path("pen", 2, "fig6", "D2") in data.entities
    doc = data.texts(fg.path("pen", 2, "numbers"))[-1]  # the skill's tables, latest first
    assert "| L1 vs D2 |" in doc and "| L2 vs D2 |" in doc and "drift outside" in doc
    assert doc.index("pen L2") < doc.index("pen L1: learned from D1")
