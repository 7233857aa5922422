"""Rerun recordings: one set-up for every service, the default blueprint, and a reader.

- Every process of a session logs under the same application id (``lap``) and
  recording id (the session id: :mod:`lap_common.bus.session`) into its own
  file ``<LAP_RECORDINGS_DIR>/<session>/<service>.rrd`` (default directory
  ``recordings``), so ``rerun recordings/<session>/*.rrd`` opens them as one recording.
  Optionally the same data is streamed live to a viewer (``LAP_RERUN_CONNECT`` /
  ``lap up --rerun-connect URL`` / ``--rerun-viewer``, e.g.
  ``rerun+http://127.0.0.1:9876/proxy``), if one listens there when the stream opens.
- Rerun analytics: the Python SDK (0.41) sends none — only the viewer does, and it can
  be turned off once with ``rerun analytics disable`` (see docs/backbone.md).
- Entity paths (what the blueprint shows):

  ``displacement/<axis>/<name>``   position per axis over ``time`` (s), e.g. D1, L1, D2, L2, T
  ``displacement/<axis>/segment``  markers at the corrected segment and window boundaries
  ``displacement/r<axis>/<name>``  a full pose's orientation per axis over ``time``: the
                                   rotation vector from the tool pointing down, degrees
  ``path3d/<name> tool``           a full pose's tool frame (x red, y green, z blue) along
                                   the 3-D path, every 1/40 of it
  ``forcing/<axis>/<name>``        forcing term per axis over the ``phase`` step
  ``shape2d/<name>``, ``path3d/<name>``   the drawn shape (x, y) and the 3-D path
  ``mse/<label>/<axis>``           MSE per axis (m²) over the ``iteration`` sequence
  ``commands``                     the command log (text)
"""

from __future__ import annotations

import logging
import os
import socket
import warnings
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray
from rerun.chunk import RrdReader

from lap_common.bus.session import VIEWS_FILE

# the session id functions live in a light module; re-exported here (the set-up's API)
from lap_common.bus.session import check_session_id as check_session_id
from lap_common.bus.session import new_session_id as new_session_id
from lap_common.bus.session import recordings_root as recordings_root
from lap_common.bus.session import session_id as session_id
from lap_common.core.rotation import quat_to_matrix, to_chart
from lap_common.core.trajectory import AXES, Trajectory

log = logging.getLogger(__name__)

APPLICATION_ID = "lap"
TIME = "time"
PHASE = "phase"
ITERATION = "iteration"
COMMANDS = "commands"
#: Orientation axes of the displacement views: rotation vector components.
ROTATION_AXES = tuple(f"r{a}" for a in AXES)
#: The reference of the logged rotation vectors: the tool pointing down (x, y, z, w).
TOOL_DOWN_XYZW = np.array([0.0, 1.0, 0.0, 0.0])
#: Tool frames drawn along a 3-D path, and their axis length, m.
TOOL_TRIADS = 40
TOOL_AXIS_M = 0.02

FloatArray = NDArray[np.float64]


# ------------------------------------------------------------------ set-up


def recording_path(service: str, session: str | None = None, root: Path | None = None) -> Path:
    return (root or recordings_root()) / (session or session_id()) / f"{service}.rrd"


def save_views(bp: rrb.Blueprint, session: str | None = None,
               root: Path | None = None) -> Path:  # fmt: skip
    """Save ``bp`` as the session's blueprint file (:data:`VIEWS_FILE`, replaced whole).

    Open it first: ``rerun DIR/lap.rbl DIR/*.rrd``. rerun 0.41 loads the files at once and
    keeps the last *default* blueprint that arrives, but lays out views of its own, for
    good, when data arrive before any blueprint. The learning service's file carries the
    same blueprints as this file, the latest last; the other services' files carry none.
    So the views file keeps the viewer's own layout out, and whatever the order in which
    the files arrive, the last default is the learning service's latest (measured: a
    services' default in every file made the outcome depend on the order of arrival).
    """
    path = recording_path("lap", session, root).with_name(VIEWS_FILE)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{VIEWS_FILE}.{os.getpid()}.tmp")
    bp.save(APPLICATION_ID, str(tmp))
    os.replace(tmp, path)
    return path


