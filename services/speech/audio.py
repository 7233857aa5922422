"""Audio in: WAV files and stream chunks, validated; what the recogniser accepts.

The recogniser takes mono 16-bit PCM at any rate in [MIN_RATE_HZ, MAX_RATE_HZ] (16-48 kHz); Kaldi's
feature pipeline resamples it to the model's rate (a streaming windowed-sinc resampler:
Vosk sets ``allow_downsample``/``allow_upsample``), so a stream needs no resampling state
of its own. Anything else is refused with an error that names the problem and the fix.
"""

from __future__ import annotations

import struct
import wave
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lap_common.bus.runtime import RequestError

#: Below the model's 16 kHz, upsampled speech lacks the 4-8 kHz band the model uses:
#: measured at 8 kHz, "녹화 시작" (record) came out as "녹화 종료" (stop-record). Refused.
MIN_RATE_HZ = 16000
MAX_RATE_HZ = 48000
#: Longest WAV ``lap transcribe`` reads (a recording of a session, not a podcast).
MAX_WAV_S = 3600.0

Pcm = NDArray[np.int16]


class AudioError(RequestError):
    """Audio the recogniser cannot use; the message names the problem."""


@dataclass(frozen=True)
class Audio:
    pcm: Pcm  # mono int16
    sample_rate_hz: int

    @property
    def duration_s(self) -> float:
        return len(self.pcm) / self.sample_rate_hz


def check_rate(rate: int, what: str) -> None:
    if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        raise AudioError(
            f"{what}: sample rate {rate} Hz is outside {MIN_RATE_HZ}..{MAX_RATE_HZ} Hz "
            f"(the model needs speech sampled at 16 kHz or more; record at 16 kHz)"
        )


def check_channels(channels: int, what: str) -> None:
    if channels != 1:
        raise AudioError(
            f"{what}: {channels} channels; LAP needs mono audio (e.g. sox IN -c 1 OUT)"
        )


_FIX = "convert with: sox IN -b 16 -c 1 -r 16000 OUT.wav"


def read_wav(path: str | Path) -> Audio:
    """A mono 16-bit PCM WAV file, checked: rate, channels, sample width, length, truncation."""
    p = Path(path)
    what = str(p)
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise AudioError(f"{what}: {exc.strerror}") from None
    if size == 0:
        raise AudioError(f"{what}: empty file (0 bytes), not a WAV file")
    try:
        with wave.open(str(p), "rb") as w:
            channels, width, rate = w.getnchannels(), w.getsampwidth(), w.getframerate()
            declared = w.getnframes()
            if w.getcomptype() != "NONE":
                raise AudioError(f"{what}: compressed WAV ({w.getcompname()}); {_FIX}")
            if width != 2:
                raise AudioError(f"{what}: {8 * width}-bit samples; LAP needs 16-bit PCM; {_FIX}")
            check_channels(channels, what)
            check_rate(rate, what)
            if declared / rate > MAX_WAV_S:
                raise AudioError(f"{what}: {declared / rate:.0f} s long; at most {MAX_WAV_S:.0f} s")
            data = w.readframes(declared)
    except (wave.Error, EOFError, struct.error) as exc:
        # 8-bit/float/extensible formats end up here too: "unknown format: 3" etc.
        raise AudioError(f"{what}: not a readable PCM WAV file ({exc}); {_FIX}") from None
    except OSError as exc:
        raise AudioError(f"{what}: {exc.strerror or exc}") from None
    got = len(data) // 2
    if got < declared:
        raise AudioError(
            f"{what}: truncated: the header declares {declared} samples "
            f"({declared / rate:.3f} s), the file holds {got} ({got / rate:.3f} s)"
        )
    if got == 0:
        raise AudioError(f"{what}: the WAV file holds no audio (0 samples)")
    pcm = np.frombuffer(data[: 2 * got], dtype="<i2").astype(np.int16)
    return Audio(pcm, rate)


def write_wav(path: str | Path, pcm: Pcm, sample_rate_hz: int) -> None:
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sample_rate_hz)
        w.writeframes(np.asarray(pcm, dtype="<i2").tobytes())


def to_int16(x: NDArray[np.floating] | NDArray[np.integer]) -> Pcm:
    """Clip and round to int16."""
    return np.clip(np.rint(np.asarray(x, dtype=np.float64)), -32768, 32767).astype(np.int16)


def resample(pcm: Pcm, rate_in: int, rate_out: int) -> Pcm:
    """Whole-signal polyphase resampling (offline use: synthesis, benchmarks)."""
    if rate_in == rate_out:
        return pcm
    from math import gcd

    from scipy.signal import resample_poly

    g = gcd(rate_in, rate_out)
    return to_int16(resample_poly(pcm.astype(np.float64), rate_out // g, rate_in // g))
