"""Bad audio gets a clear error naming the problem: reader and ``lap transcribe``."""

from __future__ import annotations

import struct
import wave
from pathlib import Path

import numpy as np
import pytest

from lap_common.tools.cli import main
from services.speech.audio import AudioError, read_wav, write_wav


def _wav(
    path: Path, *, channels: int = 1, width: int = 2, rate: int = 16000, n: int = 1600
) -> Path:
    with wave.open(str(path), "wb") as w:
        w.setnchannels(channels)
        w.setsampwidth(width)
        w.setframerate(rate)
        w.writeframes(bytes(n * channels * width))
    return path


def _float_wav(path: Path) -> Path:
    data = np.zeros(1600, dtype="<f4").tobytes()
    fmt = struct.pack("<HHIIHH", 3, 1, 16000, 64000, 4, 32)
    riff = b"WAVE" + b"fmt " + struct.pack("<I", len(fmt)) + fmt
    riff += b"data" + struct.pack("<I", len(data)) + data
    path.write_bytes(b"RIFF" + struct.pack("<I", len(riff)) + riff)
    return path


def _cases(tmp: Path) -> dict[str, tuple[Path, str]]:
    good = _wav(tmp / "good.wav")
    trunc = tmp / "truncated.wav"
    trunc.write_bytes(good.read_bytes()[:1000])
    empty = tmp / "empty.wav"
    empty.write_bytes(b"")
    garbage = tmp / "garbage.wav"
    garbage.write_bytes(b"this is not a RIFF file at all" * 10)
    return {
        "stereo": (_wav(tmp / "stereo.wav", channels=2), "2 channels; LAP needs mono"),
        "8-bit": (_wav(tmp / "8bit.wav", width=1), "8-bit samples; LAP needs 16-bit PCM"),
        "32-bit": (_wav(tmp / "32bit.wav", width=4), "32-bit samples"),
        "float": (_float_wav(tmp / "float.wav"), "not a readable PCM WAV file"),
        "low rate": (_wav(tmp / "8k.wav", rate=8000), "sample rate 8000 Hz is outside"),
        "high rate": (_wav(tmp / "96k.wav", rate=96000), "sample rate 96000 Hz is outside"),
        "truncated": (trunc, "truncated: the header declares 1600 samples"),
        "empty file": (empty, "empty file"),
        "no samples": (_wav(tmp / "nosamples.wav", n=0), "holds no audio"),
        "garbage": (garbage, "not a readable PCM WAV file"),
        "missing": (tmp / "missing.wav", "No such file"),
    }


def test_bad_wav_files_are_refused_with_the_reason(tmp_path: Path) -> None:
    for name, (path, message) in _cases(tmp_path).items():
        with pytest.raises(AudioError, match=message):
            read_wav(path)
        assert name


def test_good_wav_round_trip(tmp_path: Path) -> None:
    pcm = (np.sin(np.arange(8000) / 10) * 1000).astype(np.int16)
    write_wav(tmp_path / "a.wav", pcm, 22050)
    a = read_wav(tmp_path / "a.wav")
    assert a.sample_rate_hz == 22050 and np.array_equal(a.pcm, pcm)


def test_lap_transcribe_bad_files_exit_1_naming_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for path, message in _cases(tmp_path).values():
        assert main(["transcribe", str(tmp_path / "good.wav"), str(path), "--json"]) == 1
        out = capsys.readouterr()
        assert out.out == ""
        assert out.err.startswith("lap transcribe: error: ") and str(path) in out.err
        assert message.split(";")[0] in out.err
        assert out.err.count("\n") == 1
