"""Trajectory files and validation; the core's import boundary."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lap_common.core.trajectory import (
    Trajectory,
    TrajectoryError,
    read_trajectory,
    resample_uniform,
    write_trajectory,
)


def _traj(n: int = 50, impedance: bool = True) -> Trajectory:
    t = np.linspace(0.0, 1.0, n)
    y = np.column_stack([np.sin(t), np.cos(t), t**2])
    return Trajectory(t, y, (t > 0.5) if impedance else None)


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
@pytest.mark.parametrize("impedance", [True, False])
def test_files_round_trip(tmp_path: Path, suffix: str, impedance: bool) -> None:
    traj = _traj(impedance=impedance)
    path = tmp_path / f"d{suffix}"
    write_trajectory(path, traj)
    back = read_trajectory(path)
    np.testing.assert_allclose(back.t, traj.t, atol=1e-9)
    np.testing.assert_allclose(back.y, traj.y, atol=1e-9)
    if impedance:
        assert back.impedance is not None
        np.testing.assert_array_equal(back.impedance, traj.impedance)
    else:
        assert back.impedance is None
    assert not list(tmp_path.glob(".*.tmp"))  # atomic: no temporary left behind


def test_csv_header_is_the_documented_one(tmp_path: Path) -> None:
    path = tmp_path / "d.csv"
    write_trajectory(path, _traj())
    assert path.read_text().splitlines()[0] == "t,x,y,z,impedance"


def test_times_are_shifted_to_start_at_zero() -> None:
    traj = Trajectory.from_arrays(np.arange(30) * 0.1 + 5.0, np.zeros((30, 3)))
    assert traj.t[0] == 0.0
    assert traj.duration_s == pytest.approx(2.9)


def test_resampling_a_jittered_grid_is_uniform_and_keeps_flags() -> None:
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.8e-3, 1.2e-3, 500))
    y = np.column_stack([np.sin(t * 10), t, t])
    traj = Trajectory.from_arrays(t, y, t > t[250])
    uni = resample_uniform(traj)
    assert np.allclose(np.diff(uni.t), uni.t[1])
    # linear interpolation: error below dt² max|y''| / 8 = 1.25e-5
    np.testing.assert_allclose(uni.y[:, 0], np.sin((uni.t + t[0]) * 10), atol=2e-5)
    assert uni.impedance is not None
    assert abs(int(uni.impedance.sum()) - 249) <= 2


def test_npz_without_positions_is_named(tmp_path: Path) -> None:
    path = tmp_path / "bad.npz"
    np.savez(path, t=np.arange(30.0))
    with pytest.raises(TrajectoryError, match="missing array 'y'"):
        read_trajectory(path)


def test_the_numerical_core_imports_no_middleware() -> None:
    code = (
        "import sys, lap_common.core.adaptation, lap_common.core.examples; "
        "bad = [m for m in ('zenoh', 'rerun', 'mujoco', 'vosk') if m in sys.modules]; "
        "print(','.join(bad))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == ""
