"""``lap speaker [--wav DIR] [--seconds S] [--count N] [--device D] [--connect ENDPOINT] [--json]``.

Plays what the operator hears back (``lap/<cell>/speech/feedback``: a tone for every command
taken or refused, made by the speech service, followed by a few spoken words for status,
new-skill, reset and refusals) on the sound device, and prints one line per feedback.
``--wav DIR`` writes each as ``DIR/<n>-<kind>-<command>.wav`` instead (headless
cells, tests). Stops after ``--seconds`` or ``--count`` feedbacks, or at Ctrl-C.
"""

from __future__ import annotations

import argparse
import queue
import re
import sys
import time
from pathlib import Path
from typing import Any

from lap_common.tools.cli.common import CommandError, SubParsers, open_client, print_json


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "speaker",
        help="play lap/<cell>/speech/feedback (tones and spoken answers to commands)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--wav", default=None, metavar="DIR", help="write WAV files instead of playing")
    p.add_argument("--device", default=None, help="output device (name or index)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    p.add_argument("--count", type=int, default=None, help="stop after this many feedbacks")
    p.add_argument("--connect", default=None, help="Zenoh endpoint (default LAP_ZENOH_CONNECT)")
    p.add_argument("--json", action="store_true", help="print a summary as JSON at the end")
    p.set_defaults(handler=run)


def _player(device: str | None) -> Any:
    """A function that plays (pcm, rate) on the output device (sounddevice, lazily)."""
    from services.speech.mic import MicError, _sounddevice

    try:
        sd = _sounddevice()
    except MicError as exc:
        raise CommandError(f"{exc} (or use --wav DIR)") from None
    dev: str | int | None = int(device) if device is not None and device.isdigit() else device

    def play(pcm: Any, rate: int) -> None:
        sd.play(pcm, samplerate=rate, device=dev, blocking=True)

    return play


def run(args: argparse.Namespace) -> int:
    import zenoh

    from lap_common.bus import keys
    from lap_common.bus import messages as m

    if args.count is not None and args.count < 1:
        raise CommandError(f"--count {args.count}: at least 1")
    if args.seconds is not None and not args.seconds > 0:
        raise CommandError(f"--seconds {args.seconds}: must be > 0")
    out = Path(args.wav) if args.wav else None
    if out is not None:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CommandError(f"{out}: cannot write ({exc.strerror})") from None
    play = None if out is not None else _player(args.device)
    session = open_client(args.connect)
    q: queue.SimpleQueue[m.Feedback] = queue.SimpleQueue()
    bad = 0

    def on_sample(sample: zenoh.Sample) -> None:
        nonlocal bad
        try:
            q.put(m.decode(m.Feedback, sample.payload.to_bytes()))
        except ValueError:
            bad += 1  # not a Feedback: dropped (counted in the summary)

    heard: list[dict[str, Any]] = []
    deadline = None if args.seconds is None else time.monotonic() + args.seconds
    try:
        sub = session.declare_subscriber(keys.SPEECH_FEEDBACK, on_sample)
        print(f"lap speaker: listening on {keys.SPEECH_FEEDBACK}", file=sys.stderr, flush=True)
        try:
            while deadline is None or time.monotonic() < deadline:
                if args.count is not None and len(heard) >= args.count:
                    break
                try:
                    fb = q.get(timeout=0.1)
                except queue.Empty:
                    continue
                pcm = fb.pcm.array
                if out is not None:
                    from services.speech.audio import write_wav

                    name = re.sub(r"[^A-Za-z0-9_.-]", "_", fb.command)
                    write_wav(out / f"{len(heard) + 1:04d}-{fb.kind}-{name}.wav", pcm,
                              fb.sample_rate_hz)  # fmt: skip
                elif play is not None:
                    play(pcm, fb.sample_rate_hz)
                heard.append({"kind": fb.kind, "command": fb.command, "text": fb.text,
                              "spoken": fb.spoken})  # fmt: skip
                if not args.json:
                    said = f"  (said: {fb.spoken})" if fb.spoken else ""
                    print(f"{fb.kind:8} {fb.text}{said}", flush=True)
        finally:
            sub.undeclare()  # type: ignore[no-untyped-call]
    except KeyboardInterrupt:
        pass
    finally:
        session.close()  # type: ignore[no-untyped-call]
    if args.json:
        print_json({"feedback": heard, "dropped": bad})
    return 0
