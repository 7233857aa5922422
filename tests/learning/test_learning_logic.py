"""D2 from a run's state samples: the approach is cut, the rest of L(n) appended."""

from __future__ import annotations

import numpy as np
import pytest

from lap_common.core.trajectory import Trajectory
from services.learning.logic import LearningError, RunSamples, assemble_d2


def test_assemble_d2_cuts_the_approach_and_completes_the_run() -> None:
    ref_t = np.linspace(0.0, 2.0, 201)
    ref = Trajectory(ref_t, np.column_stack([ref_t, 0 * ref_t, 0 * ref_t]))
    s = RunSamples.empty()
    for k in range(50):  # approach: progress 0
        s.append(0.01 * k, (-1.0 + 0.02 * k, 0.0, 0.0), False, 0.0)
    for k in range(100):  # along the path, impedance in the middle, up to 1 s
        t = 0.5 + 0.01 * k
        s.append(t, (0.01 * k, 0.001 if 30 <= k < 60 else 0.0, 0.0), 30 <= k < 60, k / 200)
    s.append(0.5, (0, 0, 0), False, 0.1)  # out of order: ignored
    d2 = assemble_d2(s, ref)
    assert d2.t[0] == 0.0 and d2.y[0, 0] == 0.0  # the last sample before moving
    assert d2.impedance is not None and d2.impedance.sum() == 30
    assert d2.t[-1] == pytest.approx(0.99 + 1.01, abs=1e-9)
    np.testing.assert_allclose(d2.y[-1], ref.y[-1])
    done = assemble_d2(s, ref, complete=True)
    assert done.n == 100
    with pytest.raises(LearningError, match="not started"):
        assemble_d2(RunSamples([0.0, 0.1], [(0, 0, 0)] * 2, [False] * 2, [0.0, 0.0]), ref)
