"""The demo's guards, fast and in-process: it waits for named services with a deadline
instead of starting its own, fails on results that cannot be right, and its tables keep
their columns apart whatever the values."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest

from lap_common.bus.registry import SERVICES
from lap_common.tools.cli import main
from lap_common.tools.cli.demo import format_report, table
from lap_common.tools.demo.checks import MAX_MSE_MM2, implausible
from lap_common.tools.demo.run import PAPER
from lap_common.tools.demo.stack import ServicesMissingError, wait_for_services
from lap_common.tools.supervisor import clean_env, router_process


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += s


def test_wait_returns_once_every_service_answers() -> None:
    clock = FakeClock()
    up_at = {"robot-sim": 0.0, "speech": 3.0, "learning": 5.0}
    asked: list[list[str]] = []

    def probe(endpoint: str, names: list[str]) -> dict[str, str]:
        asked.append(list(names))
        return {n: "no reply" for n in names if clock.t < up_at[n]}

    wait_for_services("tcp/x:1", list(up_at), 30.0, probe=probe, sleep=clock.sleep, clock=clock)
    assert 5.0 <= clock.t <= 6.0
    assert asked[0] == list(up_at) and asked[-1] == ["learning"]  # asks only who is missing


def test_wait_fails_at_its_deadline_naming_the_missing() -> None:
    clock = FakeClock()

    def probe(endpoint: str, names: list[str]) -> dict[str, str]:
        return {n: "no reply on lap/status/" + n for n in names if n != "speech"}

    with pytest.raises(ServicesMissingError) as err:
        wait_for_services(
            "tcp/127.0.0.1:7447", ["speech", "learning"], 4.0,
            probe=probe, sleep=clock.sleep, clock=clock,
        )  # fmt: skip
    msg = str(err.value)
    assert "learning: no reply on lap/status/learning" in msg and "speech" not in msg
    assert "within 4 s" in msg and "tcp/127.0.0.1:7447" in msg
    assert 4.0 <= clock.t < 5.0  # no sleep beyond the deadline


def test_demo_told_where_the_services_are_never_starts_its_own(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A router with no services on LAP_ZENOH_CONNECT: the demo waits, then fails clearly
    (the compose finding: it had started a second stack inside the demo's container).
    Its own router: the suite's shared one may carry other tests' services."""
    for var in ("LAP_SESSION", "LAP_ZENOH_USER", "LAP_ZENOH_PASSWORD_FILE"):
        monkeypatch.delenv(var, raising=False)
    with router_process(env=clean_env()) as router:
        monkeypatch.setenv("LAP_ZENOH_CONNECT", router.endpoint)
        code = main(["demo", "--trials", "1", "--wait", "1.5", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 1
    assert f"the services on {router.endpoint} did not all answer within 1.5 s" in err
    assert all(f"{entry.name}: no reply" in err for entry in SERVICES), err
    assert not (tmp_path / "o" / "recordings").exists()  # nothing started here
    assert main(["demo", "--wait", "0"]) == 1
    assert main(["demo", "--out", "/proc/lap-demo"]) == 1  # not writable: said, no traceback
    assert "--out /proc/lap-demo: cannot create it" in capsys.readouterr().err


def _report(l1: float = 500.0, l2: float = 0.1, *, axes: int = 2) -> dict[str, Any]:
    def mse(v: float) -> dict[str, list[float]]:
        return {"full": [v] * axes, "segment": [v * 2] * axes}

    row = {"seed": 1, "splice": "smooth", "outside_rms_mm": 0.0, "production": None,
           "mse_mm2": {"L1_vs_D2": mse(l1), "L2_vs_D2": mse(l2)}}  # fmt: skip
    mean = {"smooth": {"mse_mm2": copy.deepcopy(row["mse_mm2"]), "outside_rms_mm": 0.0}}
    return {"trials": [row], "mean": mean, "paper": PAPER, "wall_s": 1.0}


def test_plausible_results_pass() -> None:
    assert implausible(_report()) == []
    assert implausible(_report(l1=4000.0, l2=60.0, axes=3)) == []


def test_the_hard_splice_may_be_worse_than_l1_but_not_absurd() -> None:
    """The baseline is shown because it can fail: worse than L1 in the segment is a result,
    an MSE of 10^6 mm² is not."""
    for l2 in (600.0, 1.18e4):  # 1.18e4: a hard splice measured beside two test suites
        report = _report(500.0, l2)
        for row in report["trials"]:
            row["splice"] = "hard"
        assert implausible(report) == [], l2
    report = _report(1.18e4, 600.0)  # L1 vs D2 is a correction of centimetres, whatever splice
    for row in report["trials"]:
        row["splice"] = "hard"
    assert any("L1_vs_D2" in p for p in implausible(report))
    report = _report(500.0, 1.0e6)
    for row in report["trials"]:
        row["splice"] = "hard"
    assert any("MSE X = 1e+06" in p for p in implausible(report))


@pytest.mark.parametrize(
    ("l1", "l2", "expect"),
    [
        (1.0e6, 0.1, "L1_vs_D2 full MSE X = 1e+06 mm²"),  # the compose finding's MSE
        (500.0, float("nan"), "L2_vs_D2 full MSE X = nan"),
        (500.0, float("inf"), "L2_vs_D2 segment MSE Y = inf"),
        (500.0, 600.0, "L2 is no closer to D2 in the corrected segment than L1"),
        (500.0, -1.0, "L2_vs_D2 full MSE X = -1.0"),
    ],
)
def test_results_that_cannot_be_right_are_named(l1: float, l2: float, expect: str) -> None:
    problems = implausible(_report(l1, l2))
    assert any(expect in p for p in problems), problems
    assert all(p.startswith("trial 1 (smooth): ") for p in problems)
    assert MAX_MSE_MM2 < 1.0e6


def test_table_columns_never_run_together() -> None:
    rows = [["L1 vs D2", "smooth", "1", "1234567.891", "0.001"], ["L2", "hard", "12", "1.0", "2"]]
    lines = table(["", "splice", "trial", "X", "Y"], rows, left=2)
    cells = [line.split() for line in lines[1:]]
    assert cells[0] == ["L1", "vs", "D2", "smooth", "1", "1234567.891", "0.001"]
    assert len({len(line) for line in lines[1:]}) == 1  # aligned
    x_end = lines[0].index("X") + 1
    assert all(line[x_end - 1] != " " and line[x_end] == " " for line in lines[1:])  # right-aligned


def test_report_tables_hold_huge_and_three_axis_values() -> None:
    text = format_report(_report(l1=123456789.0, l2=987654.321, axes=3))
    rows = [ln.split() for ln in text.splitlines() if ln.startswith(("L1 vs D2", "L2 vs D2"))]
    # label (3 words), splice, trial, then one number per axis (the paper's: x, y only)
    assert len(rows) == 12
    assert all(len(r) == 5 + (2 if r[3] == "paper" else 3) for r in rows), rows
    assert ["L1", "vs", "D2", "smooth", "1", *["246913578.000"] * 3] in rows
