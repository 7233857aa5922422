"""The robot in 3-D on robot-sim's Rerun recording: geometry, poses, paths, force, mode."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from lap_common.bus.recording import RecordingData, read_rrd, robot_views
from services.robot_sim.scene import MODE_COLORS, ROOT, RobotLog
from services.robot_sim.sim import Mode, Simulator

RATE_HZ = 50.0
PUSH_N = np.array([0.0, 12.0, 0.0])


def _values(data: RecordingData, entity: str, component: str) -> tuple[np.ndarray, list[Any]]:
    """(time index s, rows) of ``component`` on ``entity``, in time order."""
    chunks = data._chunks(entity, component)
    t = np.concatenate([idx["time"] for idx, _ in chunks]) if chunks[0][0] else np.zeros(0)
    rows = [r for _, values in chunks for r in values]
    if t.size:
        order = np.argsort(t, kind="stable")
        return t[order], [rows[i] for i in order]
    return t, rows


def _run(tmp_path: Path) -> tuple[RecordingData, RobotLog]:
    """A second of motion: position mode with the pen on the plate, then impedance with a
    push, then free-drive with the push, then the push lets go."""
    plate = Simulator().spec.plate
    sim = Simulator(start_tcp=np.array([*plate.centre_m, plate.surface_m - 0.003]))
    robot = RobotLog(sim)
    push = {"on": False}

    def hand(t: float, x: Any, v: Any, z: Any, w: Any) -> tuple[np.ndarray, np.ndarray]:
        return (PUSH_N if push["on"] else np.zeros(3)), np.zeros(3)

    sim.wrench_sources.append(hand)
    path = tmp_path / "robot-sim.rrd"
    rec = rr.RecordingStream("lap", recording_id="scene-test", send_properties=False)
    rec.set_sinks(rr.FileSink(str(path)))
    robot.log_static(rec)
    every = round(1.0 / (RATE_HZ * sim.dt))
    for k in range(round(1.0 / sim.dt)):
        if k == 300:
            sim.set_mode(Mode.IMPEDANCE)
            push["on"] = True
        if k == 600:
            sim.set_mode(Mode.FREEDRIVE)
        if k == 800:
            push["on"] = False
        sim.step()
        if (k + 1) % every == 0:
            robot.sample()
            if len(robot) >= 13:  # several flushes, odd sizes: pieces join across them
                robot.flush(rec)
    robot.flush(rec)
    rec.flush(timeout_sec=5.0)
    rec.disconnect()
    return read_rrd([path]), robot


def test_the_recording_holds_the_robot_in_3d(tmp_path: Path) -> None:
    data, robot = _run(tmp_path)
    ents = set(data.entities)
    # the link geometry: one static primitive per geom, under its moving body
    for i in range(1, 8):
        assert any(e.startswith(f"/{ROOT}/link{i}/") for e in ents), f"link{i} geometry"
        lengths = data._chunks(f"/{ROOT}/link{i}/geom{i + 2}", "Capsules3D:lengths")
        assert not lengths[0][0]  # static: no timeline
        assert 0.03 < float(np.ravel(lengths[0][1][0])[0]) < 0.45
    for world in ("floor", "base", "plate"):
        assert f"/{ROOT}/world/{world}" in ents
    assert f"/{ROOT}/pen/pen_tip" in ents and f"/{ROOT}/pen/pen_body" in ents
    # the plate where the model puts it, the pen's sphere
    plate = data._chunks(f"/{ROOT}/world/plate", "Boxes3D:centers")[0][1][0]
    np.testing.assert_allclose(np.ravel(plate), [0.55, 0.0, 0.098], atol=1e-9)

    # body transforms over time at the Rerun rate, and the arm's shape: the base is fixed,
    # the flange end (link7) ends above the plate near the TCP
    t, trans = _values(data, f"/{ROOT}/link7", "Transform3D:translation")
    assert 24 <= t.size <= 26 and np.all(np.diff(t) > 0)  # 25 Hz
    assert abs(np.median(np.diff(t)) - 0.04) < 1e-9
    _, quats = _values(data, f"/{ROOT}/link7", "Transform3D:quaternion")
    q = np.array([np.ravel(r) for r in quats])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    p7 = np.array([np.ravel(r) for r in trans])
    assert np.all((p7[:, 2] > 0.2) & (p7[:, 2] < 0.5))
    _, pen = _values(data, f"/{ROOT}/pen", "Transform3D:translation")
    assert abs(float(np.ravel(pen[0])[2]) - 0.102) < 0.01  # the pen at the plate surface
    assert len(robot.bodies) == 8  # link1..7 and the sprung pen

    # the tool path coloured by mode: all three colours, every strip ≥ 2 points
    _, rows = _values(data, f"/{ROOT}/tool_path", "LineStrips3D:colors")
    colors = {int(c) for row in rows for c in row}

    def packed(rgb: tuple[int, int, int]) -> int:
        return (rgb[0] << 24) | (rgb[1] << 16) | (rgb[2] << 8) | 255

    assert colors == {packed(MODE_COLORS[m]) for m in Mode}
    _, strips = _values(data, f"/{ROOT}/tool_path", "LineStrips3D:strips")
    assert all(len(s) >= 2 for row in strips for s in row)
    # the ink: the pen pressed on the plate, near its surface
    _, ink = _values(data, f"/{ROOT}/pen_trace", "LineStrips3D:strips")
    pts = np.array([p for row in ink for s in row for p in s])
    assert pts.shape[0] > 20 and np.all(np.abs(pts[:, 2] - 0.102) < 0.002)  # on the plate
    _, ink2 = _values(data, f"/{ROOT}/pen_trace_2d", "LineStrips2D:strips")
    pts2 = np.array([p for row in ink2 for s in row for p in s])
    np.testing.assert_allclose(pts2, pts[:, :2])  # the same trace seen from above (Fig. 6)

    # the operator's force: an arrow at the TCP while the hand pushes, then cleared
    t_f, vec = _values(data, f"/{ROOT}/operator_force", "Arrows3D:vectors")
    on = [np.asarray(r).reshape(-1, 3) for r in vec]
    assert 0.28 < t_f[0] < 0.34 and 0.78 < t_f[-1] < 0.84
    np.testing.assert_allclose(on[0][0], PUSH_N * 0.01, atol=1e-9)
    _, origins = _values(data, f"/{ROOT}/operator_force", "Arrows3D:origins")
    end = np.asarray(origins[0]).reshape(-1, 3)[0] + on[0][0]  # the arrow ends at the TCP
    for j, axis in enumerate("xyz"):
        tcp = data.scalars(f"/robot/ee/{axis}")
        assert abs(end[j] - np.interp(t_f[0], tcp.index, tcp.values.ravel())) < 1e-9
    assert on[-1].size == 0  # the row where the push stopped: no arrow
    force = data.scalars("/robot/operator_force")
    assert abs(force.values.max() - 12.0) < 1e-9 and force.values[-1] == 0.0

    # the mode as a number and as text, joint angles and pen force as time series
    mode = data.scalars("/robot/mode").values.ravel()
    assert set(mode.tolist()) == {0.0, 1.0, 2.0} and mode[0] == 0.0 and mode[-1] == 2.0
    assert data.texts("/robot/mode_text") == ["mode: position", "mode: impedance",
                                              "mode: free-drive"]  # fmt: skip
    assert data.scalars("/robot/joints/a4").values.size == 2 * t.size  # 50 Hz
    assert data.scalars("/robot/pen_force").values.max() > 0.5


def test_robot_views_show_the_logged_entities() -> None:
    views = robot_views()
    assert isinstance(views[0], rrb.Spatial3DView) and views[0].origin == f"/{ROOT}"
    origins = {str(v.origin) for v in views}
    assert {"/robot/joints", "/robot/mode_text", "/robot/mode"} <= origins
    rrb.Blueprint(rrb.Vertical(*views))  # builds
