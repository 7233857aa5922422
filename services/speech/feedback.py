"""What the operator hears back: a short tone for every voice command taken or refused.

A person with both hands on an arm cannot look at a screen. The learning service says, in
its events on ``lap/learning/event``, what became of each command: an event that names a
``command`` is that command taken (``state``, ``learned``, ``adapted``, ``accepted``, ...),
an event of kind ``rejected`` is a refusal, with the reason. For each, the speech service
publishes a :class:`~lap_common.bus.messages.Feedback` on ``lap/speech/feedback``: the tone
(PCM, ready to play), what it means and the text of the event. ``lap speaker`` plays them
(or writes them as WAV files, headless); the speech recording logs every one.

Why tones, not words: they are the same in every language, 0.2 s long (a spoken phrase takes
a second, and would be heard by the recogniser if the speaker is near the microphone; two
tones are not a phrase of any pack), and they are made here, in microseconds, from numbers.
Taken: two rising tones (660, 880 Hz). Refused: two falling, lower tones (440, 330 Hz),
longer. A halt taken: three short high tones.

``feedback/`` is not under ``lap/audio/*``: the recogniser listens there.
"""

from __future__ import annotations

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
