"""``lap demo``: the paper's eight-figure experiment end to end through the live services."""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from lap_common.bus.session import VIEWS_FILE
from lap_common.tools.cli.common import (
    CommandError,
    SubParsers,
    add_cell_argument,
    print_json,
    use_cell,
)


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "demo",
        help="the paper's eight-figure experiment through the live services",
        description=(
            "Starts the router and the services, or, if LAP_ZENOH_CONNECT names a router "
            "(or --cell NAME is given: that cell's router, on LAP_ZENOH_CONNECT or "
            "127.0.0.1:7447), waits (--wait) for the services there and fails if they do not "
            "all answer; then per trial: the simulated operator teaches a wrong eight, "
            "corrects it by voice and hand, and production runs it. Prints the paper's "
            "Tables 1-2 and writes DIR/report.json and the recordings; exits 1 when a result "
            "cannot be right (report.json's problems)."
        ),
    )
    p.add_argument("--trials", type=int, default=5, metavar="N", help="default 5")
    p.add_argument("--splice", choices=("smooth", "hard", "both"), default="both")
    p.add_argument(
        "--task",
        choices=("eight", "pick-place", "tilt"),
        default="eight",
        help="the eight (default), the paper's pick-and-place, where the height varies, or "
        "tilt: the eight as a full pose, the pen also held 20 degrees tilted on the lower loop",
    )
    p.add_argument("--out", default="out/demo", metavar="DIR", help="default out/demo")
    p.add_argument("--realtime", action="store_true", help="run the robot 1:1 with the clock")
    p.add_argument("--viewer", action="store_true", help="open the MuJoCo viewer (robot-sim)")
    live = p.add_mutually_exclusive_group()
    live.add_argument(
        "--rerun-viewer",
        action="store_true",
        help="stream every started service live to one Rerun viewer (on 127.0.0.1:"
        "--rerun-port, started if none runs), in addition to the .rrd files",
    )
    live.add_argument(
        "--rerun-connect", metavar="URL", help="stream every started service live to URL"
    )
    p.add_argument(
        "--rerun-port", type=int, default=9876, metavar="P", help="--rerun-viewer's port (9876)"
    )
    p.add_argument(
        "--wait",
        type=float,
        default=120.0,
        metavar="S",
        help="with LAP_ZENOH_CONNECT: how long to wait for the services to answer (120 s)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    add_cell_argument(p, "use this cell's running services (lap up --cell NAME)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from lap_common.bus.runtime import RemoteError
    from lap_common.tools.demo.checks import implausible
    from lap_common.tools.demo.run import PAPER, Demo, DemoError
    from lap_common.tools.demo.stack import DemoStackError, services

    if not 1 <= args.trials <= 50:
        raise CommandError(f"--trials {args.trials}: between 1 and 50")
    if not 0 < args.wait <= 3600:
        raise CommandError(f"--wait {args.wait}: seconds, more than 0 and at most 3600")
    cell_required = args.cell is not None
    cell = use_cell(args)
    splices = ("smooth", "hard") if args.splice == "both" else (args.splice,)
    out = Path(args.out).resolve()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # e.g. the image's /app, not writable by its user: --out
        raise CommandError(f"--out {out}: cannot create it: {exc.strerror}") from None
    t_start = time.monotonic()

    def say(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    say(
        f"lap demo: {args.task}, {args.trials} trials, splice {args.splice}, cell {cell}, "
        f"output {out}"
    )
    live = _live_url(args, out)
    trials = []
    try:
        with services(
            out,
            realtime=args.realtime,
            viewer=args.viewer,
            live=live,
            cell_required=cell_required,
            wait_s=args.wait,
        ) as stack:
            say(f"services up on {stack.endpoint} ({', '.join(stack.started) or 'running'})")
            say(f"session {stack.session or '?'}, recordings {stack.recordings}")
            if live and not stack.started:
                say(f"note: running services stream live where they were told to, not to {live}")
            demo = Demo(stack.endpoint, say, out)
            try:
                for seed in range(1, args.trials + 1):
                    trials.append(demo.trial(seed, splices, args.task))
            finally:
                demo.close()
            recordings = stack.recordings
    except (DemoError, DemoStackError, RemoteError, TimeoutError) as exc:
        raise CommandError(str(exc)) from None
    copied = _collect_recordings(recordings, out) if stack.started else []
    report = _report(trials, splices, PAPER, time.monotonic() - t_start)
    problems = implausible(report)
    report["problems"] = problems
    (out / "report.json").write_text(_dumps(report))
    if args.json:
        print_json(report)
    else:
        print(format_report(report))
        print(f"\nreport: {out / 'report.json'}")
        if copied:
            print(f"recordings: rerun {out}/{VIEWS_FILE} {out}/*.rrd")
        elif recordings.is_dir():  # the running services' files: final when they stop
            print(f"recordings: rerun {recordings}/{VIEWS_FILE} {recordings}/*.rrd "
                  f"(session {stack.session or '?'})")  # fmt: skip
        else:
            print(
                f"recordings: {recordings} (session {stack.session or '?'}), on the services' "
                "file system, not on this one"
            )
    if problems:
        raise CommandError(
            "results that cannot be right (report.json's problems):\n  " + "\n  ".join(problems)
        )
    return 0


def _live_url(args: argparse.Namespace, out: Path) -> str | None:
    if args.rerun_connect:
        return str(args.rerun_connect)
    if not args.rerun_viewer:
        return None
    from lap_common.tools.viewer import ViewerError, ensure_viewer

    try:
        url, _pid = ensure_viewer(args.rerun_port, log_file=out / "rerun-viewer.log")
    except ViewerError as exc:
        raise CommandError(f"--rerun-viewer: {exc}") from None
    return url


def _collect_recordings(src: Path, dst: Path) -> list[Path]:
    """Copy the session's .rrd files and its views file next to the report (one recording:
    same id), in place of the copies an earlier demo left there (``rerun DIR/lap.rbl
    DIR/*.rrd`` must open this run only)."""
    for old in [*dst.glob("*.rrd"), dst / VIEWS_FILE]:
        if old.is_file() and old.resolve().parent != src.resolve():
            old.unlink()
    out = []
    files = [*sorted(src.glob("*.rrd")), *sorted(src.glob(VIEWS_FILE))] if src.is_dir() else []
    for rrd in files:
        target = dst / rrd.name
        if rrd.resolve() != target.resolve():
            shutil.copy2(rrd, target)
        out.append(target)
    return out


def _mean(rows: list[list[float]]) -> list[float]:
    if not rows:
        return []
    n = min(len(r) for r in rows)
    return [sum(r[i] for r in rows) / len(rows) for i in range(n)]


def _report(
    trials: list[Any], splices: tuple[str, ...], paper: Any, wall_s: float
) -> dict[str, Any]:
    rows = []
    for tr in trials:
        for splice in splices:
            a = tr.adaptations.get(splice)
            if a is None:
                continue
            rows.append(
                {
                    "seed": tr.seed,
                    "splice": splice,
                    "mse_mm2": a["mse_mm2"],
                    "outside_rms_mm": a["outside_rms_mm"],
                    **({"orientation_deg": a["orientation_deg"]} if "orientation_deg" in a else {}),
                    "commands": tr.commands,
                    "answers": tr.answers,
                    "skill": tr.skill,
                    "production": tr.production,
                    "live": tr.live,
                }
            )
    mean: dict[str, Any] = {}
    for splice in splices:
        mine = [r for r in rows if r["splice"] == splice]
        mean[splice] = {
            "mse_mm2": {
                which: {
                    part: _mean([r["mse_mm2"][which][part] for r in mine])
                    for part in ("full", "segment")
                }
                for which in ("L1_vs_D2", "L2_vs_D2")
            },
            "outside_rms_mm": _mean([[r["outside_rms_mm"] or 0.0] for r in mine])[:1] or [0.0],
        }
        mean[splice]["outside_rms_mm"] = mean[splice]["outside_rms_mm"][0]
    return {"trials": rows, "mean": mean, "paper": paper, "wall_s": wall_s}


def _dumps(obj: Any) -> str:
    import json

    return json.dumps(obj, indent=1)


def table(header: list[str], rows: list[list[str]], left: int = 0) -> list[str]:
    """Lines of a table whose columns never run together: each column as wide as its
    widest cell, two spaces between; the first ``left`` columns left-aligned, the rest
    right-aligned (numbers)."""
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        out = [c.ljust(w) if i < left else c.rjust(w) for i, (c, w) in
               enumerate(zip(cells, widths, strict=True))]  # fmt: skip
        return "  ".join(out).rstrip()

    return [line(header), *(line(r) for r in rows)]


def format_report(r: dict[str, Any]) -> str:
    lines = []
    for title, part in (
        ("Table 1. MSE, whole trajectory (mm²)", "full"),
        ("Table 2. MSE in the adapted segment (mm²)", "segment"),
    ):
        rows: list[list[str]] = []
        n_axes = 2
        for which, label in (("L1_vs_D2", "L1 vs D2"), ("L2_vs_D2", "L2 vs D2")):
            for splice, mean in r["mean"].items():
                for row in r["trials"]:
                    if row["splice"] != splice:
                        continue
                    v = row["mse_mm2"][which][part]
                    n_axes = max(n_axes, len(v))
                    rows.append([label, splice, str(row["seed"]), *(f"{x:.3f}" for x in v)])
                v = mean["mse_mm2"][which][part]
                rows.append([label, splice, "mean", *(f"{x:.3f}" for x in v)])
            p = r["paper"][which][part]
            rows.append([label, "paper", "mean", *(f"{x:.1f}" for x in p)])
        header = ["", "splice", "trial", *"XYZ"[:n_axes]]
        rows = [row + [""] * (len(header) - len(row)) for row in rows]
        lines += ["", title, *table(header, rows, left=2)]
    oriented = [row for row in r["trials"] if "orientation_deg" in row]
    if oriented:
        rows = []
        for which, label in (("L1_vs_D2", "L1 vs D2"), ("L2_vs_D2", "L2 vs D2")):
            for row in oriented:
                o = row["orientation_deg"]
                drift = o["drift_outside"]["rms"] if which == "L2_vs_D2" else 0.0
                rows.append([label, row["splice"], str(row["seed"]),
                             f"{o[which + '_full']['rms']:.3f}",
                             f"{o[which + '_segment']['rms']:.3f}", f"{drift:.3g}"])  # fmt: skip
        lines += [
            "",
            "Table 3. Orientation error, geodesic angle RMS (degrees)",
            *table(["", "splice", "trial", "whole", "segment", "drift out"], rows, left=2),
        ]
    lines.append("")
    for splice, mean in r["mean"].items():
        lines.append(
            f"outside the segment, L2 from L1 ({splice}): {mean['outside_rms_mm']:.4f} mm RMS"
        )
    prods = [row["production"] for row in r["trials"] if row["splice"] == next(iter(r["mean"]))]
    for i, pr in enumerate(prods, 1):
        if pr:
            lines.append(
                f"production, trial {i}: {pr['speedup']:.2f}x the demonstration, "
                f"cycle {pr['cycle_time_s']:.2f} s, "
                f"tracking {pr['tracking_rms_mm'] or 0:.3f} mm RMS, "
                f"binding {pr['binding'] or '-'}"
            )
    lines.append(f"wall time {r['wall_s']:.0f} s")
    return "\n".join(lines)
