"""The second opinion against false commands (a garbage-loop grammar decoder beside the
command grammar), the distractor sets and the bench's audio conditions: real Korean model,
real espeak-ng audio."""

from __future__ import annotations

import numpy as np
import pytest

from lap_common.bus.messages import VoiceCommand
from lap_common.tools.speech import synth
from lap_common.tools.speech.corpus import DISTRACTOR_SETS, distractors, read_sentences
from services.speech.audio import Audio
from services.speech.recognizer import Detection, Engine, Settings, second_opinion_agrees


def _det(phrase: str, t0: float, t1: float) -> Detection:
    return Detection(VoiceCommand.STOP_RECORD, phrase, 1.0, t0, t1)


def test_agreement_rule() -> None:
    det = _det("녹화 종료", 1.0, 2.0)
    assert second_opinion_agrees(det, [("녹화", 1.0, 1.0, 1.5), ("뇨", 0.5, 1.5, 2.0)])
    assert second_opinion_agrees(det, [("종료", 0.4, 2.2, 2.5)])  # within the 0.3 s slack
    assert not second_opinion_agrees(det, [("종료", 1.0, 2.4, 2.9)])  # after it
    assert not second_opinion_agrees(det, [("닿", 1.0, 1.0, 1.4), ("욨", 1.0, 1.4, 2.0)])
    assert not second_opinion_agrees(det, [])
    with pytest.raises(ValueError, match="slack_s must be >= 0"):
        second_opinion_agrees(det, [], slack_s=-0.1)


# Non-command sentences that the command grammar alone took for a command (measured with
# Settings(second_opinion=False, max_lead_s=None), docs/speech.md): (text, espeak-ng
# variant). The first one is refused by the default too now: speech before the phrase.
FORCED_ONTO_A_PHRASE = [
    ("파란 불이 깜빡이고 있어요", synth.Variant("m3", "+m3", 130, 40)),
    ("이 부품은 너무 무거워요", synth.Variant("f2", "+f2", 190, 70)),
]


@pytest.mark.parametrize(("text", "variant"), FORCED_ONTO_A_PHRASE)
def test_second_opinion_refuses_speech_forced_onto_a_phrase(
    engine: Engine, text: str, variant: synth.Variant
) -> None:
    a = synth.speak(text, "ko", variant)
    alone = engine.with_settings(Settings(max_lead_s=None))
    assert [d.command for d in alone.transcribe(a.pcm, a.sample_rate_hz)] == [
        VoiceCommand.STOP_RECORD
    ]  # the first decoder alone
    checked = engine.with_settings(Settings(second_opinion=True, max_lead_s=None))
    s = checked.stream(a.sample_rate_hz)
    assert s.feed(a.pcm) + s.flush() == []
    assert any(u.reason.startswith("second opinion heard") for u in s.utterances)


def test_halt_does_not_wait_for_the_second_opinion(engine: Engine) -> None:
    a = synth.speak("비상 정지")
    s = engine.with_settings(Settings(second_opinion=True)).stream(a.sample_rate_hz)
    assert s.check is not None
    dets: list[Detection] = []
    for i in range(0, len(a.pcm), 1102):  # 50 ms chunks, as from a microphone
        dets = s.feed(a.pcm[i : i + 1102])
        if dets:
            break
    assert [d.command for d in dets] == [VoiceCommand.HALT]
    assert s._check_stale  # its final result is left for the next chunk
    b = synth.speak("위치 모드")
    assert [d.command for d in s.feed(b.pcm) + s.flush()] == [VoiceCommand.POSITION]
    assert not s._check_stale


def test_distractor_sets() -> None:
    n = 0
    for name in DISTRACTOR_SETS:
        lang, sentences = distractors(name)
        assert lang in ("ko", "en")
        n += len(sentences)
    assert n * 3 >= 300  # three voices each in the full bench
    _, shared = distractors("ko-shared")
    assert "녹색 불이 켜졌어요" in shared
    with pytest.raises(KeyError, match="no distractor set 'xx'"):
        distractors("xx")


def test_sentence_files_are_checked(tmp_path) -> None:  # type: ignore[no-untyped-def]
    f = tmp_path / "s.txt"
    f.write_text("# only a comment\n\n", encoding="utf-8")
    with pytest.raises(ValueError, match="no sentences"):
        read_sentences(f)
    f.write_text("a b\n a  b \n", encoding="utf-8")
    with pytest.raises(ValueError, match="listed twice"):
        read_sentences(f)


def test_reverb_and_second_speaker() -> None:
    a = synth.speak("비상 정지")
    r = synth.reverb(a, 0.3, 0.35, seed=1)
    assert len(r.pcm) == len(a.pcm) and r.sample_rate_hz == a.sample_rate_hz
    assert not np.array_equal(r.pcm, a.pcm)
    rms = lambda x: float(np.sqrt(np.mean(x.astype(np.float64) ** 2)))  # noqa: E731
    assert abs(rms(r.pcm) / rms(a.pcm) - 1.0) < 0.05
    b = synth.speak("점심은 뭐 먹을까요", "ko", synth.VARIANTS[1])
    m = synth.add_speaker(a, b, 15.0)
    diff = m.pcm.astype(np.float64) - a.pcm
    assert 12.0 < 20 * np.log10(rms(a.pcm) / rms(diff)) < 25.0
    with pytest.raises(ValueError, match="rt60_s must be > 0"):
        synth.reverb(a, 0.0)
    with pytest.raises(ValueError, match="rates differ"):
        synth.add_speaker(a, Audio(b.pcm, 16000))
    with pytest.raises(ValueError, match="no samples"):
        synth.add_speaker(a, Audio(np.zeros(0, np.int16), a.sample_rate_hz))


def test_a_command_over_a_second_speaker(engine: Engine) -> None:
    """The foreground rule: the bench's second speaker (15 dB below, talking throughout) is
    decoded as extra command words around the phrase; they are dropped as quieter."""
    from lap_common.tools.bench.speech import BACKGROUND, COMMAND_VARIANTS, _speech

    other = _speech(BACKGROUND, "ko", COMMAND_VARIANTS[1])
    a = synth.add_speaker(_speech("위치 모드", "ko", COMMAND_VARIANTS[3]), other, 15.0)
    s = engine.stream(a.sample_rate_hz)
    assert [d.command for d in s.feed(a.pcm) + s.flush()] == [VoiceCommand.POSITION]
    (u,) = s.utterances
    assert len(u.words) > 2  # heard more than the phrase: the quiet words were dropped
