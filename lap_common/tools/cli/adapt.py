"""``lap adapt``: learn L1 from D1, adapt it to the correction D2, offline."""

from __future__ import annotations

import argparse
import time
from typing import TYPE_CHECKING, Any

from lap_common.core.defaults import (
    APPROXIMATOR_NAMES,
    DEFAULT_KERNELS,
    DEFAULT_THRESHOLD_DEG,
    DEFAULT_THRESHOLD_M,
    DEFAULT_WINDOW,
    SPLICES,
)
from lap_common.tools.cli.common import CommandError, SubParsers, print_json

if TYPE_CHECKING:
    from lap_common.core.adaptation import AdaptResult
    from lap_common.core.trajectory import Trajectory


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "adapt",
        help="learn D1, adapt it to the correction D2, report the paper's tables (offline)",
        description=(
            "Learn a DMP (L1) from the demonstration D1, align the correction run D2 to it, "
            "re-learn the corrected segment and splice it in (L2). Files: CSV with header "
            "t,x,y,z, optional orientation qx,qy,qz,qw (a unit quaternion, scalar last; all "
            "four or none: then the whole pose is learned), impedance (0/1) and ref_t (the "
            "time of L1 the robot tracked: exact alignment), or .npz with the same arrays."
        ),
    )
    p.add_argument("--demo", required=True, metavar="D1.csv", help="the demonstration D1")
    p.add_argument("--correction", required=True, metavar="D2.csv", help="the correction run D2")
    p.add_argument("--splice", choices=SPLICES, default="smooth", help="default: smooth")
    p.add_argument(
        "--region",
        metavar="T0,T1",
        help="corrected segment in D2's time, s (default: D2's impedance column, else automatic)",
    )
    p.add_argument(
        "--window",
        default=str(DEFAULT_WINDOW),
        metavar="N|Ss",
        help=f"window extension at both ends: samples, or seconds with an s suffix "
        f"(default {DEFAULT_WINDOW} samples)",
    )
    p.add_argument(
        "--transition",
        type=float,
        metavar="S",
        help="smooth splice: taper at each end of the segment, s (default 3%% of the segment, "
        "longer if the correction is still large at a cut)",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=DEFAULT_THRESHOLD_M,
        metavar="M",
        help=f"automatic segment: deviation that marks a correction, m "
        f"(default {DEFAULT_THRESHOLD_M})",
    )
    p.add_argument(
        "--threshold-deg",
        type=float,
        default=DEFAULT_THRESHOLD_DEG,
        metavar="DEG",
        help=f"automatic segment of a pose: orientation deviation that marks a correction, "
        f"degrees (default {DEFAULT_THRESHOLD_DEG})",
    )
    p.add_argument("--approximator", choices=APPROXIMATOR_NAMES, default=APPROXIMATOR_NAMES[0])
    p.add_argument(
        "--kernels", type=int, default=DEFAULT_KERNELS, metavar="N", help="basis functions"
    )
    p.add_argument("--out", metavar="L2.csv", help="write L2 on L1's time grid (.csv or .npz)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(handler=run)


def parse_region(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        t0, t1 = float(parts[0]), float(parts[1])
    except ValueError:
        raise CommandError(f"--region {text!r}: expected two numbers T0,T1 in seconds") from None
    return t0, t1


def parse_window(text: str) -> int | float:
    try:
        if text.endswith("s"):
            value: int | float = float(text[:-1])
        else:
            value = int(text)
    except ValueError:
        raise CommandError(
            f"--window {text!r}: expected samples (20) or seconds with an s suffix (0.02s)"
        ) from None
    if value < 0:
        raise CommandError(f"--window {text!r}: must not be negative")
    return value


def _read(path: str) -> Trajectory:
    from lap_common.core.trajectory import TrajectoryError, read_trajectory

    try:
        return read_trajectory(path)
    except TrajectoryError as exc:
        raise CommandError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    # the numerical core (numpy, scipy) is imported only when the command runs
    from lap_common.core import dmp
    from lap_common.core.adaptation import AdaptationError, adapt
    from lap_common.core.approximators import make_approximator
    from lap_common.core.trajectory import write_trajectory

    region = parse_region(args.region)
    window = parse_window(args.window)
    if args.kernels < 10:
        raise CommandError(f"--kernels {args.kernels}: at least 10 are needed")
    d1 = _read(args.demo)
    d2 = _read(args.correction)
    if d1.dims != d2.dims:
        raise CommandError(
            f"{args.correction}: {d2.dims} position columns, but {args.demo} has {d1.dims}"
        )
    if d1.has_orientation != d2.has_orientation:
        with_, without = (
            (args.demo, args.correction)
            if d1.has_orientation
            else (
                args.correction,
                args.demo,
            )
        )
        raise CommandError(
            f"{without}: no orientation columns (qx,qy,qz,qw), but {with_} has them; "
            "give both or neither"
        )
    t0 = time.perf_counter()
    try:
        l1 = dmp.learn(d1, make_approximator(args.approximator, args.kernels))
        l1_roll = l1.rollout()
    except ValueError as exc:
        raise CommandError(f"{args.demo}: {exc}") from None
    learn_ms = (time.perf_counter() - t0) * 1000.0
    try:
        result = adapt(
            l1,
            d2,
            splice=args.splice,
            region=region,
            window=window,
            transition_s=args.transition,
            threshold_m=args.threshold,
            threshold_deg=args.threshold_deg,
            before_rollout=l1_roll,
        )
    except AdaptationError as exc:
        raise CommandError(f"{args.correction}: {exc}") from None
    if args.out:
        try:
            write_trajectory(args.out, result.after_rollout.as_trajectory())
        except OSError as exc:
            raise CommandError(f"{args.out}: cannot write ({exc.strerror})") from None
    report = to_report(result, learn_ms)
    if args.json:
        print_json(report)
    else:
        print(format_report(report))
    return 0


def to_report(result: AdaptResult, learn_ms: float) -> dict[str, Any]:
    """The JSON object of ``lap adapt --json``."""
    m = result.metrics
    seg = result.segment
    out: dict[str, Any] = {
        "splice": result.splice,
        "segment": {
            "t_start": seg.t_start,
            "t_end": seg.t_end,
            "source": seg.source,
            "window_samples": result.window,
        },
        "mse_mm2": m.tables(),
        "outside_rms_mm": m.outside_rms_mm,
        "outside_max_mm": m.outside_max_mm,
        "cut_jumps": {
            "velocity_m_s": m.cut_velocity_jump,
            "acceleration_m_s2": m.cut_acceleration_jump,
        },
        "timings_ms": {
            "learn": learn_ms,
            "align": result.timings_ms["align"],
            "relearn": result.timings_ms["relearn"],
        },
    }
    if m.orientation is not None:
        out["orientation_deg"] = m.orientation.as_dict()
    return out


def format_report(r: dict[str, Any]) -> str:
    """The paper's Tables 1 and 2, as text."""
    from lap_common.core.trajectory import AXES

    dims = len(r["mse_mm2"]["L1_vs_D2"]["full"])
    names = [a.upper() for a in AXES[:dims]] + [f"Q{j}" for j in range(len(AXES), dims)]
    seg = r["segment"]

    def table(title: str, key: str) -> list[str]:
        head = f"{'':12}" + "".join(f"{'MSE ' + n:>12}" for n in names)
        rows = [
            f"{label:12}" + "".join(f" {v:11.3f}" for v in r["mse_mm2"][which][key])
            for label, which in (("L1 vs D2", "L1_vs_D2"), ("L2 vs D2", "L2_vs_D2"))
        ]
        return [title, head, *rows, ""]

    t = r["timings_ms"]
    cuts = r["cut_jumps"]
    lines = [
        f"splice {r['splice']}; segment {seg['t_start']:.3f} s to {seg['t_end']:.3f} s of L1 "
        f"({seg['source']}); window {seg['window_samples']} samples",
        "",
        *table("Table 1. Mean squared error, whole trajectory (mm²)", "full"),
        *table("Table 2. Mean squared error in the adapted segment (mm²)", "segment"),
        f"L2 outside the segment: {r['outside_rms_mm']:.3g} mm RMS, "
        f"{r['outside_max_mm']:.3g} mm max from L1",
        f"at the cuts: velocity jump {cuts['velocity_m_s']:.2e} m/s, "
        f"acceleration jump {cuts['acceleration_m_s2']:.2e} m/s²",
        *orientation_table(r.get("orientation_deg")),
        f"time: learn {t['learn']:.1f} ms, align {t['align']:.1f} ms, "
        f"relearn {t['relearn']:.1f} ms",
    ]
    return "\n".join(lines)


def orientation_table(o: dict[str, dict[str, float]] | None) -> list[str]:
    """Table 3 (orientation, degrees) as lines; none for a position-only skill."""
    if o is None:
        return []
    head = f"{'':12}" + "".join(
        f"{h:>12}" for h in ("mean", "RMS", "max", "seg. mean", "seg. RMS", "seg. max")
    )
    rows = []
    for label, key in (("L1 vs D2", "L1_vs_D2"), ("L2 vs D2", "L2_vs_D2")):
        full, segment = o[f"{key}_full"], o[f"{key}_segment"]
        values = [full["mean"], full["rms"], full["max"], *segment.values()]
        rows.append(f"{label:12}" + "".join(f" {v:11.3f}" for v in values))
    drift = o["drift_outside"]
    return [
        "",
        "Table 3. Orientation error, geodesic angle (degrees): whole trajectory, segment",
        head,
        *rows,
        f"L2's orientation outside the segment: {drift['rms']:.3g}° RMS, "
        f"{drift['max']:.3g}° max from L1",
    ]
