"""``lap bench core``: LAP's numerical core against its open peers, side by side, one run.

Every case runs on the same generated trajectories in this process, after one
untimed warm-up call per library (the pose peer's 60 s case relies on its
10 s case's: one call takes tens of seconds); the figure is the median of
several repetitions. Peers are called the way their documentation recommends, with
the same number of kernels. Peak memory of the 60 s case is measured in a
fresh child process (its ``ru_maxrss``), so no other case inflates it.
"""

from __future__ import annotations

import functools
import multiprocessing
import platform
import resource
import statistics
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lap_common.core import dmp
from lap_common.core.adaptation import adapt
from lap_common.core.alignment import align, resample_at
from lap_common.core.approximators import LWR
from lap_common.core.examples import (
    CorrectionSpec,
    EightSpec,
    TiltSpec,
    eight_correction,
    eight_demo,
)
from lap_common.core.rotation import geodesic_deg
from lap_common.core.trajectory import Trajectory

FloatArray = NDArray[np.float64]
KERNELS = 100


def _median_ms(fn: Callable[[], object], repeat: int) -> float:
    fn()  # warm-up: imports, caches, compiled extensions
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1000.0


def _rmse_mm(a: FloatArray, b: FloatArray) -> float:
    n = min(a.shape[0], b.shape[0])
    return float(np.sqrt(np.mean(np.sum((a[:n] - b[:n]) ** 2, axis=1))) * 1000.0)


# ------------------------------------------------------------------ DMP


def _lap(demo: Trajectory) -> FloatArray:
    return dmp.learn(demo).rollout().y


def _lap_lwr(demo: Trajectory) -> FloatArray:
    return dmp.learn(demo, LWR(n_basis=KERNELS)).rollout().y


def _movement_primitives(demo: Trajectory) -> FloatArray:
    from movement_primitives.dmp import DMP

    mp = DMP(
        n_dims=demo.dims,
        execution_time=demo.duration_s,
        dt=float(demo.t[1] - demo.t[0]),
        n_weights_per_dim=KERNELS,
    )
    mp.imitate(demo.t, demo.y)
    mp.configure(start_y=demo.y[0], goal_y=demo.y[-1])
    _, y = mp.open_loop()
    return np.asarray(y)


def _pydmps(demo: Trajectory) -> FloatArray:
    from pydmps.dmp_discrete import DMPs_discrete

    pd = DMPs_discrete(n_dmps=demo.dims, n_bfs=KERNELS, dt=1.0 / demo.n)
    pd.imitate_path(y_des=demo.y.T)
    y, _, _ = pd.rollout(timesteps=demo.n)
    return np.asarray(y)


DMP_LIBS: dict[str, Callable[[Trajectory], FloatArray]] = {
    "lap": _lap,
    "lap_lwr": _lap_lwr,
    "movement_primitives": _movement_primitives,
    "pydmps": _pydmps,
}


