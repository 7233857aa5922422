"""Bad audio gets a clear error naming the problem: reader and ``lap transcribe``."""

from __future__ import annotations

import re
import shutil
import struct
import subprocess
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


def _riff(path: Path, fmt: bytes, data: bytes, extra: bytes = b"") -> Path:
    riff = b"WAVE" + extra + b"fmt " + struct.pack("<I", len(fmt)) + fmt
    riff += b"data" + struct.pack("<I", len(data)) + data
    path.write_bytes(b"RIFF" + struct.pack("<I", len(riff)) + riff)
    return path


_GUID_TAIL = b"\x00\x00\x00\x00\x10\x00\x80\x00\x00\xaa\x00\x38\x9b\x71"


def _extensible(sub: int, bits: int = 16, valid: int = 16, tail: bytes = _GUID_TAIL) -> bytes:
    """A WAVE_FORMAT_EXTENSIBLE fmt chunk (40 bytes): mono, 16 kHz, sub-format ``sub``."""
    width = bits // 8
    base = struct.pack("<HHIIHH", 0xFFFE, 1, 16000, 16000 * width, width, bits)
    return base + struct.pack("<HHI", 22, valid, 0x4) + struct.pack("<H", sub) + tail


def test_wave_format_extensible_pcm_is_read(tmp_path: Path) -> None:
    """The container many recorders write (issue 15: it was refused, 'unknown format:
    65534'); sox, an independent reader, agrees on what it holds."""
    pcm = (np.sin(np.arange(4800) / 7) * 3000).astype(np.int16)
    path = _riff(tmp_path / "ext.wav", _extensible(1), pcm.astype("<i2").tobytes())
    audio = read_wav(path)
    assert audio.sample_rate_hz == 16000 and np.array_equal(audio.pcm, pcm)
    soxi = shutil.which("soxi")
    if soxi is not None:  # the set-up installs sox
        info = subprocess.run([soxi, str(path)], capture_output=True, text=True, check=True)
        assert re.search(r"Sample Rate\s*:\s*16000", info.stdout), info.stdout
        assert re.search(r"Channels\s*:\s*1\b", info.stdout), info.stdout
        assert "4800 samples" in info.stdout, info.stdout


def test_chunks_before_the_data_are_skipped_padding_included(tmp_path: Path) -> None:
    pcm = np.arange(-800, 800, dtype=np.int16)
    fmt = struct.pack("<HHIIHH", 1, 1, 16000, 32000, 2, 16)
    odd = b"LIST" + struct.pack("<I", 5) + b"INFOx" + b"\x00"  # 5 bytes, padded to 6
    path = _riff(tmp_path / "list.wav", fmt, pcm.astype("<i2").tobytes(), extra=odd)
    assert np.array_equal(read_wav(path).pcm, pcm)


@pytest.mark.parametrize(
    ("fmt", "message"),
    [
        (_extensible(3, bits=32, valid=32), "IEEE float samples, not PCM"),
        (_extensible(1, tail=b"\x01" * 14), "sub-format is not a WAVE format"),
        (_extensible(1, valid=12), "12 valid bits in 16-bit samples"),
        (_extensible(1)[:30], "an extensible fmt chunk of 30 bytes"),
        (struct.pack("<HHIIHH", 7, 1, 16000, 16000, 1, 8), "µ-law samples, not PCM"),
        (struct.pack("<HH", 1, 1), "its fmt chunk has 4 bytes"),
    ],
    ids=["float", "guid", "valid-bits", "short-extensible", "mu-law", "short-fmt"],
)
def test_other_wave_formats_are_refused_naming_them(
    tmp_path: Path, fmt: bytes, message: str
) -> None:
    path = _riff(tmp_path / "x.wav", fmt, bytes(3200))
    with pytest.raises(AudioError, match=message) as err:
        read_wav(path)
    assert str(path) in str(err.value) and "sox IN" in str(err.value)  # what to do about it
