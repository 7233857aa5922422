"""Pure logic of the learning service: learn L1, adapt L(n) → L(n+1), assemble D2.

No Zenoh here: functions over numpy arrays and the core, tested on their own.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lap_common.bus.messages import RobotState, Splice, VersionInfo, VersionMetrics
from lap_common.core import adaptation
from lap_common.core.approximators import BSplineLS
from lap_common.core.dmp import DMP, Rollout, learn
from lap_common.core.rotation import geodesic_deg
from lap_common.core.trajectory import Trajectory, resample_uniform
from lap_common.robot import checks as robot_checks
from lap_common.robot.iiwa14 import ENVELOPE_M, HOME_POSTURE
from lap_common.robot.iiwa14 import implausible_state as _implausible

FloatArray = NDArray[np.float64]


class LearningError(ValueError):
    """The data cannot be learned from (too short, NaN, no correction found, ...)."""


#: The shortest demonstration or correction, s.
MIN_DURATION_S = 0.1


def check_path(traj: Trajectory, what: str) -> None:
    """A demonstration or correction the robot could have made: 3-D tool positions (x, y,
    z, m) within :data:`ENVELOPE_M` of the robot's base. Raises :class:`LearningError`."""
    if traj.dims != 3:
        raise LearningError(
            f"{what}: {traj.dims} position columns; a skill is a 3-D tool path (x, y, z)"
        )
    if traj.duration_s < MIN_DURATION_S:
        raise LearningError(
            f"{what}: lasts {traj.duration_s:.3g} s, too short (at least {MIN_DURATION_S:g} s)"
        )
    dist = np.linalg.norm(traj.y, axis=1)
    far = np.flatnonzero(dist > ENVELOPE_M)
    if far.size:
        i = int(far[0])
        raise LearningError(
            f"{what}: point {i} ({', '.join(f'{v:.3f}' for v in traj.y[i])}) m is "
            f"{dist[i]:.2f} m from the robot's base, outside its workspace (it reaches about "
            f"{ENVELOPE_M:g} m): not metres?"
        )


def check_producible(what: str, traj: Trajectory) -> None:
    """A version brought in from elsewhere (an import, a library release) is a path this
    robot can run: :func:`check_path` (3-D, long enough, inside the workspace envelope),
    then the robot's own check of the whole path (every sample reachable by the IK, in
    position and orientation, the joint path inside the joint ranges;
    :func:`lap_common.robot.checks.check_path` from the home posture, without the approach,
    which depends on where the arm is when it runs). Not the joint speeds: production
    scales the timing to the limits (the executor), and a run at the taught timing is
    checked by the robot when it is asked for. Raises :class:`LearningError` naming the
    version and the problem."""
    check_path(traj, what)
    try:
        robot_checks.check_path(traj.t, traj.y, 1.0, HOME_POSTURE, approach=False,
                                velocity_margin=math.inf,
                                orientation=traj.orientation)  # fmt: skip
    except robot_checks.TrajectoryRejected as exc:
        raise LearningError(f"{what}: the robot could not run it: {exc}") from None


def implausible_state(st: RobotState) -> str | None:
    """Why a robot state cannot be the robot's (joints beyond their ranges, the tool
    outside the workspace), or None."""
    return _implausible(np.asarray(st.q, dtype=float), np.asarray(st.ee_position, dtype=float))


@dataclass(frozen=True)
class Learned:
    dmp: DMP
    trajectory: Trajectory
    info: VersionInfo


@dataclass(frozen=True)
class Adapted:
    dmp: DMP
    trajectory: Trajectory
    info: VersionInfo
    result: adaptation.AdaptResult


def rollout_trajectory(dmp: DMP) -> Trajectory:
    return dmp.rollout().as_trajectory()


