"""The DMP persists exactly: arrays → .npz → arrays → DMP rolls out identically."""

from __future__ import annotations

import io

import numpy as np
import pytest

from lap_common.core import adaptation
from lap_common.core.approximators import LWR, BSplineLS
from lap_common.core.dmp import DMP, learn
from lap_common.core.examples import EightSpec, eight_correction, eight_demo
from lap_common.core.serialize import SerializeError, dmp_from_arrays, dmp_to_arrays


def _roundtrip(dmp: DMP) -> DMP:
    buf = io.BytesIO()
    np.savez(buf, **dmp_to_arrays(dmp))  # type: ignore[arg-type]
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as z:
        return dmp_from_arrays({k: z[k] for k in z.files})


def _same(a: DMP, b: DMP) -> None:
    ra, rb = a.rollout(), b.rollout()
    np.testing.assert_allclose(rb.y, ra.y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rb.f, ra.f, rtol=0, atol=1e-12)
    u = np.linspace(-0.1, 1.1, 777)
    np.testing.assert_allclose(b.forcing_term(u), a.forcing_term(u), rtol=0, atol=1e-12)
    assert (b.duration_s, b.dt_s, b.params) == (a.duration_s, a.dt_s, a.params)


@pytest.fixture(scope="module")
def eight() -> tuple[DMP, object]:
    spec = EightSpec(duration_s=6.0, rate_hz=250.0)
    d1 = eight_demo(spec)
    d2, _ = eight_correction(spec)
    return learn(d1), d2


@pytest.mark.parametrize("splice", ["smooth", "hard"])
def test_adapted_versions_round_trip_exactly(eight: tuple[DMP, object], splice: str) -> None:
    l1, d2 = eight
    l2 = adaptation.adapt(l1, d2, splice=splice).after  # type: ignore[arg-type]
    l3 = adaptation.adapt(l2, d2, splice=splice).after  # type: ignore[arg-type]
    for dmp in (l1, l2, l3):
        _same(dmp, _roundtrip(dmp))
    assert len(_roundtrip(l3).forcing.edits) == 2


def test_lwr_base_round_trips() -> None:
    d1 = eight_demo(EightSpec(duration_s=4.0, rate_hz=250.0))
    for approx in (LWR(n_basis=50), BSplineLS(n_basis=40, degree=3)):
        dmp = learn(d1, approx)
        _same(dmp, _roundtrip(dmp))


def test_bad_arrays_are_refused(eight: tuple[DMP, object]) -> None:
    arrays = dmp_to_arrays(eight[0])  # type: ignore[arg-type]
    with pytest.raises(SerializeError, match="missing array 'base/t'"):
        dmp_from_arrays({k: v for k, v in arrays.items() if k != "base/t"})
    bad = dict(arrays, meta=np.frombuffer(b'{"format": 9}', dtype=np.uint8))
    with pytest.raises(SerializeError, match="unsupported"):
        dmp_from_arrays(bad)