#: The live viewer's URL (``rerun+http://127.0.0.1:9876/proxy``), set by ``lap up
#: --rerun-connect`` / ``--rerun-viewer`` for every service; compose passes it through.
CONNECT_VAR = "LAP_RERUN_CONNECT"


def viewer_address(url: str) -> tuple[str, int]:
    """``(host, port)`` of a ``rerun+http(s)://HOST:PORT/proxy`` URL (ValueError if not one)."""
    parts = urlsplit(url)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise ValueError(f"{url!r}: expected rerun+http://HOST:PORT/proxy")
    try:
        port = parts.port
    except ValueError:
        raise ValueError(f"{url!r}: bad port") from None
    return parts.hostname, port or (443 if parts.scheme == "rerun+https" else 9876)


def viewer_listening(url: str, timeout_s: float = 1.0) -> bool:
    """Whether something accepts TCP connections at the viewer URL's host and port."""
    try:
        host, port = viewer_address(url)
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


def _unused(path: Path) -> Path:
    """``path``, or the first ``<stem>.<n>.rrd`` beside it that does not exist yet."""
    n = 0
    candidate = path
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}.{n}{path.suffix}")
    return candidate


def open_recording(
    service: str,
    *,
    session: str | None = None,
    root: Path | None = None,
    connect: str | None = None,
    blueprint: bool = True,
    footer: bool = False,
) -> rr.RecordingStream:
    """A recording stream saving to ``<root>/<session>/<service>.rrd`` (and live to ``connect``).

    When that file exists (the service restarted within the session, e.g. after a crash),
    the stream goes to ``<service>.1.rrd``, ``<service>.2.rrd``, ...: nothing recorded
    earlier is overwritten, and the same recording id makes rerun open them as one.
    Call :func:`close_recording` at the end (it flushes the stream and closes the file).

    ``footer``: write rerun's RRD footer (a manifest of every chunk, for random access) when
    the file is closed. Off by default: rerun 0.41's file sink keeps that manifest, a row
    per chunk, in memory until the stream closes, so a service would grow with every chunk
    it ever logs (measured: the learning service over Zenoh, 200 corrections, grew 0.21 MB
    per correction with the footer, 0.06 MB without, 0.03 MB with no recording at all;
    ~0.7 KB per chunk of a series, ~2.5 KB per static chunk). The viewer and :func:`read_rrd`
    read a file from start to end either way, as they read a killed service's file (which
    never gets its footer); ``rerun rrd merge`` writes a copy with one.
    """
    session = check_session_id(session or session_id())
    path = _unused(recording_path(service, session, root))
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=session, send_properties=False)
    sinks: list[Any] = [rr.FileSink(str(path), write_footer=footer)]
    url = connect or os.environ.get(CONNECT_VAR)
    if url:
        if viewer_listening(url):
            sinks.append(rr.GrpcSink(url))
        else:
            # rerun 0.41 would keep retrying: set_sinks stalls ~5 s, close_recording ~6 s
            # (measured), longer than lap up waits for a stopping service (5 s)
            log.warning("no Rerun viewer listens at %s: recording to %s only", url, path)
    rec.set_sinks(*sinks, default_blueprint=default_blueprint() if blueprint else None)
    rec.log(
        entity("services", service), rr.TextDocument(f"{service} pid {os.getpid()}"), static=True
    )
    return rec


def flush(rec: rr.RecordingStream, timeout_s: float = 2.0) -> None:
    """Hand everything logged so far to the sinks (at most ``timeout_s``).

    Call it after a burst of logging (a learned version, a production cycle): rerun 0.41
    otherwise lets its pending batches grow with every burst (measured: +0.45 MB per
    10 s trajectory logged, flat with a flush after each).
    """
    try:
        rec.flush(timeout_sec=timeout_s)
    except RuntimeError as exc:  # rerun 0.41: raised when the live viewer is unreachable
        log.warning("recording flush: %s (the .rrd file is still written)", exc)


def close_recording(rec: rr.RecordingStream, timeout_s: float = 2.0) -> None:
    """Flush (at most ``timeout_s``: an unreachable live viewer must not hold up a shutdown)
    and close the file (with its footer only if it was opened with one)."""
    flush(rec, timeout_s)
    rec.disconnect()


def blueprint_with(tabs: Sequence[rrb.Container]) -> rrb.Blueprint:
    """The default views with ``tabs`` (e.g. one per skill version) first."""
    return rrb.Blueprint(rrb.Tabs(*tabs, *static_tabs()), collapse_panels=True)


