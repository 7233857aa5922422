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
from typing import BinaryIO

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


#: WAVE format tags (the ``fmt `` chunk's first field) and what the errors call them.
PCM_TAG = 1
EXTENSIBLE_TAG = 0xFFFE
_TAG_NAMES = {3: "IEEE float", 6: "A-law", 7: "µ-law", 2: "ADPCM", 0x11: "IMA ADPCM", 0x55: "MP3"}
#: The KSDATAFORMAT_SUBTYPE GUID's tail: a WAVE_FORMAT_EXTENSIBLE sub-format is the
#: format tag in its first two bytes followed by these fourteen.
_GUID_TAIL = b"\x00\x00\x00\x00\x10\x00\x80\x00\x00\xaa\x00\x38\x9b\x71"


class _NotPcmError(Exception):
    """The file is not a RIFF/WAVE PCM file; the message says what it is instead."""


@dataclass(frozen=True)
class _Format:
    tag: int  # the PCM format tag once an extensible container is unwrapped
    channels: int
    rate: int
    bits: int


def _fmt(body: bytes) -> _Format:
    if len(body) < 16:
        raise _NotPcmError(f"its fmt chunk has {len(body)} bytes, a WAVE format needs 16")
    tag, channels, rate, _, _, bits = struct.unpack("<HHIIHH", body[:16])
    if tag == EXTENSIBLE_TAG:  # WAVE_FORMAT_EXTENSIBLE: the real format is the sub-format
        if len(body) < 40:
            raise _NotPcmError(f"an extensible fmt chunk of {len(body)} bytes (it needs 40)")
        valid_bits = struct.unpack("<H", body[18:20])[0]
        sub, tail = struct.unpack("<H", body[24:26])[0], body[26:40]
        if tail != _GUID_TAIL:
            raise _NotPcmError("an extensible WAV whose sub-format is not a WAVE format")
        if valid_bits not in (0, bits):  # 12 valid bits in 16-bit containers, etc.
            raise _NotPcmError(f"{valid_bits} valid bits in {bits}-bit samples")
        tag = sub
    return _Format(tag, channels, rate, bits)


def _chunks(f: BinaryIO) -> tuple[_Format, int]:
    """Walk the RIFF chunks up to ``data``: the format, and the data's declared size in
    bytes (``f`` left at the data's first byte)."""
    head = f.read(12)
    if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
        raise _NotPcmError("no RIFF/WAVE header")
    fmt: _Format | None = None
    while True:
        chunk = f.read(8)
        if len(chunk) < 8:
            raise _NotPcmError("no data chunk" if fmt is not None else "no fmt chunk")
        cid, size = chunk[:4], struct.unpack("<I", chunk[4:])[0]
        if cid == b"data":
            if fmt is None:
                raise _NotPcmError("the data chunk comes before the fmt chunk")
            return fmt, size
        if cid == b"fmt ":
            if size > 1 << 16:
                raise _NotPcmError(f"a fmt chunk of {size} bytes")
            fmt = _fmt(f.read(size))
            f.seek(size & 1, 1)  # chunks are padded to an even size
        else:  # LIST, fact, cue, ...: skipped
            f.seek(size + (size & 1), 1)


def read_wav(path: str | Path) -> Audio:
    """A mono 16-bit PCM WAV file, checked: rate, channels, sample width, length, truncation.

    The plain PCM format and the WAVE_FORMAT_EXTENSIBLE container (what many recorders
    and converters write) holding PCM are read; anything else is refused, naming it."""
    p = Path(path)
    what = str(p)
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise AudioError(f"{what}: {exc.strerror}") from None
    if size == 0:
        raise AudioError(f"{what}: empty file (0 bytes), not a WAV file")
    try:
        with p.open("rb") as f:
            fmt, nbytes = _chunks(f)
            if fmt.tag != PCM_TAG:
                name = _TAG_NAMES.get(fmt.tag, f"format {fmt.tag}")
                raise _NotPcmError(f"{name} samples, not PCM")
            if fmt.bits != 16:
                raise AudioError(f"{what}: {fmt.bits}-bit samples; LAP needs 16-bit PCM; {_FIX}")
            check_channels(fmt.channels, what)
            check_rate(fmt.rate, what)
            declared = nbytes // 2
            if declared / fmt.rate > MAX_WAV_S:
                raise AudioError(
                    f"{what}: {declared / fmt.rate:.0f} s long; at most {MAX_WAV_S:.0f} s"
                )
            data = f.read(2 * declared)
    except (_NotPcmError, struct.error) as exc:
        raise AudioError(f"{what}: not a readable PCM WAV file ({exc}); {_FIX}") from None
    except OSError as exc:
        raise AudioError(f"{what}: {exc.strerror or exc}") from None
    rate = fmt.rate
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
