"""Spoken answers (issue 15): which skill, its version and the state, in the pack's
language, after the tone; never heard as a command by the recogniser itself (the words
hold no phrase, and commands but halt heard while an answer plays are ignored)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from lap_common.bus import messages as m
from lap_common.tools.speech import synth
from services.speech import feedback
from services.speech.audio import Audio
from services.speech.packs import LanguagePack, PackError, load_pack, load_pack_file
from services.speech.recognizer import Engine
from services.speech.service import QUIET_MARGIN_S, FeedbackTones, SpeechEngine

INFO = m.SkillInfo(skill="skill-2", version=3, duration_s=12.0, created_s=1.7e9)


def _event(kind: str, command: str | None, state: str = "idle", **kw: object) -> m.LearningEvent:
    return m.LearningEvent(kind=kind, command=command, state=state, stamp_s=1.7e9, **kw)  # type: ignore[arg-type]


def test_the_answers_in_each_language() -> None:
    ko, en = load_pack("ko").feedback, load_pack("en").feedback
    status = _event("status", "status", skill=INFO, active="skill-2")
    assert feedback.spoken_text(status, ko) == "skill 2, 버전 3, 대기 중 입니다"
    assert feedback.spoken_text(status, en) == "skill 2, version 3, waiting"
    teaching = _event("state", "new-skill", "recording", active="skill-3")  # not learned yet
    assert feedback.spoken_text(teaching, ko) == "skill 3, 시연 중 입니다"
    reset = _event("reset", "reset", skill=INFO.model_copy(update={"version": 1}),
                   active="skill-2")  # fmt: skip
    assert feedback.spoken_text(reset, en) == "skill 2, back to version 1"
    assert feedback.spoken_text(_event("status", "status"), ko) == "작업 없음, 대기 중 입니다"
    refused = _event("rejected", "position", message="position: not possible while idle")
    assert feedback.spoken_text(refused, ko) == "지금 불가, 대기 중 입니다"
    assert feedback.spoken_text(refused, en) == "not now, waiting"
    # during a run a refusal is a tone only: words would make the next command (position)
    # wait until they end
    running = _event("rejected", "run", "running", message="run: not possible while running")
    assert feedback.spoken_text(running, ko) == ""
    # a tone says it all: taken commands other than status / new-skill / reset
    assert feedback.spoken_text(_event("accepted", "accept", skill=INFO), ko) == ""
    assert feedback.spoken_text(_event("state", None), ko) == ""
    assert feedback.spoken_text(status, None) == ""  # a pack without feedback words


def test_a_pack_whose_answers_hold_a_phrase_is_refused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    raw = json.loads(load_pack("ko").model_dump_json())
    raw["feedback"]["states"]["running"] = "시험 시작 중"  # the phrase of run
    path = tmp_path / "ko.json"
    path.write_text(json.dumps(raw, ensure_ascii=False))
    with pytest.raises(PackError, match="holds the phrase '시험 시작' of run"):
        load_pack_file(path)
    raw["feedback"]["states"]["running"] = "실행"
    raw["feedback"]["status"] = "{skill} {nope}"
    path.write_text(json.dumps(raw, ensure_ascii=False))
    with pytest.raises(PackError, match=r"feedback\.status: a bad template"):
        load_pack_file(path)
    del raw["feedback"]["states"]["running"]
    with pytest.raises(ValueError, match="missing running"):
        LanguagePack.model_validate(raw)


def _answers(pack: LanguagePack) -> list[str]:
    """Every answer the pack can speak, for a few skill names and versions."""
    fb = pack.feedback
    assert fb is not None
    out = set()
    for state in fb.states.values():
        for skill in ("skill", "skill 2", "eight 1"):
            for v in (1, 2, 13):
                out.add(fb.status.format(skill=skill, version=v, state=state))
                out.add(fb.reset.format(skill=skill, version=v, state=state))
            out.add(fb.teaching.format(skill=skill, state=state))
        out.add(fb.no_skill.format(state=state))
        out.add(fb.refused.format(state=state))
    return sorted(out)


def test_no_spoken_answer_is_heard_as_a_command(engine: Engine) -> None:
    """A speaker beside the microphone: every answer, as the service speaks it, through
    the recogniser. (Measured when the words were chosen: with '... 중' the answers came
    out as 취소 해 in 7 of 79, '불가, 대기 상태' as 비상 정지.)"""
    answers = _answers(engine.pack)
    assert len(answers) > 60
    heard = {}
    for text in answers:
        pcm = feedback.speak(text, engine.pack.feedback.voice)  # type: ignore[union-attr]
        got = engine.transcribe(pcm, feedback.TONE_RATE_HZ)
        if got:
            heard[text] = [d.phrase for d in got]
    assert heard == {}


def test_commands_heard_while_an_answer_plays_are_ignored_but_halt(engine: Engine) -> None:
    """The second defence: the feedback sink tells the recogniser an answer plays; what
    it hears meanwhile is no command, except halt (a safety stop is never ignored)."""
    published: list[m.SpeechCommand] = []
    speech = SpeechEngine(engine, published.append)
    sent: list[m.Feedback] = []
    tones = FeedbackTones(sent.append, None, engine.pack.feedback, speech)
    tones.on_event(_event("status", "status", skill=INFO, active="skill-2"), "k")
    fb = sent[-1]
    assert fb.kind == "taken" and fb.spoken == "skill 2, 버전 3, 대기 중 입니다"
    pcm = fb.pcm.array
    tone = feedback.tone("taken")
    assert np.array_equal(pcm[: len(tone)], tone)  # the tone first, then the words
    played_s = len(pcm) / fb.sample_rate_hz
    assert 1.0 < played_s < 4.0  # short
    record, halt = synth.speak("녹화 시작"), synth.speak("비상 정지")
    rate = record.sample_rate_hz

    def say(audio: Audio, source: str) -> list[str]:
        step = rate // 20
        got = []
        t0 = time.time()
        for i in range(0, len(audio.pcm), step):
            got += speech.feed(source, audio.pcm[i : i + step], rate,
                               stamp_s=t0 + i / rate)  # fmt: skip
        return [d.command.value for d in got + speech.finish(source)]

    assert say(record, "mic") == []  # while it plays: ignored
    assert say(halt, "mic2") == ["halt"]  # halt never is
    while time.time() < fb.stamp_s + played_s + QUIET_MARGIN_S:  # it has played
        time.sleep(0.05)
    assert say(record, "mic3") == ["record"]  # after it: heard
    assert [c.command.value for c in published] == ["halt", "record"]