def static_tabs() -> list[rrb.Container]:
    """The views every recording has: the robot (robot-sim's: :func:`robot_views`) with
    the command log (services, voice, feedback)."""
    arm, mode, joints, forces, mode_plot = robot_views()
    return [
        rrb.Horizontal(
            arm,
            rrb.Vertical(
                mode,
                joints,
                forces,
                mode_plot,
                rrb.TextLogView(origin=f"/{COMMANDS}", name="commands: voice, feedback, steps"),
                row_shares=[1, 3, 3, 2, 4],
            ),
            column_shares=[3, 2],
            name="robot",
        )
    ]


def default_blueprint() -> rrb.Blueprint:
    """The views a recording opens with before the learning service has sent its own (a tab
    per skill version, :mod:`lap_common.bus.figures`): every version's tables, the robot and
    the logs."""
    tables = rrb.TextDocumentView(origin="/skills", contents="/skills/**", name="tables")
    return blueprint_with([rrb.Horizontal(tables, name="skills")])


# ------------------------------------------------------------------ logging helpers


def entity(*parts: str) -> str:
    """An entity path from unescaped parts: ``entity("mse", "L1 vs D2", "x")``."""
    return "/" + "/".join(rr.escape_entity_path_part(p) for p in parts)


def _axis(j: int) -> str:
    return AXES[j] if j < len(AXES) else f"q{j}"


def log_trajectory(rec: rr.RecordingStream, name: str, traj: Trajectory) -> None:
    """Displacement per axis over time, the 2-D shape and the 3-D path of ``traj``."""
    times = rr.TimeColumn(TIME, duration=traj.t)
    for j in range(traj.dims):
        rec.send_columns(
            entity("displacement", _axis(j), name),
            indexes=[times],
            columns=rr.Scalars.columns(scalars=traj.y[:, j]),
        )
    if traj.dims >= 2:
        rec.log(entity("shape2d", name), rr.LineStrips2D([traj.y[:, :2]]), static=True)
    if traj.dims >= 3:
        rec.log(entity("path3d", name), rr.LineStrips3D([traj.y[:, :3]]), static=True)
    if traj.orientation is not None:
        r_deg = np.degrees(to_chart(traj.orientation, TOOL_DOWN_XYZW))
        for j, axis in enumerate(ROTATION_AXES):
            rec.send_columns(
                entity("displacement", axis, name),
                indexes=[times],
                columns=rr.Scalars.columns(scalars=r_deg[:, j]),
            )
        if traj.dims == 3:
            log_tool_frames(rec, name, traj)


def log_tool_frames(rec: rr.RecordingStream, name: str, traj: Trajectory) -> None:
    """The tool frame (arrows: x red, y green, z blue) at :data:`TOOL_TRIADS` samples."""
    assert traj.orientation is not None
    idx = np.unique(np.linspace(0, traj.n - 1, TOOL_TRIADS).round().astype(int))
    R = quat_to_matrix(traj.orientation[idx])  # (k, 3, 3): columns are the tool's axes
    origins = np.repeat(traj.y[idx, :3], 3, axis=0)
    vectors = np.transpose(R, (0, 2, 1)).reshape(-1, 3) * TOOL_AXIS_M
    colors = np.tile(np.array([[230, 60, 60], [60, 190, 60], [60, 110, 230]]), (idx.size, 1))
    rec.log(
        entity("path3d", f"{name} tool"),
        rr.Arrows3D(vectors=vectors, origins=origins, colors=colors, radii=0.0008),
        static=True,
    )


def log_segment(
    rec: rr.RecordingStream, traj: Trajectory, bounds_s: Sequence[float], label: str = "segment"
) -> None:
    """Markers on the displacement plots at segment (and window) boundary times, s."""
    b = np.asarray(sorted(bounds_s), dtype=np.float64)
    for j in range(min(traj.dims, len(AXES))):
        y = np.interp(b, traj.t, traj.y[:, j])
        rec.send_columns(
            entity("displacement", AXES[j], label),
            indexes=[rr.TimeColumn(TIME, duration=b)],
            columns=rr.Scalars.columns(scalars=y),
        )
        rec.log(
            entity("displacement", AXES[j], label), rr.SeriesPoints(markers="cross"), static=True
        )


