"""``lap bench core``'s pose row on a short tilted eight (a few seconds, in process)."""

from __future__ import annotations

from lap_common.tools.bench import core


def test_the_pose_row_reports_both_libraries_with_sane_errors() -> None:
    p = core.bench_pose(1.0, 1)
    assert p["samples"] == 1001
    for name in core.POSE_LIBS:
        assert p[f"{name}_ms"] > 0.0
        # both reproduce the demonstration (the peer's Euler steps: 1.2 mm, 0.18 deg on
        # this 1 s eight); a swapped quaternion order (the peer wants w x y z) or a wrong
        # chart would cost tens of degrees, a lost or misaligned position tens of mm
        assert 0.0 < p[f"{name}_rmse_mm"] < 5.0, (name, p)
        assert 0.0 < p[f"{name}_rmse_deg"] < 1.0, (name, p)
    assert p["lap_rmse_mm"] < 0.05 and p["lap_rmse_deg"] < 0.01, p
    # the goal, orientation: LAP's error no larger than the peer's
    assert p["lap_rmse_deg"] <= p["movement_primitives_rmse_deg"], p
    assert p["speedup_vs_movement_primitives"] == (p["movement_primitives_ms"] / p["lap_ms"])
    lines = core.format_pose(p, p)
    assert lines[2].split()[0] == "lap" and lines[3].split()[0] == "movement_primitives"
    assert f"{p['lap_rmse_deg']:.5f}" in lines[2]
    assert lines[-1].startswith("lap is ")


def test_the_many_corrections_row_is_measured_on_bit_identical_results() -> None:
    r = core.bench_many_corrections(3, 1)
    assert r["corrections"] == 3 and r["bit_identical"] is True, r
    assert r["memo_ms"] > 0.0 and r["full_ms"] > 0.0 and r["first_ms"] > 0.0
    assert r["speedup"] == r["full_ms"] / r["memo_ms"]
