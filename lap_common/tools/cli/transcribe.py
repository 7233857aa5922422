"""``lap transcribe FILE.wav [...] [--lang ko|en] [--json]``: the service's recogniser, offline.

JSON: ``{"<path>": [{"command", "phrase", "confidence", "t_start", "t_end"}, ...]}`` (an
empty list when a file holds no command). Every file is checked before the model loads
(once, for all files); a bad file is an error naming it.
"""

from __future__ import annotations

import argparse

from lap_common.tools.cli.common import CommandError, SubParsers, print_json


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "transcribe",
        help="voice commands in WAV files (offline, the speech service's recogniser)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("files", nargs="+", metavar="FILE.wav", help="mono 16-bit PCM WAV, 16-48 kHz")
    p.add_argument("--lang", default=None, help="language pack (default LAP_SPEECH_LANG or ko)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from services.speech.audio import AudioError, read_wav
    from services.speech.model import ModelError
    from services.speech.packs import PackError, chosen_language
    from services.speech.recognizer import engine_for

    lang = chosen_language(args.lang)
    try:
        audio = {path: read_wav(path) for path in args.files}
    except AudioError as exc:
        raise CommandError(str(exc)) from None
    try:
        engine = engine_for(lang)
    except (PackError, ModelError) as exc:
        raise CommandError(str(exc)) from None
    result = {
        path: [d.to_json() for d in engine.transcribe(a.pcm, a.sample_rate_hz)]
        for path, a in audio.items()
    }
    if args.json:
        print_json(result)
        return 0
    for path, dets in result.items():
        if not dets:
            print(f"{path}: no command")
        for d in dets:
            print(
                f"{path}: {d['t_start']:7.2f}-{d['t_end']:.2f} s  {d['command']:<12} "
                f"{d['phrase']!r}  confidence {d['confidence']:.2f}"
            )
    return 0
