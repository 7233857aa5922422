"""The robot in 3-D on the Rerun recording: robot-sim's samples as a scene and plots.

What :class:`RobotLog` writes (entity paths; ``lap_common.bus.recording.robot_views``
shows them):

``robot3d``                      the scene root (z up, metres)
``robot3d/world/<geom>``         static geometry of the world: the floor (a plane is
                                 drawn as a thin box at most :data:`PLANE_HALF_M` wide),
                                 the base, the plate
``robot3d/<body>``               a moving body's pose (``Transform3D``: world frame) over
                                 ``time``, every :data:`POSE_EVERY` samples (25 Hz of sim
                                 time at the service's 50 Hz)
``robot3d/<body>/<geom>``        that body's geometry, static, in its frame: every geom of
                                 the MjModel welded to it (capsules, cylinders, boxes,
                                 spheres, ellipsoids, meshes, as the model defines them)
``robot3d/tool_path``            the tool's path: its end, the marker's tip, one strip per
                                 mode run coloured by mode (:data:`MODE_COLORS`), in pieces
                                 of :data:`PIECE_SAMPLES`; drawn :data:`PATH_LIFT_M` above the
                                 tip, over the ink (the TCP, the nominal tip the trajectories
                                 are written for, is pressed some mm into the plate: a path
                                 there is hidden under the plate; ``robot/ee`` has it)
``robot3d/pen_trace_2d``         the same, (x, y) only: the pen's trace in each Fig. 6
``robot3d/pen_trace``            where the pen drew: ink strips of the marker's tip while pen
                                 contact is on, in pieces
``robot3d/operator_force``       the hand's force on the TCP (an arrow ending there,
                                 :data:`FORCE_M_PER_N` m per N) while nonzero; cleared when
                                 it stops
``robot/ee/<axis>``              TCP position, m; ``robot/joints/a<i>`` joint angles, rad;
``robot/pen_force``              the pen's contact force, N; ``robot/operator_force`` the
                                 hand's force magnitude, N, and ``robot/mode`` the mode as a
                                 number (:data:`MODE_CODES`), both at the pose rate;
                                 ``robot/mode_text`` the mode as text, logged when it changes

The pieces of the two paths each carry the time of their last sample, so the viewer shows
the path growing as the ``time`` cursor plays when the view accumulates them (the
blueprint's visible time range). The geometry is read from the MjModel once; per pose
sample only the moving bodies' poses are stored: 8 poses of 7 floats. Each flush writes one
chunk per entity (its schema costs about 1 kB).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
import rerun as rr

from lap_common.bus import recording
from services.robot_sim.control import Mode
from services.robot_sim.sim import DRAWING_GAP_M, Simulator

ROOT = "robot3d"
#: A plane (infinite in MuJoCo when its size is 0) is drawn at most this wide each way, m:
#: a 4 m floor would make the viewer frame the floor, not the arm.
PLANE_HALF_M = 0.8
#: The operator's force arrow: metres per newton (20 N: 0.2 m), drawn ending at the TCP
#: (the hand pushes toward the tool; an arrow starting there would point into the arm or
#: the plate, hidden, for a push along the tool or down).
FORCE_M_PER_N = 0.01
FORCE_COLOR = (250, 210, 40)
FORCE_RADIUS_M = 0.003
#: A force below this is no force, N.
FORCE_MIN_N = 1e-6
#: The bodies' poses are stored every this many samples (2: 25 Hz at the service's 50 Hz).
POSE_EVERY = 2
#: The paths are logged in pieces of this many samples (0.2 s at 50 Hz).
PIECE_SAMPLES = 10
MODE_CODES = {Mode.POSITION: 0.0, Mode.IMPEDANCE: 1.0, Mode.FREEDRIVE: 2.0}
#: position blue, impedance magenta, free-drive green (the links are orange)
MODE_COLORS = {
    Mode.POSITION: (60, 120, 235),
    Mode.IMPEDANCE: (225, 40, 160),
    Mode.FREEDRIVE: (40, 190, 90),
}
MODE_LABELS = {Mode.POSITION: "position", Mode.IMPEDANCE: "impedance", Mode.FREEDRIVE: "free-drive"}
INK_COLOR = (20, 20, 30)
#: The ink in the 2-D view (Fig. 6), where it sits under the learned shapes: light grey.
INK_2D_COLOR = (210, 210, 210)
PATH_RADIUS_M = 0.002
PATH_LIFT_M = 0.001
INK_RADIUS_M = 0.0015


def _xyzw(wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo's (w, x, y, z) quaternions (..., 4) as Rerun's (x, y, z, w)."""
    return np.asarray(wxyz)[..., [1, 2, 3, 0]]


