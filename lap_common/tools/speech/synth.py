"""Test and benchmark audio: speech synthesised by espeak-ng, noise, silence.

Voice variants differ in voice, speed (words per minute) and pitch, so a phrase is
heard in several synthetic voices; noise is added at a given signal-to-noise ratio.
"""

from __future__ import annotations

import io
import shutil
import subprocess
import wave
from dataclasses import dataclass

import numpy as np

from services.speech.audio import Audio, Pcm, to_int16


class SynthError(RuntimeError):
    """espeak-ng is missing or failed."""


@dataclass(frozen=True)
class Variant:
    name: str
    voice: str  # espeak-ng voice, "+variant" appended to the language
    speed_wpm: int
    pitch: int  # 0..99


#: Voice variants used by the tests and the benchmark (espeak-ng voice variants m3/f1/f3).
VARIANTS: tuple[Variant, ...] = (
    Variant("default", "", 175, 50),
    Variant("slow-low", "+m3", 140, 30),
    Variant("fast-high", "+f3", 220, 70),
    Variant("female", "+f1", 170, 80),
)


def espeak_voice(language: str) -> str:
    return {"en": "en-us"}.get(language, language)


def have_espeak() -> bool:
    return shutil.which("espeak-ng") is not None


def synthesize(text: str, language: str, variant: Variant = VARIANTS[0]) -> Audio:
    """``text`` spoken by espeak-ng (mono 16-bit, 22050 Hz)."""
    exe = shutil.which("espeak-ng")
    if exe is None:
        raise SynthError("espeak-ng is not installed (apt-get install espeak-ng)")
    cmd = [
        exe,
        "-v",
        espeak_voice(language) + variant.voice,
        "-s",
        str(variant.speed_wpm),
        "-p",
        str(variant.pitch),
        "--stdout",
        text,
    ]
    proc = subprocess.run(cmd, capture_output=True, check=False, timeout=60)
    if proc.returncode != 0 or not proc.stdout:
        raise SynthError(f"espeak-ng failed on {text!r}: {proc.stderr.decode(errors='replace')}")
    with wave.open(io.BytesIO(proc.stdout), "rb") as w:
        pcm = np.frombuffer(w.readframes(w.getnframes()), dtype="<i2").astype(np.int16)
        return Audio(pcm, w.getframerate())


def silence(seconds: float, rate: int) -> Pcm:
    return np.zeros(round(seconds * rate), dtype=np.int16)


def pad(audio: Audio, before_s: float = 0.3, after_s: float = 0.6) -> Audio:
    r = audio.sample_rate_hz
    return Audio(np.concatenate([silence(before_s, r), audio.pcm, silence(after_s, r)]), r)


def noise(
    seconds: float, rate: int, level_dbfs: float = -30.0, *, seed: int = 0, kind: str = "white"
) -> Pcm:
    """White or pink (1/f) noise at an RMS level in dBFS."""
    rng = np.random.default_rng(seed)
    n = round(seconds * rate)
    x = rng.standard_normal(n)
    if kind == "pink":
        spec = np.fft.rfft(x)
        f = np.arange(len(spec), dtype=np.float64)
        f[0] = 1.0
        x = np.fft.irfft(spec / np.sqrt(f), n)
    elif kind == "babble":  # speech-shaped: band-limited, amplitude-modulated at syllable rate
        spec = np.fft.rfft(x)
        freqs = np.fft.rfftfreq(n, 1.0 / rate)
        spec[(freqs < 200) | (freqs > 3500)] = 0
        x = np.fft.irfft(spec, n) * (1.2 + np.sin(2 * np.pi * 4.0 * np.arange(n) / rate))
    x = x / (np.sqrt(np.mean(x * x)) + 1e-12) * 32768.0 * 10 ** (level_dbfs / 20)
    return to_int16(x)


def add_noise(audio: Audio, snr_db: float, *, seed: int = 0, kind: str = "white") -> Audio:
    """``audio`` plus noise at ``snr_db`` relative to the speech's RMS (voiced part)."""
    x = audio.pcm.astype(np.float64)
    voiced = x[np.abs(x) > 0.01 * 32768] if np.any(np.abs(x) > 0.01 * 32768) else x
    rms = float(np.sqrt(np.mean(voiced * voiced))) / 32768.0
    level = 20 * np.log10(max(rms, 1e-6)) - snr_db
    n = noise(audio.duration_s, audio.sample_rate_hz, level, seed=seed, kind=kind)
    return Audio(to_int16(x + n[: len(x)]), audio.sample_rate_hz)


def speak(text: str, language: str = "ko", variant: Variant = VARIANTS[0]) -> Audio:
    """``text`` synthesised with 0.3 s of silence before and 0.6 s after."""
    return pad(synthesize(text, language, variant))


def reverb(audio: Audio, rt60_s: float = 0.3, wet: float = 0.35, *, seed: int = 0) -> Audio:
    """``audio`` in a small room: convolved with exponentially decaying noise.

    ``rt60_s``: time for the tail to fall by 60 dB (s, > 0); ``wet``: share of the
    reverberant part, 0..1. Same length and rate as the input; RMS kept.
    """
    if not rt60_s > 0 or not 0.0 <= wet <= 1.0:
        raise ValueError(f"rt60_s must be > 0 and wet in 0..1, got {rt60_s}, {wet}")
    r = audio.sample_rate_hz
    n = max(1, round(rt60_s * r))
    t = np.arange(n) / r
    ir = np.random.default_rng(seed).standard_normal(n) * 10 ** (-3.0 * t / rt60_s)
    ir /= np.sqrt(np.sum(ir * ir)) + 1e-12
    x = audio.pcm.astype(np.float64)
    tail = np.fft.irfft(np.fft.rfft(x, len(x) + n) * np.fft.rfft(ir, len(x) + n))[: len(x)]
    y = (1.0 - wet) * x + wet * tail
    y *= np.sqrt(np.mean(x * x) / (np.mean(y * y) + 1e-12))
    return Audio(to_int16(y), r)


def add_speaker(audio: Audio, other: Audio, snr_db: float = 15.0) -> Audio:
    """``audio`` with a second speaker ``other`` (same rate) talking behind it at ``snr_db``
    below the speech's RMS (voiced parts), looped or cut to ``audio``'s length."""
    if other.sample_rate_hz != audio.sample_rate_hz:
        raise ValueError(f"rates differ: {audio.sample_rate_hz} Hz and {other.sample_rate_hz} Hz")
    if len(other.pcm) == 0:
        raise ValueError("the background speaker has no samples")

    def voiced_rms(x: np.ndarray) -> float:
        v = x[np.abs(x) > 0.01 * 32768]
        v = v if len(v) else x
        return float(np.sqrt(np.mean(v * v))) + 1e-9

    x = audio.pcm.astype(np.float64)
    o = np.resize(other.pcm.astype(np.float64), len(x))
    o *= voiced_rms(x) / voiced_rms(o) * 10 ** (-snr_db / 20)
    return Audio(to_int16(x + o), audio.sample_rate_hz)