def learn_version(demo: Trajectory, demo_id: str, n_kernels: int | None = None) -> Learned:
    """Phase 1: D1 → L1 (version number filled in by the store)."""
    t0 = time.perf_counter()
    if demo.duration_s < MIN_DURATION_S:
        raise LearningError(
            f"the demonstration lasts {demo.duration_s:.3f} s; at least {MIN_DURATION_S:g} s"
        )
    demo = demo.replace(t=demo.t - demo.t[0])
    n_basis = n_kernels or 100
    n_basis = max(10, min(n_basis, demo.n // 2))
    try:
        dmp = learn(demo, BSplineLS(n_basis=n_basis))
    except ValueError as exc:
        raise LearningError(f"cannot learn from the demonstration: {exc}") from None
    traj = rollout_trajectory(dmp)
    ref = resample_uniform(demo, traj.n)
    rmse = float(np.sqrt(np.mean(np.sum((traj.y - ref.y) ** 2, axis=1)))) * 1000.0
    rmse_deg = None
    if traj.orientation is not None and ref.orientation is not None:
        rmse_deg = float(np.sqrt(np.mean(geodesic_deg(traj.orientation, ref.orientation) ** 2)))
    ms = (time.perf_counter() - t0) * 1000.0
    info = VersionInfo(
        version=1,
        created_s=time.time(),
        demonstration=demo_id,
        duration_s=dmp.duration_s,
        metrics=VersionMetrics(
            fit_rmse_mm=rmse,
            compute_ms=ms,
            orientation=dmp.is_pose,
            fit_rmse_deg=rmse_deg,
        ),
    )
    return Learned(dmp, traj, info)


def adapt_version(
    ln: DMP,
    ln_version: int,
    d2: Trajectory,
    d2_id: str,
    splice: Splice,
    region: tuple[float, float] | None = None,
    before: Rollout | None = None,
) -> Adapted:
    """Phase 2: L(n) and the correction run D2 → L(n+1) with the paper's metrics."""
    t0 = time.perf_counter()
    try:
        res = adaptation.adapt(ln, d2, splice=splice.value, region=region, before_rollout=before)
    except ValueError as exc:  # AdaptationError, TrajectoryError
        raise LearningError(f"cannot adapt: {exc}") from None
    traj = res.after_rollout.as_trajectory()
    ms = (time.perf_counter() - t0) * 1000.0
    seg = res.segment
    roll_t = res.before_rollout.t
    w0 = float(roll_t[max(0, seg.i0 - res.window)])
    w1 = float(roll_t[min(roll_t.size - 1, seg.i1 + res.window)])
    mt = res.metrics

    def tup(a: FloatArray) -> tuple[float, ...]:
        return tuple(float(v) for v in a)

    info = VersionInfo(
        version=ln_version + 1,
        created_s=time.time(),
        parent=ln_version,
        demonstration=d2_id,
        splice=splice,
        segment=(float(seg.t_start), float(seg.t_end)),
        window=(w0, w1),
        duration_s=res.after.duration_s,
        metrics=VersionMetrics(
            mse_before_full_mm2=tup(mt.mse_before_full),
            mse_before_segment_mm2=tup(mt.mse_before_segment),
            mse_after_full_mm2=tup(mt.mse_after_full),
            mse_after_segment_mm2=tup(mt.mse_after_segment),
            outside_rms_mm=float(mt.outside_rms_mm),
            outside_max_mm=float(mt.outside_max_mm),
            compute_ms=ms,
            orientation=res.after.is_pose,
            orientation_deg=None if mt.orientation is None else mt.orientation.as_dict(),
        ),
    )
    return Adapted(res.after, traj, info, res)


@dataclass
class RunSamples:
    """The robot-state samples of one adaptation run: sim time, TCP position, impedance,
    progress, and the TCP orientation (x, y, z, w: scalar last, as trajectories hold it)."""

    t: list[float]
    y: list[tuple[float, float, float]]
    impedance: list[bool]
    progress: list[float]
    orientation: list[tuple[float, float, float, float]] = field(default_factory=list)

    @classmethod
    def empty(cls) -> RunSamples:
        return cls([], [], [], [], [])

    def copy(self) -> RunSamples:
        return RunSamples(
            list(self.t),
            list(self.y),
            list(self.impedance),
            list(self.progress),
            list(self.orientation),
        )

    def append(
        self,
        t: float,
        y: tuple[float, float, float],
        impedance: bool,
        progress: float,
        orientation_wxyz: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 0.0),
    ) -> None:
        """One state; its orientation as the robot state gives it, scalar first."""
        if self.t and t <= self.t[-1]:
            return  # a duplicate or out-of-order sample
        self.t.append(t)
        self.y.append(y)
        self.impedance.append(impedance)
        self.progress.append(progress)
        w, x, y_, z = orientation_wxyz
        self.orientation.append((x, y_, z, w))


def assemble_d2(samples: RunSamples, reference: Trajectory, complete: bool = False) -> Trajectory:
    """D2 of a run from its state samples; ``reference`` is the executed L(n).

    The approach to the first point (progress 0) is cut except its last sample. When
    the run is not complete (the operator has just said ``position``; the robot goes on
    following ``reference`` in position mode), the rest of ``reference`` from the last
    sample's progress on is appended, so that D2 covers the whole of L(n).

    D2 carries ``ref_t``, the time of ``reference`` the robot tracked (its progress
    × the duration: robot-sim's progress is path time), so that the adaptation aligns
    it exactly; and the orientation when ``reference`` has one (a full-pose skill).
    """
    t = np.asarray(samples.t, dtype=np.float64)
    if t.size < 2:
        raise LearningError("the run recorded fewer than 2 robot states")
    y = np.asarray(samples.y, dtype=np.float64)
    imp = np.asarray(samples.impedance, dtype=bool)
    prog = np.asarray(samples.progress, dtype=np.float64)
    quat = np.asarray(samples.orientation, dtype=np.float64).reshape(-1, 4)
    moving = np.flatnonzero(prog > 0.0)
    if moving.size == 0:
        raise LearningError("the robot has not started along the trajectory yet")
    start = max(0, int(moving[0]) - 1)
    t, y, imp, prog = t[start:] - t[start], y[start:], imp[start:], prog[start:]
    quat = quat[start:]
    ref_t = np.maximum.accumulate(prog * reference.duration_s)
    if not complete:
        s_now = float(prog[-1]) * reference.duration_s
        rest = reference.t > s_now + 1e-9
        if rest.any():
            t_rest = t[-1] + (reference.t[rest] - s_now)
            t = np.concatenate([t, t_rest])
            y = np.vstack([y, reference.y[rest]])
            imp = np.concatenate([imp, np.zeros(int(rest.sum()), dtype=bool)])
            ref_t = np.concatenate([ref_t, reference.t[rest]])
            if reference.orientation is not None:
                quat = np.vstack([quat, reference.orientation[rest]])
    orientation = quat if reference.orientation is not None else None
    return Trajectory.from_arrays(t, y, imp, orientation=orientation, ref_t=ref_t)