def _name(model: mujoco.MjModel, obj: mujoco.mjtObj, i: int, prefix: str) -> str:
    return mujoco.mj_id2name(model, obj, i) or f"{prefix}{i}"


@dataclass(frozen=True)
class Geom:
    """One geom in the frame of the body it is welded to."""

    name: str
    body: int  # the weld root: 0 for the world
    kind: int  # mjtGeom
    size: np.ndarray  # MuJoCo's geom_size
    pos: np.ndarray  # (3,) in the body's frame
    quat: np.ndarray  # (4,) x y z w, in the body's frame
    rgba: np.ndarray  # (4,) 0..1
    mesh: int  # geom_dataid (meshes), -1 otherwise


def model_geoms(model: mujoco.MjModel) -> list[Geom]:
    """Every geom of ``model`` in the frame of its weld root (the body it moves with).

    Poses come from the model's reference configuration (``qpos0``): geoms welded
    together keep their relative pose in every configuration.
    """
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    geoms = []
    inv, rel = np.zeros(4), np.zeros(4)
    for g in range(model.ngeom):
        body = int(model.body_weldid[model.geom_bodyid[g]])
        R_b = data.xmat[body].reshape(3, 3)
        pos = R_b.T @ (data.geom_xpos[g] - data.xpos[body])
        q_g = np.zeros(4)
        mujoco.mju_mat2Quat(q_g, data.geom_xmat[g])
        mujoco.mju_negQuat(inv, data.xquat[body])
        mujoco.mju_mulQuat(rel, inv, q_g)
        geoms.append(
            Geom(
                name=_name(model, mujoco.mjtObj.mjOBJ_GEOM, g, "geom"),
                body=body,
                kind=int(model.geom_type[g]),
                size=model.geom_size[g].copy(),
                pos=pos,
                quat=_xyzw(rel),
                rgba=model.geom_rgba[g].copy(),
                mesh=int(model.geom_dataid[g]),
            )
        )
    return geoms


def _rotate(quat_xyzw: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, v, quat_xyzw[[3, 0, 1, 2]])
    return out


def geom_archetype(model: mujoco.MjModel, g: Geom) -> rr.AsComponents | None:
    """The Rerun primitive drawing ``g`` in its body's frame (None: a kind not drawn)."""
    color = [np.round(g.rgba * 255).astype(np.uint8)]
    solid = rr.components.FillMode.Solid
    t = mujoco.mjtGeom
    if g.kind == t.mjGEOM_CAPSULE:
        half = float(g.size[1])
        return rr.Capsules3D(
            lengths=[2 * half],
            radii=[float(g.size[0])],
            translations=[g.pos - _rotate(g.quat, np.array([0.0, 0.0, half]))],
            quaternions=[g.quat],
            colors=color,
            fill_mode=solid,
        )
    if g.kind == t.mjGEOM_CYLINDER:
        return rr.Cylinders3D(
            lengths=[2 * float(g.size[1])],
            radii=[float(g.size[0])],
            centers=[g.pos],
            quaternions=[g.quat],
            colors=color,
            fill_mode=solid,
        )
    if g.kind in (t.mjGEOM_BOX, t.mjGEOM_PLANE):
        box = g.size.copy()
        if g.kind == t.mjGEOM_PLANE:
            box = np.array(
                [min(h, PLANE_HALF_M) if h > 0 else PLANE_HALF_M for h in g.size[:2]] + [0.0005]
            )
        return rr.Boxes3D(
            half_sizes=[box], centers=[g.pos], quaternions=[g.quat], colors=color, fill_mode=solid
        )
    if g.kind in (t.mjGEOM_SPHERE, t.mjGEOM_ELLIPSOID):
        axes = np.full(3, g.size[0]) if g.kind == t.mjGEOM_SPHERE else g.size
        return rr.Ellipsoids3D(
            half_sizes=[axes], centers=[g.pos], quaternions=[g.quat], colors=color, fill_mode=solid
        )
    if g.kind == t.mjGEOM_MESH and g.mesh >= 0:
        v0, nv = model.mesh_vertadr[g.mesh], model.mesh_vertnum[g.mesh]
        f0, nf = model.mesh_faceadr[g.mesh], model.mesh_facenum[g.mesh]
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, g.quat[[3, 0, 1, 2]])
        verts = model.mesh_vert[v0 : v0 + nv] @ R.reshape(3, 3).T + g.pos
        return rr.Mesh3D(
            vertex_positions=verts,
            triangle_indices=model.mesh_face[f0 : f0 + nf],
            albedo_factor=color[0],
        )
    return None


