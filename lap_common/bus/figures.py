"""The paper's figures and tables in a Rerun recording, one view set per skill.

Entity layout (``<v>`` is the version, ``L<v>``, the adaptation that made it):

``skills/<skill>/fig5/<axis>/L<v>/<series>``      displacement per axis over ``time``: the
    trajectory's own time (L(n)'s clock), s; axes x, y, z (m) and, for a full pose,
    rx, ry, rz (the rotation vector from the tool pointing down, degrees)
``skills/<skill>/fig5/<axis>/L<v>/segment start`` ... ``window end``  the adaptation
    region and window as (near-)vertical lines across the axis's range
``skills/<skill>/forcing/<axis>/L<v>/<series>``   the forcing term per axis over the same
    ``time`` (u = t / tau), so that it lines up with the displacement as in Fig. 5
``skills/<skill>/fig6/L<v>/<series>``             the drawn shape (x, y), m
``skills/<skill>/numbers``                        the tables of its versions, the latest
    first (markdown): MSE per axis, whole and segment, the orientation errors, the drift
``skills/<skill>/production``                     its production runs (executor), a line each

Series have fixed colours that mean the same in every view (:data:`COLOURS`): D1 grey,
L(n) blue, D2 orange (aligned onto L(n)'s clock), L(n+1) green, T purple, the segment red,
the window yellow; their names say which version's figure they belong to (``L2: D2``).
:func:`skill_tab` is the view set of one skill: a tab per skill, not per version, because
every blueprint sent costs the SDK memory for good (rerun 0.41: ~2-6 MB each, measured), so
the learning service sends one only when a skill appears.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from lap_common.core.rotation import to_chart
from lap_common.core.trajectory import AXES

FloatArray = NDArray[np.float64]

TIME = "time"
#: Roles of the series and their colours (RGB), the same in every view.
COLOURS: dict[str, tuple[int, int, int]] = {
    "demonstration": (150, 150, 150),  # D1
    "before": (70, 130, 230),  # L(n)
    "correction": (245, 150, 40),  # D2, aligned onto L(n)'s clock
    "after": (60, 190, 90),  # L(n+1)
    "production": (200, 90, 220),  # T
    "segment": (230, 60, 60),
    "window": (230, 200, 60),
}
ROTATION_AXES = tuple(f"r{a}" for a in AXES)
#: The reference of the logged rotation vectors: the tool pointing down (x, y, z, w).
TOOL_DOWN_XYZW = np.array([0.0, 1.0, 0.0, 0.0])
#: Samples per series at most (a 60 s skill at 1 kHz is decimated to this).
MAX_POINTS = 4000


@dataclass(frozen=True)
class Curve:
    """One series: ``label`` (legend), ``role`` (its colour), ``y`` (n, 3) m on ``t`` (n,) s,
    and optionally ``orientation`` (n, 4) unit quaternions (x, y, z, w)."""

    label: str
    role: str
    t: FloatArray
    y: FloatArray
    orientation: FloatArray | None = None


def path(skill: str, version: int, kind: str, *parts: str) -> str:
    """The entity path of a part of version ``version``'s figures: ``kind`` fig5 and
    forcing take (axis, series), fig6 (series,); numbers and production are the skill's."""
    if kind in ("numbers", "production"):
        ps: tuple[str, ...] = ("skills", skill, kind)
    elif kind in ("fig5", "forcing"):
        ps = ("skills", skill, kind, parts[0], f"L{version}", *parts[1:])
    else:
        ps = ("skills", skill, kind, f"L{version}", *parts)
    return "/" + "/".join(rr.escape_entity_path_part(p) for p in ps)


