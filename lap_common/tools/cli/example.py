"""``lap example``: write the paper's eight-figure experiment as trajectory files."""

from __future__ import annotations

import argparse
from pathlib import Path

from lap_common.tools.cli.common import CommandError, SubParsers


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "example",
        help="write D1.csv (the wrong eight) and D2.csv (its correction) for lap adapt",
        description=(
            "The paper's experiment, generated: D1 is an eight whose lower half is 1.5x too "
            "big; D2 is the run in which the operator shrinks the middle of the lower loop "
            "while the robot moves at half speed in impedance mode (impedance column set), "
            "with 0.2 mm sensor noise. intended.csv is the corrected path on D1's timing. "
            "--task tilt: full poses (qx,qy,qz,qw columns); D1 also holds the pen tilted "
            "20 degrees on the lower loop, which D2 corrects too."
        ),
    )
    p.add_argument(
        "--task",
        choices=("eight", "tilt"),
        default="eight",
        help="eight: positions only (default); tilt: full poses with a wrong tilt",
    )
    p.add_argument(
        "--ref-t",
        action="store_true",
        help="give D2 a ref_t column (the D1 time the robot tracked, as robot-sim records it)",
    )
    p.add_argument(
        "--wobble",
        type=float,
        default=0.0,
        metavar="F",
        help="the robot's speed during the correction varies by this fraction (0 to < 1)",
    )
    p.add_argument("--out", default="out/example", metavar="DIR", help="default: out/example")
    p.add_argument("--duration", type=float, default=20.0, metavar="S", help="D1's duration, s")
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ", help="D1's rate, Hz")
    p.add_argument("--d2-rate", type=float, default=1000.0, metavar="HZ", help="D2's rate, Hz")
    p.add_argument("--noise", type=float, default=0.0002, metavar="M", help="sensor noise, m")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from lap_common.core.examples import (
        CorrectionSpec,
        EightSpec,
        TiltSpec,
        eight_correction,
        eight_demo,
    )
    from lap_common.core.trajectory import write_trajectory

    for name in ("duration", "rate", "d2_rate"):
        if not getattr(args, name) > 0:
            raise CommandError(f"--{name.replace('_', '-')} must be > 0")
    if not args.noise >= 0:
        raise CommandError("--noise must be >= 0")
    if not 0 <= args.wobble < 1:
        raise CommandError(f"--wobble {args.wobble}: must be in [0, 1)")
    spec = EightSpec(duration_s=args.duration, rate_hz=args.rate)
    corr = CorrectionSpec(
        noise_m=args.noise, rate_hz=args.d2_rate, seed=args.seed, speed_wobble=args.wobble
    )
    tilt = TiltSpec() if args.task == "tilt" else None
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        d2, intended = eight_correction(spec, corr, tilt, ref_t=args.ref_t)
        write_trajectory(out / "D1.csv", eight_demo(spec, tilt))
        write_trajectory(out / "D2.csv", d2)
        write_trajectory(out / "intended.csv", intended)
    except OSError as exc:
        raise CommandError(f"{out}: cannot write ({exc.strerror})") from None
    print(f"wrote {out / 'D1.csv'}, {out / 'D2.csv'} and {out / 'intended.csv'}")
    return 0
