"""Results that cannot be right: a demo run that produced them fails instead of printing them.

A demo whose services were overloaded, or that measured something other than it meant to
(a second stack, a stale recording), can still print tables. On the eight and the
pick-and-place, D2 differs from L1 by a correction of a few centimetres: every MSE is at
most a few thousand mm², and re-learning the corrected segment with the smooth splice
brings L2 closer to D2 there than L1 was (the hard splice, the baseline, need not). A
trial outside that is reported as a failure, naming the value.
"""

from __future__ import annotations

import math
from typing import Any

#: Above this MSE (mm², one axis; 100 mm RMS) a trial of the demo's tasks is not a
#: measurement: the corrections move the pen by centimetres, the paper's worst is 605 mm².
MAX_MSE_MM2 = 1.0e4
#: ... except the hard splice's L2 (the paper's baseline, which drifts: measured 19 to 2544
#: mm² on one machine, 1.18e4 mm² once beside two test suites at load ~5): above this
#: (316 mm RMS, the size of the eight itself) it is no result either, e.g. the compose
#: finding's 7e5 mm².
MAX_HARD_L2_MSE_MM2 = 1.0e5


def implausible(
    report: dict[str, Any],
    max_mse_mm2: float = MAX_MSE_MM2,
    max_hard_l2_mse_mm2: float = MAX_HARD_L2_MSE_MM2,
) -> list[str]:
    """What cannot be right in ``report`` (``lap demo``'s report.json), one line each."""
    problems = []
    for row in report.get("trials", []):
        where = f"trial {row['seed']} ({row['splice']})"
        mse = row["mse_mm2"]
        for which in ("L1_vs_D2", "L2_vs_D2"):
            limit = (
                max_hard_l2_mse_mm2
                if row["splice"] == "hard" and which == "L2_vs_D2"
                else max_mse_mm2
            )
            for part in ("full", "segment"):
                values = mse[which][part]
                for axis, v in zip("XYZ", values, strict=False):
                    if not math.isfinite(v) or v < 0:
                        problems.append(f"{where}: {which} {part} MSE {axis} = {v}")
                    elif v > limit:
                        problems.append(
                            f"{where}: {which} {part} MSE {axis} = {v:.4g} mm² "
                            f"(> {limit:.0e} mm²: not a measurement of this task)"
                        )
        before = sum(mse["L1_vs_D2"]["segment"])
        after = sum(mse["L2_vs_D2"]["segment"])
        # the method (the smooth splice) must bring L2 closer; the hard splice is the
        # paper's baseline, shown because it can fail (measured: 19 to 2544 mm² on the
        # same machine, against L1's 825)
        if row["splice"] == "hard":
            continue
        if math.isfinite(before) and math.isfinite(after) and after >= before:
            problems.append(
                f"{where}: L2 is no closer to D2 in the corrected segment than L1 "
                f"({after:.4g} >= {before:.4g} mm², summed over the axes)"
            )
    return problems