def _decimate(n: int) -> slice:
    return slice(None, None, max(1, -(-n // MAX_POINTS)))


def _style(rec: rr.RecordingStream, entity: str, label: str, role: str, width: float = 1.5) -> None:
    # min-max aggregation: a boundary's two samples share a pixel column and must both show
    lines = rr.SeriesLines(
        colors=[COLOURS[role]], names=[label], widths=[width], aggregation_policy="minmax"
    )
    rec.log(entity, lines, static=True)


def _series(rec: rr.RecordingStream, entity: str, t: FloatArray, v: FloatArray) -> None:
    rec.send_columns(
        entity, indexes=[rr.TimeColumn(TIME, duration=t)], columns=rr.Scalars.columns(scalars=v)
    )


def _components(c: Curve) -> list[tuple[str, FloatArray]]:
    """(axis, values) of a curve: positions in m, and its orientation in degrees."""
    out = [(AXES[j], c.y[:, j]) for j in range(min(3, c.y.shape[1]))]
    if c.orientation is not None:
        r = np.degrees(to_chart(c.orientation, TOOL_DOWN_XYZW))
        out += [(ROTATION_AXES[j], r[:, j]) for j in range(3)]
    return out


def log_fig5(
    rec: rr.RecordingStream,
    skill: str,
    version: int,
    curves: Sequence[Curve],
    *,
    segment_s: tuple[float, float] | None = None,
    window_s: tuple[float, float] | None = None,
) -> None:
    """Displacement per axis of ``curves`` and the region's boundaries (Fig. 5, top)."""
    ranges: dict[str, list[float]] = {}
    for c in curves:
        k = _decimate(c.t.size)
        for axis, v in _components(c):
            entity = path(skill, version, "fig5", axis, c.label)
            _style(rec, entity, f"L{version}: {c.label}", c.role)
            _series(rec, entity, c.t[k], v[k])
            lo, hi = ranges.setdefault(axis, [np.inf, -np.inf])
            ranges[axis] = [min(lo, float(v.min())), max(hi, float(v.max()))]
    for name, bounds in (("segment", segment_s), ("window", window_s)):
        if bounds is None:
            continue
        for edge, t_b in zip(("start", "end"), bounds, strict=True):
            for axis, (lo, hi) in ranges.items():
                entity = path(skill, version, "fig5", axis, f"{name} {edge}")
                _style(rec, entity, f"L{version}: {name} {edge}", name,
                       width=3.0 if name == "segment" else 1.5)  # fmt: skip
                # a vertical line: two samples a microsecond apart, bottom to top
                _series(rec, entity, np.array([t_b, t_b + 1e-6]), np.array([lo, hi]))


def log_forcing(
    rec: rr.RecordingStream,
    skill: str,
    version: int,
    label: str,
    role: str,
    duration_s: float,
    u: FloatArray,
    f: FloatArray,
) -> None:
    """Forcing term ``f`` (n, d) at normalised times ``u`` (n,) over ``time`` = u·tau, s
    (Fig. 5, bottom). Columns beyond the positions are the orientation's (chart, 1/u²)."""
    names = [*AXES, *ROTATION_AXES]
    k = _decimate(u.size)
    for j in range(min(f.shape[1], len(names))):
        entity = path(skill, version, "forcing", names[j], label)
        _style(rec, entity, f"L{version}: {label}", role)
        _series(rec, entity, u[k] * duration_s, f[k, j])


def log_fig6(rec: rr.RecordingStream, skill: str, version: int, curves: Sequence[Curve]) -> None:
    """The drawn shapes (x, y) of ``curves`` (Fig. 6)."""
    for c in curves:
        k = _decimate(c.t.size)
        rec.log(
            path(skill, version, "fig6", c.label),
            rr.LineStrips2D(
                [c.y[k, :2]], colors=[COLOURS[c.role]], labels=[f"L{version}: {c.label}"]
            ),
            static=True,
        )


def log_numbers(rec: rr.RecordingStream, skill: str, tables: Sequence[str]) -> None:
    """The tables of a skill's versions (markdown each, the latest first), as one document
    shown when the recording opens."""
    rec.log(
        path(skill, 0, "numbers"),
        rr.TextDocument("\n\n".join(tables), media_type=rr.MediaType.MARKDOWN),
        static=True,
    )


def log_production(rec: rr.RecordingStream, skill: str, lines: Sequence[str]) -> None:
    """The production runs of a skill so far, one line each (a markdown list; static, so
    it shows whatever the time cursor)."""
    doc = f"### {skill}: production\n\n" + "\n".join(f"- {line}" for line in lines)
    rec.log(
        path(skill, 0, "production"),
        rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN),
        static=True,
    )


def mse_markdown(
    title: str,
    rows: Sequence[tuple[str, Sequence[float], Sequence[float]]],
    *,
    orientation: dict[str, dict[str, float]] | None = None,
    extra: Sequence[str] = (),
) -> str:
    """A version's tables: ``rows`` are (label, whole (3,), segment (3,)) in mm²."""
    lines = [
        f"### {title}",
        "",
        "| MSE (mm²) | whole X | whole Y | whole Z | segment X | segment Y | segment Z |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, whole, seg in rows:
        cells = [f"{v:.3f}" for v in (*whole, *seg)]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    if orientation is not None:
        lines += [
            "",
            "| orientation (°, geodesic) | mean | RMS | max |",
            "|---|---|---|---|",
        ]
        for key, stats in orientation.items():
            lines.append(
                f"| {key.replace('_', ' ')} | {stats['mean']:.3g} | {stats['rms']:.3g} | "
                f"{stats['max']:.3g} |"
            )
    if extra:
        lines += ["", *extra]
    return "\n".join(lines)


def skill_tab(skill: str, pose: bool, duration_s: float) -> rrb.Container:
    """The view set of one skill, all its versions: Fig. 5 (displacement and forcing per
    axis, one time axis: 0 to ``duration_s``), the orientation per axis for a full pose,
    Fig. 6 with the pen's trace, the tables and the production runs."""
    base = "/" + "/".join(rr.escape_entity_path_part(p) for p in ("skills", skill))
    shown = rrb.VisibleTimeRange(
        TIME,
        start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
        end=rrb.TimeRangeBoundary.absolute(seconds=duration_s),
    )

    def row(kind: str, axes: Sequence[str], unit: str) -> rrb.Horizontal:
        return rrb.Horizontal(
            *[
                rrb.TimeSeriesView(
                    origin=f"{base}/{kind}/{a}", name=f"{kind} {a}{unit}", time_ranges=shown
                )
                for a in axes
            ]
        )

    rows: list[rrb.Container] = [row("fig5", AXES, " (m)")]
    if pose:
        rows.append(row("fig5", ROTATION_AXES, " (°)"))
    rows.append(row("forcing", AXES, ""))
    rows.append(
        rrb.Horizontal(
            rrb.Spatial2DView(
                origin=f"{base}/fig6",
                # with the pen's actual trace on the plate (robot-sim's ink, up to the cursor)
                contents=[f"{base}/fig6/**", "/robot3d/pen_trace_2d"],
                name="Fig. 6: drawn shape (x, y) and the pen's trace",
            ),
            rrb.TextDocumentView(origin=f"{base}/numbers", name="tables"),
            rrb.TextDocumentView(origin=f"{base}/production", name="production"),
        )
    )
    return rrb.Vertical(*rows, name=skill)
