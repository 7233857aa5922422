"""Issue 14 (5, 6) with real processes: ``lap up`` streams every service to one Rerun
gRPC server, a clean stop leaves ``.rrd`` files that pass ``rerun rrd verify``, a killed
service's file is recovered by ``rerun rrd merge``, and each ``lap up`` is a new session."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import pytest

from lap_common.bus import recording
from lap_common.tools.supervisor import (
    Router,
    clean_env,
    free_port,
    lap_up_process,
    spawn,
    stop,
    wait_for_port,
)

REPO = Path(__file__).resolve().parents[2]
RERUN = Path(sys.executable).parent / "rerun"
SERVICE = "tests.bus.recording_service"

pytestmark = pytest.mark.skipif(not RERUN.exists(), reason="no rerun CLI beside this python")


def _env() -> dict[str, str]:
    # spawn() adds this process's environment: blank what an in-process test may have set
    return {**clean_env(), "PYTHONPATH": str(REPO), "LAP_SESSION": "", "LAP_RERUN_CONNECT": ""}


def _verify(*paths: Path, footers: bool = True) -> subprocess.CompletedProcess[str]:
    argv = [str(RERUN), "rrd", "verify", *map(str, paths)]
    if not footers:
        argv[3:3] = ["--check-footers", "false"]
    return subprocess.run(argv, capture_output=True, text=True, check=False, timeout=60)


@pytest.fixture
def grpc_server(tmp_path: Path) -> Iterator[tuple[int, Path]]:
    """``rerun --serve-grpc`` on 127.0.0.1 (no window), saving what it receives."""
    port = free_port()
    saved = tmp_path / "received.rrd"
    proc = spawn(
        [str(RERUN), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port),
         "--save", str(saved)],
        log_file=tmp_path / "rerun-server.log",
    )  # fmt: skip
    try:
        wait_for_port(port, timeout=30.0, proc=proc)
        yield port, saved
    finally:
        stop(proc)


def _received_texts(saved: Path, want: int, timeout_s: float = 30.0) -> list[str]:
    texts: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a stream file: no footer yet
            try:
                texts = recording.read_rrd([saved]).texts()
            except (ValueError, KeyError, RuntimeError, OSError):
                texts = []
        if len([t for t in texts if t.endswith(" running")]) >= want:
            break
        time.sleep(0.2)
    return texts


def _session(log_file: Path) -> str:
    match = re.search(r"^session (\S+)$", log_file.read_text(), re.MULTILINE)
    assert match, log_file.read_text()[-2000:]
    return match.group(1)


def test_lap_up_streams_every_service_to_one_viewer_and_a_clean_stop_closes_the_files(
    tmp_path: Path, grpc_server: tuple[int, Path]
) -> None:
    port, saved = grpc_server
    args = ["--only", "a", "--only", "b", "--extra", f"a={SERVICE}", "--extra", f"b={SERVICE}",
            "--rerun-viewer", "--rerun-port", str(port)]  # fmt: skip
    with lap_up_process(tmp_path / "up", env=_env(), services=["router"], args=args) as up:
        texts = _received_texts(saved, want=2)
        folder = up.recordings_dir / _session(up.log_file)
        files = sorted(folder.glob("*.rrd"))
        assert len(files) == 2, files
        # the services' files never get rerun's footer (recording.open_recording: its
        # manifest would grow in memory with every chunk); complete streams all the same
        assert "Missing RRD footer" in _verify(*files).stderr
        up.proc.send_signal(2)  # Ctrl-C
        assert up.proc.wait(timeout=30) == 0
    log = up.log_file.read_text()
    assert f"rerun viewer: using the one on 127.0.0.1:{port}" in log
    assert f"live rerun+http://127.0.0.1:{port}/proxy" in log
    # one viewer got both services' data, under the session's recording id
    running = sorted(t for t in texts if t.endswith(" running"))
    assert running == sorted(f"{f.stem} running" for f in files)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        live = recording.read_rrd([saved])
    assert live.recording_id == folder.name
    for f in files:
        assert recording.entity("displacement", "x", f.stem) in live.entities
    # a clean stop flushed and closed every file: it verifies (without a footer: none is
    # written) and reads in full
    verify = _verify(*files, footers=False)
    assert verify.returncode == 0, verify.stderr
    assert "Missing RRD footer" in _verify(*files).stderr
    assert recording.read_rrd(files).recording_id == folder.name


def test_each_lap_up_is_a_new_session(tmp_path: Path) -> None:
    sessions = []
    for run in ("one", "two"):
        with lap_up_process(tmp_path / run, env=_env(), services=["router"]) as up:
            pass
        sessions.append(_session(up.log_file))
    assert sessions[0] != sessions[1]
    # unless one is given
    with lap_up_process(tmp_path / "three", env=_env(), services=["router"],
                        args=["--session", "given-1"]) as up:  # fmt: skip
        pass
    assert _session(up.log_file) == "given-1"


def test_a_killed_service_file_is_recovered_by_rrd_merge(tmp_path: Path, router: Router) -> None:
    """SIGKILL: no footer, so ``rerun rrd verify`` fails; everything flushed before the kill
    is there (the reader and ``--check-footers false`` accept it), and ``rerun rrd merge
    --continue-on-error`` writes a finalised copy."""
    env = {**_env(), "LAP_ZENOH_CONNECT": router.endpoint, "LAP_SESSION": "killed-1",
           "LAP_RECORDINGS_DIR": str(tmp_path / "rec")}  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", SERVICE], env=env, cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    finally:
        proc.kill()
        proc.wait()
    (file,) = (tmp_path / "rec" / "killed-1").glob("*.rrd")
    assert "Missing RRD footer" in _verify(file).stderr
    assert _verify(file, footers=False).returncode == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer/manifest: ... whole-file scan"
        assert recording.read_rrd([file]).texts() == [f"{file.stem} running"]
    fixed = tmp_path / "fixed.rrd"
    merge = subprocess.run(
        [str(RERUN), "rrd", "merge", "--continue-on-error", "-o", str(fixed), str(file)],
        capture_output=True, text=True, check=False, timeout=60,
    )  # fmt: skip
    assert merge.returncode == 0, merge.stderr
    assert _verify(fixed).returncode == 0
    data = recording.read_rrd([fixed])
    assert data.recording_id == "killed-1"
    assert data.scalars(recording.entity("displacement", "x", file.stem)).values.size == 200


def test_unreachable_live_url_costs_no_stall(tmp_path: Path) -> None:
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    t0 = time.monotonic()
    rec = recording.open_recording("nolive", session="nl-1", root=tmp_path, connect=url)
    recording.log_command(rec, "file only")
    recording.close_recording(rec)
    assert time.monotonic() - t0 < 3.0  # rerun's own retry: ~5 s at open, ~6 s at close
    assert _verify(tmp_path / "nl-1" / "nolive.rrd", footers=False).returncode == 0


def test_rerun_viewer_without_a_display_is_a_clear_error(tmp_path: Path) -> None:
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or sys.platform != "linux":
        pytest.skip("a display is there: --rerun-viewer would open a window")
    env = {k: v for k, v in _env().items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["LAP_RECORDINGS_DIR"], env["LAP_DATA_DIR"] = str(tmp_path / "r"), str(tmp_path / "d")
    out = subprocess.run(
        [sys.executable, "-m", "lap_common.tools.cli", "up", "--port", str(free_port()),
         "--rerun-viewer", "--rerun-port", str(free_port())],
        env=env, capture_output=True, text=True, check=False, timeout=60,
    )  # fmt: skip
    assert out.returncode != 0
    assert "--rerun-viewer: no display" in out.stderr
    assert "--rerun-connect" in out.stderr
