"""``lap skills`` without a stack: its JSON (quarantined folders included) and the archive
bound it checks before sending (the same figure the learning service's import reads)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from lap_common.bus import messages as m
from lap_common.tools.cli.skills import skills_json

REPO = Path(__file__).resolve().parents[2]


def test_the_json_lists_skills_and_quarantined_folders() -> None:
    v = m.VersionInfo(version=1, created_s=1.7e9, demonstration="d0001", duration_s=2.0)
    reply = m.LearningReply(
        skills=(m.SkillInfo(skill="eight", version=1, duration_s=2.0, created_s=1.7e9,
                            versions=(v,)),),
        damaged=(m.DamagedSkill(folder="'evil\\n'", problem="not a valid skill name"),),
    )  # fmt: skip
    out = skills_json(reply)
    assert [s["name"] for s in out["skills"]] == ["eight"]
    assert out["skills"][0]["versions"][0]["demonstration"] == "d0001"
    assert out["damaged"] == [{"folder": "'evil\\n'", "problem": "not a valid skill name"}]


def test_an_archive_bigger_than_import_reads_is_refused_before_sending(tmp_path: Path) -> None:
    big = tmp_path / "big.zip"
    with big.open("wb") as f:
        f.truncate(m.MAX_ARCHIVE_BYTES + 1)  # sparse: no disk used
    res = subprocess.run(
        [sys.executable, "-m", "lap_common.tools.cli", "skills", "import", str(big),
         "--connect", "tcp/127.0.0.1:9"],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )  # fmt: skip
    assert res.returncode == 1
    assert f"a skill archive is at most {m.MAX_ARCHIVE_BYTES} bytes" in res.stderr