def log_forcing_term(
    rec: rr.RecordingStream, name: str, phase: FloatArray, forcing: FloatArray
) -> None:
    """Forcing term ``forcing`` (n, d) over the canonical phase ``phase`` (n,), 1 → 0.

    The ``phase`` timeline counts steps k = 0..n-1 along the phase; the phase value
    itself is logged as ``forcing/phase``.
    """
    f = np.asarray(forcing, dtype=np.float64).reshape(len(phase), -1)
    steps = rr.TimeColumn(PHASE, sequence=np.arange(len(phase)))
    for j in range(f.shape[1]):
        rec.send_columns(
            entity("forcing", _axis(j), name),
            indexes=[steps],
            columns=rr.Scalars.columns(scalars=f[:, j]),
        )
    rec.send_columns(
        "forcing/phase", indexes=[steps], columns=rr.Scalars.columns(scalars=np.asarray(phase))
    )


def log_mse(
    rec: rr.RecordingStream, label: str, mse_m2: Sequence[float], iteration: int = 0
) -> None:
    """MSE per axis (m²) of one comparison, e.g. ``label='L2 vs D2'``."""
    rec.set_time(ITERATION, sequence=iteration)
    for axis, value in zip(AXES, mse_m2, strict=False):
        rec.log(entity("mse", label, axis), rr.Scalars([float(value)]))


def log_command(rec: rr.RecordingStream, text: str, level: str = "INFO") -> None:
    rec.log(COMMANDS, rr.TextLog(text, level=level))


# ------------------------------------------------------------------ reader


@dataclass
class Series:
    """Values logged on one entity, sorted by the timeline's index (s for durations)."""

    entity: str
    timeline: str | None
    index: FloatArray
    values: FloatArray


@dataclass
class RecordingData:
    """What one or more ``.rrd`` files hold for one recording (application id + recording id)."""

    application_id: str
    recording_id: str
    files: list[Path]
    #: entity → component → list of (index by timeline, values) chunks
    _rows: dict[str, dict[str, list[tuple[dict[str, NDArray[Any]], list[Any]]]]] = field(
        default_factory=dict, repr=False
    )

    @property
    def entities(self) -> list[str]:
        return sorted(self._rows)

    def _chunks(
        self, entity: str, component: str
    ) -> list[tuple[dict[str, NDArray[Any]], list[Any]]]:
        ent = _norm(entity)
        if ent not in self._rows:
            raise KeyError(f"no entity {ent!r} in {', '.join(map(str, self.files))}")
        comps = self._rows[ent]
        if component not in comps:
            raise KeyError(f"entity {ent!r} has no {component!r} (has {sorted(comps)})")
        return comps[component]

    def scalars(self, entity: str, timeline: str | None = TIME) -> Series:
        """The ``Scalars`` logged on ``entity`` indexed by ``timeline`` (None: row order)."""
        idx_parts: list[NDArray[Any]] = []
        val_parts: list[FloatArray] = []
        for index, values in self._chunks(entity, "Scalars:scalars"):
            rows = np.asarray([np.asarray(v, dtype=np.float64) for v in values], dtype=np.float64)
            val_parts.append(rows.reshape(len(values), -1))
            if timeline is None:
                idx_parts.append(np.arange(len(values), dtype=np.float64))
            elif timeline in index:
                idx_parts.append(index[timeline])
            else:
                raise KeyError(
                    f"{entity}: not logged on timeline {timeline!r} (has {sorted(index)})"
                )
        idx = np.concatenate(idx_parts).astype(np.float64)
        vals = np.concatenate(val_parts, axis=0)
        order = np.argsort(idx, kind="stable")
        return Series(_norm(entity), timeline, idx[order], vals[order])

    def texts(self, entity: str = COMMANDS) -> list[str]:
        """Text logged on ``entity`` (TextLog or TextDocument), in row order."""
        comps = self._rows.get(_norm(entity), {})
        for comp in ("TextLog:text", "TextDocument:text"):
            if comp in comps:
                return [str(v[0]) if isinstance(v, list) else str(v)
                        for _, values in comps[comp] for v in values]  # fmt: skip
        raise KeyError(f"no text logged on {_norm(entity)!r}")


def _norm(entity: str) -> str:
    return "/" + entity.strip("/")