def _strips(
    points: np.ndarray, keys: Sequence[object], keep: Sequence[bool] | None = None
) -> list[tuple[object, np.ndarray]]:
    """Runs of ``points`` (n, 3) with the same key (and ``keep`` true), each joined to
    the next run's first point (no gaps where the key changes); single points dropped."""
    out: list[tuple[object, np.ndarray]] = []
    n = len(points)
    i = 0
    while i < n:
        if keep is not None and not keep[i]:
            i += 1
            continue
        j = i + 1
        while j < n and keys[j] == keys[i] and (keep is None or keep[j]):
            j += 1
        end = j + 1 if (j < n and (keep is None or keep[j])) else j  # joined to the next run
        if end - i >= 2:
            out.append((keys[i], points[i:end]))
        i = j
    return out


class RobotLog:
    """Samples of the simulator for Rerun: :meth:`sample` at the Rerun rate, :meth:`flush`
    to send them (after :meth:`log_static` once)."""

    def __init__(self, sim: Simulator) -> None:
        self.sim = sim
        model = sim.model
        self.geoms = model_geoms(model)
        welded = {int(b) for b in model.body_weldid}
        #: the bodies that move: weld roots other than the world (and those welded to it)
        self.bodies = [b for b in sorted(welded) if b != 0 and model.body_weldid[b] == b]
        self.body_names = {
            b: _name(model, mujoco.mjtObj.mjOBJ_BODY, b, "body") for b in self.bodies
        }
        self._buf: list[tuple[float, np.ndarray, np.ndarray,
                              tuple[np.ndarray, np.ndarray] | None, float, bool, Mode,
                              np.ndarray, np.ndarray]] = []  # fmt: skip
        self._n = 0  # samples taken
        d = sim.data
        self._xpos, self._xquat, self._qpos = d.xpos, d.xquat, d.qpos[:7]  # live views
        self._pen_tip = d.site_xpos[sim.pen_site]
        #: the last sample sent: the next pieces start there
        self._last: tuple[np.ndarray, Mode, bool] | None = None
        self._force_on = False
        #: the mode at the last sample sent (None: nothing sent yet)
        self._mode: Mode | None = None

    def __len__(self) -> int:
        return len(self._buf)

    def entity_of(self, g: Geom) -> str:
        body = "world" if g.body == 0 else self.body_names[g.body]
        return recording.entity(ROOT, body, g.name)

    def pending_tcp(self) -> list[tuple[float, np.ndarray, bool]]:
        """The samples not flushed yet: (t s, TCP position m, pen drawing)."""
        return [(b[0], b[1], b[5]) for b in self._buf]

    def log_static(self, rec: rr.RecordingStream) -> None:
        """The scene's frame and every geom, in its body's frame (once per recording)."""
        rec.log(f"/{ROOT}", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for g in self.geoms:
            arch = geom_archetype(self.sim.model, g)
            if arch is not None:
                rec.log(self.entity_of(g), arch, static=True)
        rec.log("/robot/mode", rr.SeriesLines(names="mode (0 position, 1 impedance, 2 free-drive)"),
                static=True)  # fmt: skip

    def sample(self) -> int:
        """Store the state now; returns how many samples wait for :meth:`flush`."""
        sim = self.sim
        force = sim.pen_force()
        self._n += 1
        poses = None
        if self._n % POSE_EVERY == 1 or POSE_EVERY == 1:
            poses = (self._xpos.copy(), self._xquat.copy())
        self._buf.append(
            (
                sim.time,
                sim.tcp_position(),
                self._qpos.copy(),
                poses,
                force,
                force > 0.0 or sim.pen_gap() <= DRAWING_GAP_M,  # sim.pen_drawing()
                sim.mode,
                np.array(sim.last_wrench[0], dtype=float),
                self._pen_tip.copy(),
            )
        )
        return len(self._buf)

    def flush(self, rec: rr.RecordingStream) -> None:
        """Send what :meth:`sample` stored."""
        buf, self._buf = self._buf, []
        if not buf:
            return
        t = np.array([b[0] for b in buf])
        ee = np.array([b[1] for b in buf])
        q = np.array([b[2] for b in buf])
        pen_force = np.array([b[4] for b in buf])
        drawing = [b[5] for b in buf]
        modes = [b[6] for b in buf]
        force = np.array([b[7] for b in buf])
        tip = np.array([b[8] for b in buf])
        times = [rr.TimeColumn(recording.TIME, duration=t)]
        ent = recording.entity

        def scalars(path: str, values: np.ndarray, at: list[rr.TimeColumn] = times) -> None:
            rec.send_columns(path, indexes=at, columns=rr.Scalars.columns(scalars=values))

        for j, axis in enumerate("xyz"):
            scalars(ent("robot", "ee", axis), ee[:, j])
        for j in range(q.shape[1]):
            scalars(ent("robot", "joints", f"a{j + 1}"), q[:, j])
        scalars(ent("robot", "pen_force"), pen_force)
        with_pose = [i for i, b in enumerate(buf) if b[3] is not None]
        if with_pose:
            xpos = np.array([buf[i][3][0][self.bodies] for i in with_pose])  # type: ignore[index]
            xquat = np.array([buf[i][3][1][self.bodies] for i in with_pose])  # type: ignore[index]
            pose_times = [rr.TimeColumn(recording.TIME, duration=t[with_pose])]
            for k, b in enumerate(self.bodies):
                rec.send_columns(
                    ent(ROOT, self.body_names[b]),
                    indexes=pose_times,
                    columns=rr.Transform3D.columns(
                        translation=xpos[:, k], quaternion=_xyzw(xquat[:, k])
                    ),
                )
        magnitude = np.linalg.norm(force, axis=1)
        if with_pose:
            # at the pose rate: every row costs some 36 bytes (row id, time, value), and
            # regular rows (the viewer drew rows logged only at changes wrongly)
            scalars(ent("robot", "operator_force"), magnitude[with_pose], pose_times)
            mode_codes = np.array([MODE_CODES[modes[i]] for i in with_pose])
            scalars(ent("robot", "mode"), mode_codes, pose_times)
        self._log_mode_text(rec, t, modes)
        self._log_force(rec, t, ee, force, magnitude)
        self._log_paths(rec, t, tip, modes, drawing)

    def _log_mode_text(self, rec: rr.RecordingStream, t: np.ndarray, modes: list[Mode]) -> None:
        """The mode as text, where it changes."""
        for i, mode in enumerate(modes):
            if mode != self._mode:
                self._mode = mode
                rec.set_time(recording.TIME, duration=float(t[i]))
                rec.log("/robot/mode_text", rr.TextDocument(f"mode: {MODE_LABELS[mode]}"))

    def _log_force(
        self,
        rec: rr.RecordingStream,
        t: np.ndarray,
        ee: np.ndarray,
        force: np.ndarray,
        magnitude: np.ndarray,
    ) -> None:
        """An arrow at every sample with a force, an empty row where it stops."""
        on = magnitude > FORCE_MIN_N
        was = np.concatenate([[self._force_on], on[:-1]])
        rows = on | was  # a force, or the first sample without one
        self._force_on = bool(on[-1])
        if not rows.any():
            return
        lengths = on[rows].astype(int)
        vectors = force[on] * FORCE_M_PER_N
        n = len(vectors)
        rec.send_columns(
            recording.entity(ROOT, "operator_force"),
            indexes=[rr.TimeColumn(recording.TIME, duration=t[rows])],
            columns=rr.Arrows3D.columns(
                origins=ee[on] - vectors,
                vectors=vectors,
                colors=[FORCE_COLOR] * n,
                radii=[FORCE_RADIUS_M] * n,
            ).partition(lengths),
        )

    def _log_paths(
        self,
        rec: rr.RecordingStream,
        t: np.ndarray,
        tip: np.ndarray,
        modes: list[Mode],
        drawing: list[bool],
    ) -> None:
        """Tool path by mode and ink (both the marker's tip), in pieces of
        :data:`PIECE_SAMPLES` samples, each starting at the previous piece's last sample."""
        if self._last is not None:
            tip0, m0, d0 = self._last
            tip = np.vstack([tip0, tip])
            modes = [m0, *modes]
            drawing = [d0, *drawing]
            t = np.concatenate([[t[0]], t])
            first = 1
        else:
            first = 0
        self._last = (tip[-1].copy(), modes[-1], drawing[-1])
        lifted = tip + np.array([0.0, 0.0, PATH_LIFT_M])
        path_rows: list[tuple[float, list[np.ndarray], list[tuple[int, int, int]]]] = []
        ink_rows: list[tuple[float, list[np.ndarray]]] = []
        for start in range(first, len(t), PIECE_SAMPLES):
            lo = max(start - 1, 0)  # from the previous piece's last sample
            hi = min(start + PIECE_SAMPLES, len(t))
            stamp = float(t[hi - 1])
            pieces = _strips(lifted[lo:hi], modes[lo:hi])
            if pieces:
                colors = [MODE_COLORS[Mode(str(m))] for m, _ in pieces]
                path_rows.append((stamp, [p for _, p in pieces], colors))
            ink = _strips(tip[lo:hi], [0] * (hi - lo), drawing[lo:hi])
            if ink:
                ink_rows.append((stamp, [p for _, p in ink]))
        if path_rows:
            colors = [c for r in path_rows for c in r[2]]
            _send_strips(rec, "tool_path", rr.LineStrips3D,
                         [(st, strips) for st, strips, _ in path_rows], colors=colors,
                         radius=PATH_RADIUS_M)  # fmt: skip
        if ink_rows:
            _send_strips(rec, "pen_trace", rr.LineStrips3D, ink_rows, colors=INK_COLOR,
                         radius=INK_RADIUS_M)  # fmt: skip
            # the same ink seen from above (x, y): the pen's actual trace in Fig. 6
            _send_strips(rec, "pen_trace_2d", rr.LineStrips2D,
                         [(st, [p[:, :2] for p in strips]) for st, strips in ink_rows],
                         colors=INK_2D_COLOR)  # fmt: skip


def _send_strips(
    rec: rr.RecordingStream,
    name: str,
    archetype: Any,
    rows: list[tuple[float, list[np.ndarray]]],
    *,
    colors: Any,
    radius: float | None = None,
) -> None:
    """Line strips on ``ROOT/name`` as columns: one row per (time s, strips); ``colors``
    one per strip, or one for all; ``radius`` (m) for every strip (3-D)."""
    n = sum(len(strips) for _, strips in rows)
    fields: dict[str, Any] = {
        "strips": [p for _, strips in rows for p in strips],
        "colors": colors if isinstance(colors, list) else [colors] * n,
    }
    if radius is not None:
        fields["radii"] = [radius] * n
    rec.send_columns(
        recording.entity(ROOT, name),
        indexes=[rr.TimeColumn(recording.TIME, duration=[t for t, _ in rows])],
        columns=archetype.columns(**fields).partition([len(strips) for _, strips in rows]),
    )
