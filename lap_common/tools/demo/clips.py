"""The voice commands the demo speaks: small WAV files shipped beside this script.

Regenerate them (espeak-ng, the language pack's first phrase per command)::

    python -m lap_common.tools.demo.clips [--lang ko]

They are synthesised once and shipped so that the demo needs no synthesiser.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.speech.audio import Audio, read_wav, write_wav

CLIP_DIR = Path(__file__).resolve().parent / "clips"
#: The commands the demo speaks.
COMMANDS = (
    "record",
    "new-skill",
    "stop-record",
    "status",
    "run",
    "impedance",
    "position",
    "accept",
    "produce",
)


def clip_path(command: str, lang: str = "ko") -> Path:
    return CLIP_DIR / f"{lang}-{command}.wav"


def load_clip(command: str, lang: str = "ko") -> Audio:
    """The shipped clip of ``command``; a clear error if it is missing."""
    path = clip_path(command, lang)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no clip for {command!r} in {lang!r}; "
            "run python -m lap_common.tools.demo.clips"
        )
    return read_wav(path)


def make_clips(lang: str = "ko", commands: tuple[str, ...] = COMMANDS) -> list[Path]:
    """Synthesise the clips of ``commands`` in ``lang`` (needs espeak-ng)."""
    from lap_common.bus.messages import VoiceCommand
    from lap_common.tools.speech import synth
    from services.speech.packs import load_pack

    pack = load_pack(lang)
    CLIP_DIR.mkdir(parents=True, exist_ok=True)
    out = []
    for command in commands:
        audio = synth.speak(pack.commands[VoiceCommand(command)][0], lang)
        path = clip_path(command, lang)
        write_wav(path, audio.pcm, audio.sample_rate_hz)
        out.append(path)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lap_common.tools.demo.clips", description=__doc__)
    p.add_argument("--lang", default="ko")
    p.add_argument("commands", nargs="*", help="only these (default: every one)")
    args = p.parse_args(argv)
    for path in make_clips(args.lang, tuple(args.commands) or COMMANDS):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