def _index_values(column: Any, type_str: str) -> NDArray[Any]:
    arr = column.to_numpy(zero_copy_only=False)
    if type_str.startswith("duration"):
        return np.asarray(arr.astype("timedelta64[ns]").astype(np.int64) / 1e9)
    if type_str.startswith("timestamp"):
        return np.asarray(arr.astype("datetime64[ns]").astype(np.int64) / 1e9)
    return np.asarray(arr, dtype=np.float64)


def read_rrd(paths: Iterable[str | Path], recording_id: str | None = None) -> RecordingData:
    """Load ``.rrd`` files that belong to one recording and return what was logged.

    Raises ``ValueError`` if the files hold more than one recording (and
    ``recording_id`` does not pick one) or none.
    """
    files = [Path(p) for p in paths]
    stores: dict[tuple[str, str], list[tuple[Path, Any]]] = defaultdict(list)
    readers = []
    for path in files:
        if not path.is_file():
            raise ValueError(f"{path}: no such file")
        with warnings.catch_warnings():  # the services' files have none: open_recording
            warnings.filterwarnings("ignore", message="RRD file has no footer")
            reader = RrdReader(path)
        readers.append(reader)
        for store in reader.recordings():
            stores[(store.application_id, store.recording_id)].append((path, (reader, store)))
    if recording_id is not None:
        stores = defaultdict(list, {k: v for k, v in stores.items() if k[1] == recording_id})
    if not stores:
        raise ValueError(f"no recording in {', '.join(map(str, files))}")
    if len(stores) > 1:
        ids = ", ".join(f"{a}/{r}" for a, r in sorted(stores))
        raise ValueError(f"the files hold {len(stores)} recordings ({ids}), expected one")
    (app_id, rec_id), entries = next(iter(stores.items()))
    data = RecordingData(app_id, rec_id, files)
    for _path, (reader, store) in entries:
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            index: dict[str, NDArray[Any]] = {}
            comps: list[tuple[str, Any]] = []
            for i, fld in enumerate(batch.schema):
                meta = {k.decode(): v.decode() for k, v in (fld.metadata or {}).items()}
                kind = meta.get("rerun:kind")
                if kind == "index":
                    index[fld.name] = _index_values(batch.column(i), str(fld.type))
                elif kind == "data":
                    comps.append((meta.get("rerun:component", fld.name), batch.column(i)))
            ent = data._rows.setdefault(chunk.entity_path, {})
            for name, column in comps:
                ent.setdefault(name, []).append((index, column.to_pylist()))
    return data


# ------------------------------------------------------------------ the robot's views


def robot_views() -> list[rrb.View]:
    """robot-sim's views (its entities: ``services/robot_sim/scene.py``): the arm in 3-D
    with the plate, the pen's ink trace (accumulated up to the time cursor), the tool path
    coloured by mode (the last 30 s) and the operator's force arrow; the mode; joint angles;
    pen and operator force. For :func:`default_blueprint` to add (e.g. as a tab)."""
    up_to_cursor = rrb.VisibleTimeRanges(
        timeline=TIME,
        start=rrb.TimeRangeBoundary.infinite(),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    trail = rrb.VisibleTimeRanges(
        timeline=TIME,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-30.0),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    return [
        rrb.Spatial3DView(
            origin="/robot3d",
            # not the pen's trace in 2-D (Fig. 6 shows it): a 3-D view cannot draw it
            contents=["+ /robot3d/**", "- /robot3d/pen_trace_2d/**"],
            name="robot 3-D (path: blue position, magenta impedance, green free-drive)",
            overrides={"/robot3d/pen_trace": up_to_cursor, "/robot3d/tool_path": trail},
            eye_controls=rrb.EyeControls3D(
                position=(1.25, -1.0, 0.8), look_target=(0.4, 0.0, 0.3), eye_up=(0, 0, 1)
            ),
        ),
        rrb.TextDocumentView(origin="/robot/mode_text", name="robot mode"),
        rrb.TimeSeriesView(origin="/robot/joints", name="joint angles (rad)"),
        rrb.TimeSeriesView(
            origin="/robot",
            contents=["/robot/pen_force", "/robot/operator_force"],
            name="pen force, operator force (N)",
        ),
        rrb.TimeSeriesView(
            origin="/robot/mode", name="mode (0 position, 1 impedance, 2 free-drive)"
        ),
    ]