def bench_dmp(duration_s: float, repeat: int) -> dict[str, float]:
    demo = eight_demo(EightSpec(duration_s=duration_s, rate_hz=1000.0))
    out: dict[str, float] = {"samples": demo.n}
    for name, fn in DMP_LIBS.items():
        reps = repeat if name.startswith("lap") else max(1, repeat // 3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out[f"{name}_ms"] = _median_ms(functools.partial(fn, demo), reps)
            out[f"{name}_rmse_mm"] = _rmse_mm(fn(demo), demo.y)
    peers = [out["movement_primitives_ms"], out["pydmps_ms"]]
    out["speedup_vs_fastest_peer"] = min(peers) / out["lap_ms"]
    return out


# ------------------------------------------------------------- pose DMP


def _timed(
    fn: Callable[[], tuple[FloatArray, FloatArray]], repeat: int, *, warm_up: bool = True
) -> tuple[float, tuple[FloatArray, FloatArray]]:
    """Median ms of ``repeat`` calls, and the (deterministic) result of the last one.

    Like :func:`_median_ms`, but the result is kept: the peer's 60 s pose case
    takes tens of seconds, so an extra call just for the errors would double it.
    """
    out = fn() if warm_up else None
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    assert out is not None
    return statistics.median(times) * 1000.0, out


def _rmse_deg(a: FloatArray, b: FloatArray) -> float:
    """RMS of the geodesic angle between orientations (n, 4), x y z w, degrees."""
    n = min(a.shape[0], b.shape[0])
    return float(np.sqrt(np.mean(geodesic_deg(a[:n], b[:n]) ** 2)))


def _lap_pose(demo: Trajectory) -> tuple[FloatArray, FloatArray]:
    r = dmp.learn(demo).rollout()
    assert r.orientation is not None
    return r.position, r.orientation


def _movement_primitives_pose(demo: Trajectory) -> tuple[FloatArray, FloatArray]:
    """CartesianDMP (Ude et al. 2014 for the orientation): poses (n, 7) with w x y z."""
    from movement_primitives.dmp import CartesianDMP

    assert demo.orientation is not None
    mp = CartesianDMP(
        execution_time=demo.duration_s,
        dt=float(demo.t[1] - demo.t[0]),
        n_weights_per_dim=KERNELS,
    )
    poses = np.hstack([demo.y, demo.orientation[:, [3, 0, 1, 2]]])  # x y z w -> w x y z
    mp.imitate(demo.t, poses)
    mp.configure(start_y=poses[0], goal_y=poses[-1])
    _, y = mp.open_loop()
    y = np.asarray(y)
    return y[:, :3], y[:, [4, 5, 6, 3]]  # back to x y z w


POSE_LIBS: dict[str, Callable[[Trajectory], tuple[FloatArray, FloatArray]]] = {
    "lap": _lap_pose,
    "movement_primitives": _movement_primitives_pose,
}


def bench_pose(duration_s: float, repeat: int, *, peer_warm_up: bool = True) -> dict[str, float]:
    """Learn + rollout of the tilted eight (position and orientation) at 1 kHz.

    ``peer_warm_up=False`` skips the peer's untimed first call (``run`` does on
    the 60 s case: the 10 s case has already warmed it in this process, and one
    call takes about half a minute).
    """
    demo = eight_demo(EightSpec(duration_s=duration_s, rate_hz=1000.0), tilt=TiltSpec())
    assert demo.orientation is not None
    out: dict[str, float] = {"samples": demo.n}
    for name, fn in POSE_LIBS.items():
        lap = name.startswith("lap")
        reps = repeat if lap else max(1, repeat // 3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ms, (pos, quat) = _timed(functools.partial(fn, demo), reps, warm_up=lap or peer_warm_up)
        out[f"{name}_ms"] = ms
        out[f"{name}_rmse_mm"] = _rmse_mm(pos, demo.y)
        out[f"{name}_rmse_deg"] = _rmse_deg(quat, demo.orientation)
    out["speedup_vs_movement_primitives"] = out["movement_primitives_ms"] / out["lap_ms"]
    return out


def format_pose(p10: dict[str, Any], p60: dict[str, Any]) -> list[str]:
    """The pose rows of the table: one line per library, 10 s and 60 s side by side."""
    lines = [
        f"Pose DMP learn + rollout, {KERNELS} kernels, tilted eight at 1 kHz "
        "(position RMSE mm, orientation RMSE deg)",
        f"{'library':22}{'10 s: ms':>12}{'mm':>9}{'deg':>9}{'60 s: ms':>12}{'mm':>9}{'deg':>9}",
    ]
    for name in POSE_LIBS:
        lines.append(
            f"{name:22}"
            + "".join(
                f"{p[name + '_ms']:12.2f}{p[name + '_rmse_mm']:9.4f}{p[name + '_rmse_deg']:9.5f}"
                for p in (p10, p60)
            )
        )
    lines.append(
        f"lap is {p10['speedup_vs_movement_primitives']:.0f}x (10 s) and "
        f"{p60['speedup_vs_movement_primitives']:.0f}x (60 s) faster than movement_primitives"
    )
    return lines


# ------------------------------------------------------------------ DTW


def _path_to_aligned(path: list[tuple[int, int]], n: int, query: FloatArray) -> FloatArray:
    p = np.asarray(path, dtype=np.float64)
    i = p[:, 0].astype(np.intp)
    index = np.bincount(i, weights=p[:, 1], minlength=n) / np.bincount(i, minlength=n)
    return resample_at(query, index)


def bench_dtw(rate_hz: float, slow_peers: bool) -> dict[str, Any]:
    spec = EightSpec(duration_s=20.0, rate_hz=rate_hz)
    corr = CorrectionSpec(rate_hz=rate_hz)
    ref = eight_demo(spec).y
    d2, intended = eight_correction(spec, corr)
    query = d2.y
    out: dict[str, Any] = {"reference_samples": ref.shape[0], "query_samples": query.shape[0]}

    out["lap_ms"] = _median_ms(lambda: align(ref, query), 5)
    out["lap_rmse_mm"] = _rmse_mm(align(ref, query).aligned, intended.y)
    # what adaptation uses: DTW, then the flagged segment retimed linearly
    l1 = dmp.learn(eight_demo(spec))
    result = adapt(l1, d2)
    out["lap_retimed_rmse_mm"] = _rmse_mm(result.alignment.aligned, intended.y)

    from dtaidistance import dtw_ndim
    from fastdtw import fastdtw

    cells_gb = (ref.shape[0] + 1) * (query.shape[0] + 1) * 8 / 1e9
    if cells_gb < 2.0:
        path: list[tuple[int, int]] = []

        def run_c() -> None:
            path[:] = dtw_ndim.warping_path(ref, query, use_c=True)

        out["dtaidistance_c_ms"] = _median_ms(run_c, 2)
        out["dtaidistance_c_rmse_mm"] = _rmse_mm(
            _path_to_aligned(path, ref.shape[0], query), intended.y
        )
    else:
        out["dtaidistance_c_skipped"] = f"needs {cells_gb:.1f} GB for the full cost matrix"
    if slow_peers:  # pure Python: minutes at 1 kHz
        t0 = time.perf_counter()
        path = dtw_ndim.warping_path(ref, query)  # the default: use_c=False
        out["dtaidistance_default_ms"] = (time.perf_counter() - t0) * 1000.0
        out["dtaidistance_default_rmse_mm"] = _rmse_mm(
            _path_to_aligned(path, ref.shape[0], query), intended.y
        )
    else:
        out["dtaidistance_default_skipped"] = "pure Python; run only on the 100 Hz case"
    t0 = time.perf_counter()
    _, fpath = fastdtw(ref, query)
    out["fastdtw_ms"] = (time.perf_counter() - t0) * 1000.0
    out["fastdtw_rmse_mm"] = _rmse_mm(_path_to_aligned(fpath, ref.shape[0], query), intended.y)
    return out


# ------------------------------------------------------------ adaptation


def bench_adapt(repeat: int) -> dict[str, Any]:
    """Latency (align + re-learn + rollout) and the eight's figures, both splices."""
    spec = EightSpec(duration_s=20.0, rate_hz=1000.0)
    l1 = dmp.learn(eight_demo(spec))
    roll = l1.rollout()
    d2, _ = eight_correction(spec, CorrectionSpec(slowdown=0.5, noise_m=0.0002))
    out: dict[str, Any] = {"trajectory_s": 20.0, "rate_hz": 1000.0, "correction_speed": 0.5}
    for splice in ("smooth", "hard"):
        out[f"{splice}_latency_ms"] = _median_ms(
            functools.partial(adapt, l1, d2, splice=splice, before_rollout=roll), repeat
        )
        r = adapt(l1, d2, splice=splice, before_rollout=roll)
        m = r.metrics
        out[splice] = {
            "mse_mm2": m.tables(),
            "outside_rms_mm": m.outside_rms_mm,
            "outside_max_mm": m.outside_max_mm,
            "cut_acceleration_jump_m_s2": m.cut_acceleration_jump,
        }
    out["latency_ms"] = out["smooth_latency_ms"]
    return out


def bench_many_corrections(corrections: int, repeat: int) -> dict[str, Any]:
    """Adapt latency after ``corrections`` smooth corrections of one skill: the next
    corrections, each of the version the previous one made (its forcing term took over
    its parent's evaluation: one edit applied), against L(N) loaded from its arrays (every
    evaluation applies all N edits, as before ``ForcingTerm``'s memo); the eight, 20 s at
    1 kHz, seven corrections in turn."""
    from lap_common.core.serialize import dmp_from_arrays, dmp_to_arrays

    spec = EightSpec(duration_s=20.0, rate_hz=1000.0)
    runs = [eight_correction(spec, CorrectionSpec(target_scale=0.7 + 0.05 * k, seed=k))[0]
            for k in range(7)]  # fmt: skip
    ln = dmp.learn(eight_demo(spec))
    first = _median_ms(functools.partial(adapt, ln, runs[0]), repeat)
    for i in range(corrections):
        ln = adapt(ln, runs[i % 7]).after
    d2 = runs[corrections % 7]
    copies = [dmp_from_arrays(dmp_to_arrays(ln)) for _ in range(repeat + 1)]
    full = _median_ms(lambda: adapt(copies.pop(), d2), repeat)
    exact = bool(
        np.array_equal(adapt(ln, d2).after.rollout().y,
                       adapt(dmp_from_arrays(dmp_to_arrays(ln)), d2).after.rollout().y)
    )  # fmt: skip
    # the memo's case is the service's: each correction adapts the version the previous one
    # made (a second correction of one parent evaluates it anew: the child took its parts)
    chained = []
    for i in range(repeat):
        t0 = time.perf_counter()
        ln = adapt(ln, runs[(corrections + i) % 7]).after
        chained.append((time.perf_counter() - t0) * 1000.0)
    memo = float(np.median(chained))
    return {"corrections": corrections, "first_ms": first, "memo_ms": memo, "full_ms": full,
            "speedup": full / memo, "bit_identical": exact}  # fmt: skip


# ---------------------------------------------------------------- memory


def _peak_rss_child(queue: multiprocessing.Queue) -> None:  # type: ignore[type-arg]
    spec = EightSpec(duration_s=60.0, rate_hz=1000.0)
    l1 = dmp.learn(eight_demo(spec))
    d2, _ = eight_correction(spec, CorrectionSpec())
    adapt(l1, d2)
    queue.put(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)


def bench_peak_rss() -> float:
    """Peak RSS (MB) of a fresh process that learns, aligns and adapts a 60 s, 1 kHz eight."""
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_peak_rss_child, args=(queue,))
    proc.start()
    try:
        value = float(queue.get(timeout=300))
    finally:
        proc.join(timeout=30)
    return value


def run(quick: bool = False) -> dict[str, Any]:
    """All core benchmarks; ``quick`` skips the minutes-long pure-Python peers."""
    t0 = time.perf_counter()
    rep = 5 if quick else 15
    dmp10 = bench_dmp(10.0, rep)
    dmp60 = bench_dmp(60.0, max(3, rep // 3))
    pose10 = bench_pose(10.0, rep)
    pose60 = bench_pose(60.0, max(3, rep // 3), peer_warm_up=False)
    dtw100 = bench_dtw(100.0, slow_peers=not quick)
    dtw1k = bench_dtw(1000.0, slow_peers=False)
    result: dict[str, Any] = {
        "dmp": {**dmp10, "kernels": KERNELS, "case": "eight, 10 s at 1 kHz, 3-D", "60s": dmp60},
        "pose": {
            **pose10,
            "kernels": KERNELS,
            "case": "tilted eight (TiltSpec), 10 s at 1 kHz, position + orientation",
            "60s": pose60,
        },
        "dtw": {**dtw1k, "case": "eight with correction, 20 s at 1 kHz", "100hz": dtw100},
        "adapt": bench_adapt(rep),
        "many_corrections": bench_many_corrections(25 if quick else 100, max(3, rep // 3)),
        "peak_rss_mb": bench_peak_rss(),
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "processor": platform.machine(),
            "cpus": multiprocessing.cpu_count(),
        },
        "notes": [
            f"learn + rollout with {KERNELS} kernels per dimension for every library; "
            "peers called as their documentation recommends: movement_primitives "
            "DMP.imitate + open_loop (rk4-cython), pydmps DMPs_discrete.imitate_path + rollout",
            "pose: lap's pose DMP (one linear system over position and the rotation vector "
            "relative to the goal, Koutras & Doulgeri) vs movement_primitives CartesianDMP "
            "(Ude et al.'s quaternion DMP, imitate + open_loop: rk4-cython for the position, "
            "its cython quaternion Euler step for the orientation; quaternions given scalar "
            "first as it expects); *_rmse_deg is the RMS of the geodesic angle to the "
            "demonstration; the peer's 60 s case is timed once, without a warm-up call",
            "dtw: lap's multiscale banded DTW (dtaidistance C at every level) vs dtaidistance "
            "warping_path with use_c=True and with its default (pure Python), and fastdtw "
            "(radius 1); *_rmse_mm is the aligned D2 against the true corrected path: raw DTW "
            "shrinks the correction (it slides along the path to match the old shape); "
            "lap_retimed_rmse_mm is the alignment adaptation uses, with the flagged segment "
            "mapped linearly",
            "adapt latency: align + re-learn + rollout of L2, correction recorded at half speed",
            "after N corrections: adapt of L(N+1) from L(N) as the adaptation made it (the "
            "forcing term reuses its parent's evaluation) vs from L(N) loaded from its "
            "arrays (every one of the N edits evaluated); the result is bit-identical",
            "times are medians after one warm-up call",
        ],
    }
    result["wall_s"] = time.perf_counter() - t0
    return result


def format_table(r: dict[str, Any]) -> str:
    d, d60, w, w100, a = r["dmp"], r["dmp"]["60s"], r["dtw"], r["dtw"]["100hz"], r["adapt"]
    lines = [
        f"DMP learn + rollout, {KERNELS} kernels, 3-D eight at 1 kHz",
        f"{'library':22}{'10 s: ms':>12}{'RMSE mm':>10}{'60 s: ms':>12}{'RMSE mm':>10}",
    ]
    for name in DMP_LIBS:
        lines.append(
            f"{name:22}{d[name + '_ms']:12.2f}{d[name + '_rmse_mm']:10.4f}"
            f"{d60[name + '_ms']:12.2f}{d60[name + '_rmse_mm']:10.4f}"
        )
    lines += [
        f"lap is {d['speedup_vs_fastest_peer']:.0f}x (10 s) and "
        f"{d60['speedup_vs_fastest_peer']:.0f}x (60 s) faster than the fastest peer",
        "",
        *format_pose(r["pose"], r["pose"]["60s"]),
        "",
        "DTW alignment of the correction run onto L1 (eight, 20 s)",
        f"{'method':22}{'100 Hz: ms':>12}{'RMSE mm':>10}{'1 kHz: ms':>12}{'RMSE mm':>10}",
    ]
    lines.append(
        f"{'lap + segment retiming':22}{'':>12}{w100['lap_retimed_rmse_mm']:10.3f}"
        f"{'':>12}{w['lap_retimed_rmse_mm']:10.3f}"
    )
    for name in ("lap", "dtaidistance_c", "dtaidistance_default", "fastdtw"):

        def cell(case: dict[str, Any], name: str = name) -> str:
            if name + "_ms" not in case:
                return f"{'skipped':>12}{'':>10}"
            return f"{case[name + '_ms']:12.1f}{case[name + '_rmse_mm']:10.3f}"

        lines.append(f"{name:22}{cell(w100)}{cell(w)}")
    s, h = a["smooth"], a["hard"]
    lines += [
        "",
        "Adaptation, eight 20 s at 1 kHz, correction at half speed, 0.2 mm noise",
        f"latency (align + re-learn + rollout): smooth {a['smooth_latency_ms']:.1f} ms, "
        f"hard {a['hard_latency_ms']:.1f} ms",
        f"{'mm² per axis':22}{'L2 vs D2 whole':>28}{'L2 vs D2 segment':>28}",
    ]
    for name, m in (("smooth", s), ("hard", h)):
        full = " ".join(f"{v:8.3f}" for v in m["mse_mm2"]["L2_vs_D2"]["full"])
        seg = " ".join(f"{v:8.3f}" for v in m["mse_mm2"]["L2_vs_D2"]["segment"])
        lines.append(f"{name:22}{full:>28}{seg:>28}")
    mc = r["many_corrections"]
    lines += [
        f"L2 outside the segment, RMS from L1: smooth {s['outside_rms_mm']:.5f} mm, "
        f"hard {h['outside_rms_mm']:.3f} mm",
        f"after {mc['corrections']} corrections of one skill: adapt {mc['memo_ms']:.1f} ms "
        f"(first correction {mc['first_ms']:.1f} ms); every edit evaluated anew "
        f"{mc['full_ms']:.1f} ms ({mc['speedup']:.1f}x slower); "
        f"{'bit-identical' if mc['bit_identical'] else 'NOT IDENTICAL'}",
        "paper (Tables 1-2, mean): L2 vs D2 whole X 443.5 Y 275.6, segment X 52.3 Y 102.1",
        "",
        f"peak RSS, 60 s at 1 kHz (learn + align + adapt, fresh process): "
        f"{r['peak_rss_mb']:.0f} MB",
        f"wall time {r['wall_s']:.0f} s",
    ]
    return "\n".join(lines)
