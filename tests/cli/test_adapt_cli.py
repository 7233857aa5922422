"""`lap adapt` and `lap example` as a user runs them: real processes, real files.

The many bad-input cases run the same ``main`` in this process (a process start costs
most of a second, and 25 of them dominated the module); one case and every good run go
through a real ``python -m lap_common.tools.cli`` process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lap_common.core.trajectory import read_trajectory
from lap_common.tools.cli import main


def lap(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "lap_common.tools.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
        check=False,
    )


def lap_here(capsys: pytest.CaptureFixture[str], *args: str) -> subprocess.CompletedProcess[str]:
    """``lap *args`` run by its ``main`` in this process: exit code, stdout, stderr."""
    capsys.readouterr()  # what came before is not this command's
    try:
        code = main(list(args))
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code if isinstance(exc.code, int) else 1
    out = capsys.readouterr()
    return subprocess.CompletedProcess(["lap", *args], code, out.out, out.err)


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("example")
    proc = lap("example", "--out", str(out), "--duration", "10", "--d2-rate", "500")
    assert proc.returncode == 0, proc.stderr
    return out


def test_adapt_json_is_one_object_with_the_papers_tables(example: Path, tmp_path: Path) -> None:
    out = tmp_path / "L2.csv"
    proc = lap(
        "adapt",
        "--demo",
        str(example / "D1.csv"),
        "--correction",
        str(example / "D2.csv"),
        "--out",
        str(out),
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)  # exactly one JSON document
    assert report["splice"] == "smooth"
    seg = report["segment"]
    assert 0 < seg["t_start"] < seg["t_end"] < 10.0
    for which in ("L1_vs_D2", "L2_vs_D2"):
        for part in ("full", "segment"):
            assert len(report["mse_mm2"][which][part]) == 3
    assert max(report["mse_mm2"]["L2_vs_D2"]["segment"]) < 0.5
    assert min(report["mse_mm2"]["L1_vs_D2"]["segment"][:2]) > 50
    assert report["outside_rms_mm"] < 0.5
    assert report["outside_max_mm"] >= report["outside_rms_mm"]
    assert set(report["timings_ms"]) == {"learn", "align", "relearn"}
    # L2 is written on L1's (= D1's) time grid
    d1, l2 = read_trajectory(example / "D1.csv"), read_trajectory(out)
    np.testing.assert_allclose(l2.t, d1.t, atol=1e-9)
    assert l2.dims == 3


def test_adapt_table_and_hard_splice(example: Path) -> None:
    args = ["--demo", str(example / "D1.csv"), "--correction", str(example / "D2.csv")]
    smooth = lap("adapt", *args, "--json")
    hard = lap("adapt", *args, "--splice", "hard", "--window", "0.02s", "--json")
    assert hard.returncode == 0, hard.stderr
    s, h = json.loads(smooth.stdout), json.loads(hard.stdout)
    assert h["splice"] == "hard"
    assert h["segment"]["window_samples"] == 20
    assert h["outside_rms_mm"] > 10 * max(s["outside_rms_mm"], 1e-3)
    table = lap("adapt", *args, "--region", "6,8")
    assert table.returncode == 0, table.stderr
    assert "Table 1" in table.stdout
    assert "Table 2" in table.stdout
    assert "L2 vs D2" in table.stdout
    assert "(region)" in table.stdout


def _write(path: Path, text: str | bytes) -> Path:
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def _good_rows(n: int = 30) -> list[str]:
    return [f"{i * 0.01:.2f},{0.5 + 0.001 * i},{0.0},{0.1}" for i in range(n)]


def _rows() -> enumerate[str]:
    return enumerate(_good_rows())


BAD_FILES: list[tuple[str, str | bytes, str]] = [
    (
        "missing_t.csv",
        "x,y,z\n" + "\n".join(r.split(",", 1)[1] for r in _good_rows()),
        "missing column 't'",
    ),
    (
        "missing_z.csv",
        "t,x,y\n" + "\n".join(r.rsplit(",", 1)[0] for r in _good_rows()),
        "row 0: missing column 'z'",
    ),
    ("unknown_column.csv", "t,x,y,q\n" + "\n".join(_good_rows()), "row 0: unknown column 'q'"),
    (
        "three_quaternion_columns.csv",
        "t,x,y,z,qx,qy,qz\n" + "\n".join(r + ",0,0,0" for r in _good_rows()),
        "orientation needs all four columns qx,qy,qz,qw; qw missing",
    ),
    (
        "zero_quaternion.csv",
        "t,x,y,z,qx,qy,qz,qw\n"
        + "\n".join(r + (",0,0,0,0" if i == 4 else ",1,0,0,0") for i, r in _rows()),
        "row 5: the quaternion is zero",
    ),
    (
        "non_unit_quaternion.csv",
        "t,x,y,z,qx,qy,qz,qw\n"
        + "\n".join(r + (",0.5,0,0,0" if i == 7 else ",1,0,0,0") for i, r in _rows()),
        "row 8: the quaternion has norm 0.5, not a unit quaternion",
    ),
    (
        "nan_quaternion.csv",
        "t,x,y,z,qx,qy,qz,qw\n"
        + "\n".join(r + (",0,0,0,nan" if i == 2 else ",0,0,0,1") for i, r in _rows()),
        "row 3: qw is 'nan', not a finite number",
    ),
    (
        "ref_t_back.csv",
        "t,x,y,z,ref_t\n"
        + "\n".join(f"{r},{0.01 * i if i != 9 else 0.0}" for i, r in enumerate(_good_rows())),
        "row 10: ref_t 0 s goes back",
    ),
    (
        "non_numeric.csv",
        "t,x,y,z\n" + "\n".join([*_good_rows(5), "0.05,abc,0,0.1", *_good_rows(30)[6:]]),
        "row 6: x is 'abc', not a number",
    ),
    (
        "nan.csv",
        "t,x,y,z\n" + "\n".join([*_good_rows(3), "0.03,0.5,nan,0.1", *_good_rows(30)[4:]]),
        "row 4: y is 'nan', not a finite number",
    ),
    (
        "time_back.csv",
        "t,x,y,z\n" + "\n".join([*_good_rows(10), "0.05,0.5,0,0.1", *_good_rows(30)[11:]]),
        "row 11: time 0.05 s does not increase",
    ),
    (
        "short.csv",
        "t,x,y,z\n" + "\n".join(_good_rows(5)),
        "5 samples; the method needs at least 20",
    ),
    ("empty.csv", "", "file is empty"),
    ("binary.csv", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" * 20, "binary file"),
    ("ragged.csv", "t,x,y,z\n" + "\n".join([*_good_rows(7), "0.07,0.5,0"]), "row 8: 3 values"),
    (
        "bad_flag.csv",
        "t,x,y,z,impedance\n" + "\n".join(r + ",2" for r in _good_rows()),
        "impedance is '2', expected 0 or 1",
    ),
]


@pytest.mark.parametrize(("name", "content", "message"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
@pytest.mark.parametrize("role", ["--demo", "--correction"])
def test_bad_input_files_get_one_line_naming_file_row_and_problem(
    example: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    name: str,
    content: str | bytes,
    message: str,
    role: str,
) -> None:
    bad = _write(tmp_path / name, content)
    files = {"--demo": str(example / "D1.csv"), "--correction": str(example / "D2.csv")}
    files[role] = str(bad)
    proc = lap_here(
        capsys, "adapt", "--demo", files["--demo"], "--correction", files["--correction"]
    )
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(bad) in lines[0]
    assert message in lines[0]
    assert proc.stdout == ""


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--demo", "/nonexistent/D1.csv"], "/nonexistent/D1.csv: file does not exist"),
        (["--region", "5"], "--region '5': expected two numbers"),
        (["--region", "8,6"], "T0 must be less than T1"),
        (["--window", "ten"], "--window 'ten'"),
        (["--kernels", "3"], "--kernels 3"),
    ],
)
def test_bad_arguments_are_named(
    example: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    args = {"--demo": str(example / "D1.csv"), "--correction": str(example / "D2.csv")}
    flat: list[str] = []
    for key, value in args.items():
        if key not in extra:
            flat += [key, value]
    proc = lap_here(capsys, "adapt", *flat, *extra)
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    assert message in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_dimensions_that_differ_are_named(example: Path, tmp_path: Path) -> None:
    d2 = read_trajectory(example / "D2.csv")
    two = tmp_path / "D2_xy.csv"
    rows = [f"{t},{x},{y}" for t, (x, y, _) in zip(d2.t, d2.y, strict=True)]
    two.write_text("t,x,y\n" + "\n".join(rows))
    proc = lap("adapt", "--demo", str(example / "D1.csv"), "--correction", str(two))
    assert proc.returncode != 0  # (a real process: what a user's shell sees)
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "missing column 'z'" in proc.stderr
    assert str(two) in proc.stderr


@pytest.fixture(scope="module")
def tilt_example(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tilt")
    proc = lap(
        "example", "--task", "tilt", "--ref-t", "--wobble", "0.5", "--out", str(out),
        "--duration", "8", "--d2-rate", "500",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert read_trajectory(out / "D2.csv").ref_t is not None
    return out


def test_adapt_learns_and_corrects_full_poses(tilt_example: Path, tmp_path: Path) -> None:
    out = tmp_path / "L2.csv"
    files = ["--demo", str(tilt_example / "D1.csv"), "--correction", str(tilt_example / "D2.csv")]
    proc = lap("adapt", *files, "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    o = report["orientation_deg"]
    assert o["L1_vs_D2_segment"]["rms"] > 10.0  # the 20° wrong tilt
    assert o["L2_vs_D2_segment"]["rms"] < 0.2
    assert o["drift_outside"]["max"] < 1e-6
    l2 = read_trajectory(out)
    assert l2.orientation is not None
    intended = read_trajectory(tilt_example / "intended.csv")
    from lap_common.core.rotation import geodesic_deg

    assert geodesic_deg(l2.orientation, intended.orientation).max() < 0.3  # type: ignore[arg-type]
    table = lap("adapt", *files)
    assert "Table 3. Orientation error" in table.stdout
    assert "L2's orientation outside the segment" in table.stdout


def test_orientation_in_one_file_only_is_named(
    example: Path, tilt_example: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    proc = lap_here(
        capsys,
        "adapt",
        "--demo",
        str(tilt_example / "D1.csv"),
        "--correction",
        str(example / "D2.csv"),
    )
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert f"{example / 'D2.csv'}: no orientation columns (qx,qy,qz,qw)" in proc.stderr
