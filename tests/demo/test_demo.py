"""``lap demo`` end to end: router, robot-sim, speech, learning and executor as processes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from lap_common.bus.recording import read_rrd

#: a whole demo trial through the live stack (minutes): the slow pass runs it
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:  # type: ignore[type-arg]
    out = tmp_path_factory.mktemp("demo")
    env = {
        k: v for k, v in __import__("os").environ.items() if not k.startswith(("LAP_", "ZENOH_"))
    }
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "lap_common.tools.cli",
            "demo",
            "--trials",
            "1",
            "--out",
            str(out),
            "--json",
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads(proc.stdout)
    assert json.loads((out / "report.json").read_text()) == data
    return data, out


def test_one_trial_meets_the_figures(report: tuple[dict, Path]) -> None:  # type: ignore[type-arg]
    data, _ = report
    rows = {row["splice"]: row for row in data["trials"]}
    assert set(rows) == {"smooth", "hard"}
    smooth, hard = rows["smooth"], rows["hard"]
    # every voice command was heard
    assert all(c["recognised"] for c in smooth["commands"])
    assert {c["command"] for c in smooth["commands"]} >= {
        "new-skill", "stop-record", "status", "run", "impedance", "position", "accept",
        "produce"}  # fmt: skip
    # by voice only: the skill was named by the learning service (new-skill), and the
    # operator heard its name, its version and the state spoken back
    skill = smooth["skill"]
    assert skill.startswith("skill")
    answers = {a["command"]: a for a in smooth["answers"]}
    assert set(answers) == {"new-skill", "status"}
    said = skill.replace("-", " ")
    assert answers["new-skill"]["spoken"] == f"{said}, 시연 중 입니다"
    assert answers["status"]["spoken"] == f"{said}, 버전 1, 대기 중 입니다"
    assert 0.5 < answers["status"]["duration_s"] < 5.0
    # the correction is real (L1 far from D2 in the segment) and L2 follows it. (How
    # close depends on when the voice commands land on a loaded machine: the goal of
    # 1 mm² is reported by lap demo over five trials, not asserted on one.)
    before, after = smooth["mse_mm2"]["L1_vs_D2"], smooth["mse_mm2"]["L2_vs_D2"]
    assert min(before["segment"][:2]) > 50.0
    for part in ("full", "segment"):
        for axis in (0, 1):
            assert after[part][axis] < before[part][axis] / 3, (part, axis, after, before)
    # the hard splice on the same data shows the paper's drift
    assert hard["outside_rms_mm"] > 10 * max(smooth["outside_rms_mm"], 0.01)
    prod = smooth["production"]
    assert prod["status"] == "completed"
    assert prod["speedup"] > 1.0
    assert prod["within_limits"]
    assert prod["tracking_rms_mm"] < 1.0
    assert data["paper"]["L2_vs_D2"]["segment"] == [52.3, 102.1]


def test_the_recordings_open_as_one_and_verify(report: tuple[dict, Path]) -> None:  # type: ignore[type-arg]
    _, out = report
    rrds = sorted(out.glob("*.rrd"))
    assert {p.stem for p in rrds} >= {"robot-sim", "speech", "learning"}
    data = read_rrd(rrds)  # one recording id across the files
    assert data.scalars("/robot/ee/x").values.size > 100
    assert any(e.startswith("/skills/") and "/fig5/" in e for e in data.entities)
    # the tables and the production figures: documents that show when the file opens
    docs = [e for e in data.entities if e.endswith(("/numbers", "/production"))]
    assert any(e.endswith("/production") for e in docs), docs
    assert any("| L1 vs D2 |" in t for e in docs for t in data.texts(e)), docs
    # what the operator heard back: a tone for each command taken, and the spoken answers
    # (new-skill: the name; status: skill, version, state), logged by the speech service
    said = data.texts()
    for command in ("new-skill", "stop-record", "status", "run", "impedance", "position",
                    "accept", "produce"):  # fmt: skip
        assert any(t.startswith(f"feedback (taken): {command}") for t in said), command
    for command, words in (("new-skill", "시연 중 입니다"), ("status", "버전 1, 대기 중 입니다")):
        assert any(t.startswith(f"feedback (taken): {command}") and "(said: skill" in t
                   and t.endswith(f"{words})") for t in said), command  # fmt: skip
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if rerun is not None:
        # without footers: the services never write one (recording.open_recording)
        verify = subprocess.run(
            [rerun, "rrd", "verify", "--check-footers", "false", *map(str, rrds)],
            capture_output=True, text=True, check=False,
        )  # fmt: skip
        assert verify.returncode == 0, verify.stderr


def test_the_tilt_task_learns_corrects_and_produces_full_poses(
    tmp_path: Path,
) -> None:
    """``lap demo --task tilt``: the pen held 20° tilted on the lower loop is taught by hand,
    corrected by hand in size and tilt, and produced (one trial, the smooth splice)."""
    env = {
        k: v for k, v in __import__("os").environ.items() if not k.startswith(("LAP_", "ZENOH_"))
    }
    proc = subprocess.run(
        [sys.executable, "-m", "lap_common.tools.cli", "demo", "--task", "tilt",
         "--trials", "1", "--splice", "smooth", "--out", str(tmp_path), "--json"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    row = json.loads(proc.stdout)["trials"][0]
    o = row["orientation_deg"]
    assert o["L1_vs_D2_segment"]["rms"] > 4.0  # the wrong tilt, as the robot recorded it
    assert o["L2_vs_D2_segment"]["rms"] < 0.25 * o["L1_vs_D2_segment"]["rms"]
    assert o["drift_outside"]["max"] < 1e-6  # the smooth splice: L1's orientation outside
    assert row["production"]["speedup"] > 1.0


def test_the_recordings_open_with_every_view_drawn(
    report: tuple[dict, Path],  # type: ignore[type-arg]
    tmp_path: Path,
) -> None:
    """What a person sees with ``rerun DIR/lap.rbl DIR/*.rrd``: a headless viewer (Mesa's
    lavapipe, installed by scripts/setup.sh) shows the skill's tab (Fig. 5 with the forcing
    terms, Fig. 6, the tables, production) and the robot's, and no view is blank."""
    from lap_common.tools.look import look, vulkan_available

    if not vulkan_available():
        pytest.skip("no Vulkan driver (scripts/setup.sh installs mesa-vulkan-drivers)")
    _, out = report
    files = [out / "lap.rbl", *sorted(out.glob("*.rrd"))]
    seen = look(files, tmp_path)
    assert seen.problems == [], seen.problems
    names = {v.name for v in seen.views}
    assert {"fig5 x (m)", "forcing x", "tables", "production"} <= names, names
    assert any(n.startswith("Fig. 6") for n in names), names
    assert any(n.startswith("robot 3-D") for n in names), names
    assert len(seen.screenshots) == 2  # the skill's tab and the robot's
    # the viewer is gone with its wrapper (`rerun` runs the binary as its child: stopping
    # the wrapper alone left one headless viewer per run)
    left = []
    for proc in Path("/proc").iterdir():
        try:
            cmd = (proc / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if "--headless" in cmd and str(files[0].resolve()) in cmd:
            left.append(proc.name)
    assert left == [], f"viewer processes left: {left}"
