"""What the operator hears back: a short tone for every voice command taken or refused,
and a few spoken words where a tone cannot carry the answer.

A person with both hands on an arm cannot look at a screen. The learning service says, in
its events on ``lap/<cell>/learning/event``, what became of each command: an event that names a
``command`` is that command taken (``state``, ``learned``, ``adapted``, ``accepted``, ...),
an event of kind ``rejected`` is a refusal, with the reason. For each, the speech service
publishes a :class:`~lap_common.bus.messages.Feedback` on ``lap/<cell>/speech/feedback``: the tone
(PCM, ready to play), what it means and the text of the event. ``lap speaker`` plays them
(or writes them as WAV files, headless); the speech recording logs every one.

Why tones, not words: they are the same in every language, 0.2 s long (a spoken phrase takes
a second, and would be heard by the recogniser if the speaker is near the microphone; two
tones are not a phrase of any pack), and they are made here, in microseconds, from numbers.
Taken: two rising tones (660, 880 Hz). Refused: two falling, lower tones (440, 330 Hz),
longer. A halt taken: three short high tones.

``feedback/`` is not under ``lap/<cell>/audio/*``: the recogniser listens there.

**Spoken answers.** Which skill is active, its version and the state cannot be told by a
tone: for ``status``, ``new-skill`` (the new skill's name) and ``reset`` (the version now
current), and for a refusal while idle (the state it was refused in), the tone is
followed by a few words from the pack's ``feedback`` templates, synthesised by espeak-ng
in the pack's voice (:func:`spoken_text`, :func:`speak`). Two defences keep a speaker beside the
microphone from making a command: the words are chosen to hold no command phrase (the
tests run every answer through the recogniser), and the recogniser ignores every command
but ``halt`` heard while an answer plays (``SpeechEngine.quiet``).
"""

from __future__ import annotations

import io
import shutil
import subprocess
import wave
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: Sample rate of the tones, Hz.
TONE_RATE_HZ = 16000
#: Loudness of the tones: peak amplitude as a fraction of full scale.
TONE_LEVEL = 0.3

#: The tones of each kind of feedback: (frequency Hz, duration s) in order.
TONES: dict[str, tuple[tuple[float, float], ...]] = {
    "taken": ((660.0, 0.09), (880.0, 0.11)),
    "refused": ((440.0, 0.14), (330.0, 0.2)),
    "halt": ((990.0, 0.06), (990.0, 0.06), (990.0, 0.06)),
}
#: Silence between two tones of one feedback, s.
GAP_S = 0.03


def tone(kind: str, rate_hz: int = TONE_RATE_HZ) -> NDArray[np.int16]:
    """The PCM (int16, mono) of a feedback ``kind`` (:data:`TONES`).

    Each tone has 5 ms raised-cosine ramps, so that it starts and ends without a click.
    """
    if kind not in TONES:
        raise ValueError(f"unknown feedback kind {kind!r}; one of {', '.join(TONES)}")
    parts: list[NDArray[np.float64]] = []
    ramp = int(0.005 * rate_hz)
    for i, (freq, dur) in enumerate(TONES[kind]):
        n = int(dur * rate_hz)
        t = np.arange(n) / rate_hz
        wave = np.sin(2 * np.pi * freq * t)
        env = np.ones(n)
        edge = 0.5 - 0.5 * np.cos(np.pi * np.arange(ramp) / ramp)
        env[:ramp], env[-ramp:] = edge, edge[::-1]
        parts.append(wave * env)
        if i < len(TONES[kind]) - 1:
            parts.append(np.zeros(int(GAP_S * rate_hz)))
    pcm = np.concatenate(parts) * TONE_LEVEL * 32767.0
    return pcm.astype(np.int16)


def kind_of(event_kind: str, command: str | None) -> str | None:
    """The feedback for a learning event, or None (an event that is no answer to a command)."""
    if command is None:
        return None
    if event_kind == "rejected":
        return "refused"
    if command in ("halt", "abort"):
        return "halt"
    return "taken"


#: Silence between the tone and the spoken words, s.
SPEECH_GAP_S = 0.08
#: The commands whose answer is spoken (besides every refusal).
SPOKEN_COMMANDS = ("status", "new-skill", "reset")


class SpeakError(RuntimeError):
    """espeak-ng is missing or failed (the feedback goes out as a tone only)."""


def _name(skill: str) -> str:
    """A skill name as words: ``skill-2`` → ``skill 2``."""
    return " ".join(skill.replace("-", " ").replace("_", " ").replace(".", " ").split())


def spoken_text(ev: Any, words: Any) -> str:
    """The words that answer the learning event ``ev`` (a ``LearningEvent``) in the pack's
    language (``words``: the pack's ``FeedbackWords``), or "" (a tone says it all)."""
    if words is None or ev.command is None:
        return ""
    state = words.states.get(ev.state, ev.state)
    if ev.kind == "rejected":
        # only while idle: during a run the next command (position!) must not wait for
        # words to end (commands heard while they play are ignored); the tone says no
        return str(words.refused.format(state=state)) if ev.state == "idle" else ""
    if ev.command not in SPOKEN_COMMANDS:
        return ""
    skill = ev.active or (ev.skill.skill if ev.skill is not None else None)
    if skill is None:
        return str(words.no_skill.format(state=state))
    if ev.skill is None or ev.skill.skill != skill:  # being taught: no version yet
        return str(words.teaching.format(skill=_name(skill), state=state))
    template = words.reset if ev.command == "reset" else words.status
    return str(template.format(skill=_name(skill), version=ev.skill.version, state=state))


def speak(text: str, voice: str, rate_hz: int = TONE_RATE_HZ, speed_wpm: int = 190
          ) -> NDArray[np.int16]:  # fmt: skip
    """``text`` spoken by espeak-ng in ``voice`` (e.g. ``ko``, ``en-us``), mono int16 at
    ``rate_hz``; :class:`SpeakError` if espeak-ng is missing or fails."""
    from scipy.signal import resample_poly

    exe = shutil.which("espeak-ng")
    if exe is None:
        raise SpeakError("espeak-ng is not installed (apt-get install espeak-ng)")
    proc = subprocess.run([exe, "-v", voice, "-s", str(speed_wpm), "--stdout", text],
                          capture_output=True, check=False, timeout=20)  # fmt: skip
    if proc.returncode != 0 or not proc.stdout:
        raise SpeakError(f"espeak-ng -v {voice} failed on {text!r}: "
                         f"{proc.stderr.decode(errors='replace').strip()}")  # fmt: skip
    with wave.open(io.BytesIO(proc.stdout), "rb") as w:
        rate = w.getframerate()
        pcm = np.frombuffer(w.readframes(w.getnframes()), dtype="<i2")
    if rate != rate_hz:
        g = int(np.gcd(rate, rate_hz))
        pcm = resample_poly(pcm.astype(np.float64), rate_hz // g, rate // g)
    return np.clip(np.round(pcm), -32768, 32767).astype(np.int16)


def answer(kind: str, speech: NDArray[np.int16] | None, rate_hz: int = TONE_RATE_HZ
           ) -> NDArray[np.int16]:  # fmt: skip
    """The tone of ``kind``, then (if given) the spoken words after a short gap."""
    t = tone(kind, rate_hz)
    if speech is None or not len(speech):
        return t
    return np.concatenate([t, np.zeros(int(SPEECH_GAP_S * rate_hz), np.int16), speech])
