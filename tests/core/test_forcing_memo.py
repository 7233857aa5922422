"""A forcing term made by an adaptation reuses its parent's evaluation (``_PartsMemo``):
the numbers must be the ones a full evaluation of every edit gives, to the last bit."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from lap_common.core import dmp
from lap_common.core.adaptation import adapt
from lap_common.core.examples import (
    CorrectionSpec,
    EightSpec,
    TiltSpec,
    eight_correction,
    eight_demo,
)
from lap_common.core.serialize import dmp_from_arrays, dmp_to_arrays

SPEC = EightSpec(duration_s=6.0, rate_hz=250.0)


def _fresh(d: dmp.DMP) -> dmp.DMP:
    """The same DMP rebuilt from its arrays: no memo, no parent (what a load from disk is)."""
    return dmp_from_arrays(dmp_to_arrays(d))


def _chain(tilt: TiltSpec | None, splices: list[str]) -> list[dmp.DMP]:
    ln = dmp.learn(eight_demo(SPEC, tilt))
    out = [ln]
    for k, splice in enumerate(splices):
        d2, _ = eight_correction(
            SPEC, CorrectionSpec(target_scale=0.7 + 0.05 * (k % 5), seed=k), tilt
        )
        ln = adapt(ln, d2, splice=splice).after  # type: ignore[arg-type]
        out.append(ln)
    return out


@pytest.mark.parametrize("tilt", [None, TiltSpec()], ids=["position", "pose"])
def test_an_adapted_term_evaluates_as_a_full_evaluation_to_the_last_bit(
    tilt: TiltSpec | None,
) -> None:
    chain = _chain(tilt, ["smooth", "hard", "smooth", "smooth", "hard", "smooth"])
    u_grids = [np.linspace(0.0, 1.0, 1501), np.linspace(0.0, 1.2, 977)]  # beyond u = 1 too
    for ln in chain:
        full = _fresh(ln)
        assert len(full.forcing.edits) == len(ln.forcing.edits)
        for u in u_grids:
            for _ in range(2):  # the memo's own hit, then again
                a, b = ln.forcing.parts(u, ln.params), full.forcing.parts(u, full.params)
                for x, y in zip(a.known, b.known, strict=True):
                    assert np.array_equal(x, y)
                assert (a.residual is None) == (b.residual is None)
                if a.residual is not None:
                    assert np.array_equal(a.residual, b.residual)
        r1, r2 = ln.rollout(), full.rollout()
        assert np.array_equal(r1.y, r2.y) and np.array_equal(r1.yd, r2.yd)


def test_what_a_caller_does_to_the_parts_changes_no_later_evaluation() -> None:
    ln = _chain(None, ["smooth", "smooth"])[-1]
    u = np.linspace(0.0, 1.0, 801)
    want = ln.forcing(u, ln.params).copy()
    got = ln.forcing.parts(u, ln.params)
    for a in got.known:
        a[:] = 1e9  # a caller scribbling on what it was given
    assert np.array_equal(ln.forcing(u, ln.params), want)


def test_a_term_whose_parent_is_gone_evaluates_every_edit() -> None:
    chain = _chain(None, ["smooth", "smooth", "smooth"])
    last = chain[-1]
    want = _fresh(last).forcing(np.linspace(0.0, 1.0, 640), last.params)
    del chain
    gc.collect()
    assert last.forcing._parent is not None and last.forcing._parent() is None
    assert np.array_equal(last.forcing(np.linspace(0.0, 1.0, 640), last.params), want)


def test_equality_and_serialisation_ignore_the_memo() -> None:
    ln = _chain(None, ["smooth"])[-1]
    ln.forcing.parts(np.linspace(0.0, 1.0, 300), ln.params)
    again = _fresh(ln)
    for k, v in dmp_to_arrays(ln).items():
        assert np.array_equal(v, dmp_to_arrays(again)[k]), k
    assert "memo" not in repr(ln.forcing)


def test_a_lineage_keeps_one_set_of_evaluated_parts_and_the_parent_still_evaluates() -> None:
    """The child takes its parent's entry (memory: one per lineage, not one per version);
    the parent evaluated again gives its numbers anew."""
    chain = _chain(None, ["smooth", "smooth"])
    u = np.linspace(0.0, 1.0, 700)
    parent, child = chain[1], chain[2]
    want = _fresh(parent).forcing(u, parent.params)
    parent.forcing.parts(u, parent.params)
    assert len(parent.forcing._memo._entries) >= 1
    before = len(parent.forcing._memo._entries)
    child.forcing.parts(u, child.params)
    assert len(parent.forcing._memo._entries) == before - 1  # taken over by the child
    assert np.array_equal(parent.forcing(u, parent.params), want)
