"""Exact persistence of learned DMPs: to and from a dict of numpy arrays (numpy only).

A DMP (y0, goal, duration, dt, :class:`~lap_common.core.dmp.DMPParams` and a
:class:`~lap_common.core.dmp.ForcingTerm` = a fitted base function plus the edits of
every adaptation) becomes a flat ``dict[str, ndarray]`` that ``numpy.savez`` writes and
``numpy.load`` reads back bit for bit, so a reloaded DMP rolls out identically.

Layout (``<p>`` is a prefix): ``meta`` is a JSON string (uint8 bytes) naming the
kinds of the base and of each edit; arrays: ``y0``, ``goal``, ``scalars`` (duration_s,
dt_s, alpha_z, beta_z, alpha_x), ``base/...`` and ``edit<i>/...``. A B-spline is its
knots ``t``, coefficients ``c`` and degree; an LWR function is ``centres``, ``widths``,
``weights`` and ``alpha_x``. A pose DMP also has ``orientation_goal`` (4,), the unit
quaternion (x, y, z, w) its orientation chart is relative to.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import BSpline

from lap_common.core.adaptation import HardReplacement, SmoothCorrection
from lap_common.core.approximators import LWRFunction, SplineFunction
from lap_common.core.dmp import DMP, DMPParams, ForcingTerm, SegmentEdit

FORMAT = 1

Arrays = dict[str, NDArray[Any]]


class SerializeError(ValueError):
    """The arrays do not describe a DMP of this format."""


def _fn_to(prefix: str, fn: object, out: Arrays) -> str:
    if isinstance(fn, SplineFunction):
        out[f"{prefix}/t"] = np.asarray(fn.spline.t, dtype=np.float64)
        out[f"{prefix}/c"] = np.asarray(fn.spline.c, dtype=np.float64)
        out[f"{prefix}/k"] = np.array([fn.spline.k], dtype=np.int64)
        out[f"{prefix}/extrapolate"] = np.array([bool(fn.spline.extrapolate)])
        return "spline"
    if isinstance(fn, LWRFunction):
        out[f"{prefix}/centres"] = np.asarray(fn.centres, dtype=np.float64)
        out[f"{prefix}/widths"] = np.asarray(fn.widths, dtype=np.float64)
        out[f"{prefix}/weights"] = np.asarray(fn.weights, dtype=np.float64)
        out[f"{prefix}/alpha_x"] = np.array([fn.alpha_x], dtype=np.float64)
        return "lwr"
    raise SerializeError(f"cannot serialise a fitted function of type {type(fn).__name__}")


def _get(arrays: Arrays, key: str) -> NDArray[Any]:
    try:
        return np.asarray(arrays[key])
    except KeyError:
        raise SerializeError(f"missing array {key!r}") from None


def _fn_from(prefix: str, kind: str, arrays: Arrays) -> SplineFunction | LWRFunction:
    if kind == "spline":
        spline = BSpline(
            _get(arrays, f"{prefix}/t").astype(np.float64),
            _get(arrays, f"{prefix}/c").astype(np.float64),
            int(_get(arrays, f"{prefix}/k")[0]),
            extrapolate=bool(_get(arrays, f"{prefix}/extrapolate")[0]),
        )
        return SplineFunction(spline)
    if kind == "lwr":
        return LWRFunction(
            _get(arrays, f"{prefix}/centres").astype(np.float64),
            _get(arrays, f"{prefix}/widths").astype(np.float64),
            _get(arrays, f"{prefix}/weights").astype(np.float64),
            float(_get(arrays, f"{prefix}/alpha_x")[0]),
        )
    raise SerializeError(f"unknown function kind {kind!r}")


def dmp_to_arrays(dmp: DMP) -> Arrays:
    """The DMP as a dict of numpy arrays (``numpy.savez``-ready, no pickling)."""
    out: Arrays = {
        "y0": np.asarray(dmp.y0, dtype=np.float64),
        "goal": np.asarray(dmp.goal, dtype=np.float64),
        "scalars": np.array(
            [
                dmp.duration_s,
                dmp.dt_s,
                dmp.params.alpha_z,
                dmp.params.beta_z,
                dmp.params.alpha_x,
            ],
            dtype=np.float64,
        ),
    }
    if dmp.orientation_goal is not None:
        out["orientation_goal"] = np.asarray(dmp.orientation_goal, dtype=np.float64)
    edits: list[dict[str, Any]] = []
    meta: dict[str, Any] = {
        "format": FORMAT,
        "target": dmp.forcing.target,
        "n_basis": dmp.forcing.n_basis,
        "base": _fn_to("base", dmp.forcing.base, out),
        "edits": edits,
    }
    for i, edit in enumerate(dmp.forcing.edits):
        p = f"edit{i}"
        if isinstance(edit, SmoothCorrection):
            out[f"{p}/span"] = np.array([edit.u_start, edit.u_end, edit.ramp], dtype=np.float64)
            edits.append({"kind": "smooth", "fn": _fn_to(f"{p}/fn", edit.shape, out)})
        elif isinstance(edit, HardReplacement):
            out[f"{p}/span"] = np.array([edit.u_start, edit.u_end], dtype=np.float64)
            edits.append({"kind": "hard", "fn": _fn_to(f"{p}/fn", edit.forcing, out)})
        else:
            raise SerializeError(f"cannot serialise an edit of type {type(edit).__name__}")
    out["meta"] = np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8).copy()
    return out


def dmp_from_arrays(arrays: Arrays) -> DMP:
    """Inverse of :func:`dmp_to_arrays`; raises :class:`SerializeError` naming the problem."""
    try:
        meta = json.loads(bytes(_get(arrays, "meta").astype(np.uint8)).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SerializeError(f"meta is not JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SerializeError(f"unsupported DMP format {meta!r}")
    scalars = _get(arrays, "scalars").astype(np.float64)
    if scalars.shape != (5,):
        raise SerializeError(f"scalars must hold 5 numbers, got shape {scalars.shape}")
    params = DMPParams(
        alpha_z=float(scalars[2]), beta_z=float(scalars[3]), alpha_x=float(scalars[4])
    )
    edits: list[SegmentEdit] = []
    for i, e in enumerate(meta.get("edits", [])):
        p = f"edit{i}"
        span = _get(arrays, f"{p}/span").astype(np.float64)
        fn = _fn_from(f"{p}/fn", str(e.get("fn")), arrays)
        if e.get("kind") == "smooth" and isinstance(fn, SplineFunction):
            edits.append(SmoothCorrection(float(span[0]), float(span[1]), float(span[2]), fn))
        elif e.get("kind") == "hard" and isinstance(fn, LWRFunction):
            edits.append(HardReplacement(float(span[0]), float(span[1]), fn))
        else:
            raise SerializeError(f"edit {i}: unknown kind {e!r}")
    target = meta.get("target")
    if target not in ("position", "forcing"):
        raise SerializeError(f"unknown forcing target {target!r}")
    forcing = ForcingTerm(
        _fn_from("base", str(meta.get("base")), arrays),
        target,
        int(meta["n_basis"]),
        tuple(edits),
    )
    y0 = _get(arrays, "y0").astype(np.float64)
    q_goal = None
    if "orientation_goal" in arrays:
        q_goal = _get(arrays, "orientation_goal").astype(np.float64)
        if q_goal.shape != (4,) or abs(float(np.linalg.norm(q_goal)) - 1.0) > 1e-6:
            raise SerializeError(f"orientation_goal must be a unit quaternion, got {q_goal!r}")
        if y0.shape[0] < 4:
            raise SerializeError(f"a pose DMP needs 3 orientation coordinates, y0 is {y0.shape}")
    return DMP(
        y0,
        _get(arrays, "goal").astype(np.float64),
        float(scalars[0]),
        float(scalars[1]),
        forcing,
        params,
        q_goal,
    )
