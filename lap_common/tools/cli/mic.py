"""``lap mic [--name NAME] [--device D] [--rate HZ] [--wav FILE] [--list-devices]``.

Publishes audio chunks (mono int16, 50 ms) on ``lap/<cell>/audio/<name>`` for the speech service,
so the microphone can be on another machine. ``--wav FILE`` plays a WAV file instead,
paced in real time (``--fast``: as fast as possible), then exits.
"""

from __future__ import annotations

import argparse
import queue
import sys
import time

from lap_common.tools.cli.common import CommandError, SubParsers, open_client, print_json


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "mic",
        help="publish a microphone (or a WAV file) on lap/<cell>/audio/<name>",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--name", default="mic", help="source name: the key is lap/<cell>/audio/<name>")
    p.add_argument("--device", default=None, help="input device (name or index)")
    p.add_argument("--rate", type=int, default=16000, help="sample rate, Hz (16000-48000)")
    p.add_argument("--wav", default=None, help="publish this WAV file instead of the microphone")
    p.add_argument("--fast", action="store_true", help="with --wav: do not pace in real time")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    p.add_argument("--connect", default=None, help="Zenoh endpoint (default LAP_ZENOH_CONNECT)")
    p.add_argument("--list-devices", action="store_true", help="list input devices and exit")
    p.add_argument("--json", action="store_true", help="print a summary as JSON at the end")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:

    from lap_common.bus import keys
    from services.speech.audio import AudioError, check_rate, read_wav
    from services.speech.mic import (
        AudioPublisher,
        MicError,
        list_devices,
        open_input,
        stream_pcm,
    )

    if args.list_devices:
        try:
            print(list_devices())
        except MicError as exc:
            raise CommandError(str(exc)) from None
        return 0
    try:
        keys.audio(args.name)
        audio = read_wav(args.wav) if args.wav else None
        if audio is None:
            check_rate(args.rate, "--rate")
    except (ValueError, AudioError) as exc:
        raise CommandError(str(exc)) from None
    session = open_client(args.connect)
    sent = 0.0
    try:
        pub = AudioPublisher(session, args.name)
        if audio is not None:
            pcm = audio.pcm
            if args.seconds is not None:
                pcm = pcm[: int(args.seconds * audio.sample_rate_hz)]
            stream_pcm(pub, pcm, audio.sample_rate_hz, realtime=not args.fast)
            sent = len(pcm) / audio.sample_rate_hz
        else:
            q: queue.SimpleQueue[object] = queue.SimpleQueue()
            print(
                f"lap mic: publishing on {pub.key} at {args.rate} Hz; Ctrl-C stops", file=sys.stderr
            )
            t0 = time.monotonic()
            try:
                with open_input(q.put, device=args.device, rate=args.rate):
                    while args.seconds is None or time.monotonic() - t0 < args.seconds:
                        try:
                            block = q.get(timeout=0.2)
                        except queue.Empty:
                            continue
                        pub.put(block, args.rate)  # type: ignore[arg-type]
                        sent += len(block) / args.rate  # type: ignore[arg-type]
            except MicError as exc:
                raise CommandError(str(exc)) from None
            except KeyboardInterrupt:
                pass
        pub.undeclare()
    finally:
        session.close()  # type: ignore[no-untyped-call]
    if args.json:
        whole = keys.in_cell(keys.audio(args.name), keys.current_cell())  # the cell's key
        print_json({"key": whole, "chunks": pub.seq, "seconds": round(sent, 3)})
    return 0
