"""The recogniser's decision rules as pure functions (fast, no model)."""

from __future__ import annotations

import numpy as np
import pytest

from services.speech.recognizer import (
    _Vad,
    foreground_lead_s,
    halt_head,
    phrase_prefixes,
    repeated_halt,
    trim_quiet_edges,
)


def _w(word: str, t0: float, t1: float) -> tuple[str, float, float, float]:
    return (word, 1.0, t0, t1)


def test_trim_quiet_edges_keeps_the_loud_middle() -> None:
    words = [_w("정지", 0.0, 0.3), _w("보정", 0.4, 0.7), _w("모드", 0.7, 1.0), _w("시작", 1.1, 1.4)]
    assert trim_quiet_edges(words, [-40.0, -20.0, -22.0, -36.0], 10.0) == words[1:3]
    # a quiet word inside stays (the exact-match rule then refuses the utterance)
    inner = [-20.0, -40.0, -21.0, -20.0]
    assert trim_quiet_edges(words, inner, 10.0) == words
    # one speaker: levels within a few dB, nothing cut
    assert trim_quiet_edges(words, [-24.0, -20.0, -23.0, -27.0], 10.0) == words
    assert trim_quiet_edges([], [], 10.0) == []
    with pytest.raises(ValueError, match="2 words but 1 levels"):
        trim_quiet_edges(words[:2], [-20.0], 10.0)
    with pytest.raises(ValueError, match="margin_db must be >= 0"):
        trim_quiet_edges(words, [-20.0] * 4, -1.0)


@pytest.mark.parametrize("rate", [16000, 22050, 48000])
def test_vad_word_levels(rate: int) -> None:
    vad = _Vad(rate, 9.0, -50.0)
    t = np.arange(rate) / rate
    loud = (0.5 * np.sin(2 * np.pi * 440 * t) * 32767).astype(np.int16)  # -9 dBFS
    quiet = (loud // 10).astype(np.int16)  # 20 dB below
    for piece in np.array_split(np.concatenate([quiet, loud]), 37):  # any chunking
        vad.voiced(piece)
    assert vad.level_db(0.1, 0.9) == pytest.approx(-29.0, abs=0.5)
    assert vad.level_db(1.1, 1.9) == pytest.approx(-9.0, abs=0.5)
    assert vad.level_db(5.0, 6.0) == -120.0  # not heard yet


def test_repeated_halt_word() -> None:
    halts = frozenset({"비상 정지", "정지 정지"})
    assert repeated_halt(["정지", "정지", "정지"], halts) == "정지 정지"
    assert repeated_halt(["정지", "정지"], halts) == "정지 정지"
    assert repeated_halt(["정지"], halts) is None  # once is not the phrase
    assert repeated_halt(["비상", "비상", "비상"], halts) is None  # not a repeated halt word
    assert repeated_halt(["정지", "녹화", "정지"], halts) is None
    assert repeated_halt(["멈춰", "멈춰", "멈춰"], frozenset({"멈춰 멈춰"})) == "멈춰 멈춰"
    assert repeated_halt(["halt", "halt", "halt"], frozenset({"halt halt"})) == "halt halt"


def test_a_stuttered_halt_phrase_is_halt() -> None:
    halts = frozenset({"비상 정지", "정지 정지"})
    # a halt phrase with one of its words again (measured: "비상 정지 정지" in white noise)
    assert repeated_halt(["비상", "정지", "정지"], halts) == "비상 정지"
    assert repeated_halt(["비상", "비상", "정지"], halts) == "비상 정지"
    assert repeated_halt(["정지", "비상", "정지"], halts) == "비상 정지"
    # only halt words, but no whole halt phrase in order
    assert repeated_halt(["정지", "비상"], halts) is None
    assert repeated_halt(["비상", "비상"], halts) is None
    # a halt phrase with another word is not halt: the exact-match rule refuses it
    assert repeated_halt(["비상", "정지", "녹화"], halts) is None
    assert repeated_halt(["보정", "비상", "정지"], halts) is None
    en = frozenset({"emergency stop", "stop stop"})
    assert repeated_halt(["emergency", "stop", "stop"], en) == "emergency stop"
    assert repeated_halt(["stop", "stop", "stop", "stop"], en) == "stop stop"


def test_halt_head() -> None:
    halts = frozenset({"비상 정지", "정지 정지"})

    def w(*pairs: tuple[str, float]) -> list[tuple[str, float, float, float]]:
        return [(t, c, 0.4 * i, 0.4 * i + 0.4) for i, (t, c) in enumerate(pairs)]

    # 정지 정지 / 비상 정지 with the second word heard as the background's (measured)
    assert halt_head(w(("정지", 1.0), ("처음부터", 1.0)), halts, 1.0) == "정지 정지"
    assert halt_head(w(("정지", 1.0), ("스킬", 0.3)), halts, 1.0) == "정지 정지"
    assert halt_head(w(("비상", 1.0), ("처음부터", 0.52)), halts, 1.0) == "비상 정지"
    assert halt_head(w(("정지", 0.83), ("처음부터", 1.0)), halts, 1.0) is None  # unsure
    assert halt_head(w(("정지", 0.83), ("처음부터", 1.0)), halts, 0.8) == "정지 정지"
    assert halt_head(w(("정지", 1.0)), halts, 1.0) is None  # a halt word alone
    # longer than the phrase ("정지선 앞에서 서요" → "정지 녹화 종료", measured)
    assert halt_head(w(("정지", 1.0), ("녹화", 1.0), ("종료", 1.0)), halts, 1.0) is None
    assert halt_head(w(("처음부터", 1.0), ("정지", 1.0)), halts, 1.0) is None  # not its head
    assert halt_head(w(("정지", 1.0)), frozenset({"정지"}), 1.0) is None  # one-word phrase
    assert halt_head([], halts, 1.0) is None
    assert halt_head(w(("emergency", 1.0), ("start", 1.0)), frozenset({"emergency stop"}),
                     1.0) == "emergency stop"  # fmt: skip


def test_phrase_prefixes() -> None:
    assert phrase_prefixes(["멈춰 멈춰", "녹화 시작", "녹화 종료", "취소 해"]) == {
        "멈춰",
        "녹화",
        "취소",
    }
    assert phrase_prefixes(["a b c", "a b"]) == {"a"}  # "a b" is a phrase itself
    assert phrase_prefixes([]) == frozenset()


def test_foreground_lead() -> None:
    # 10 ms frames from t = 1.0 s: quiet, then loud from frame 20 (1.2 s)
    frames = np.array([-60.0] * 20 + [-20.0] * 80)
    assert foreground_lead_s(frames, 0.01, 1.0, 1.7, -26.0) == pytest.approx(0.5)
    assert foreground_lead_s(frames, 0.01, 1.0, 1.2, -26.0) == 0.0  # starts with the word
    assert foreground_lead_s(frames, 0.01, 1.0, 1.1, -26.0) == 0.0  # loud only after it
    assert foreground_lead_s(frames, 0.01, 1.0, 1.7, -10.0) == 0.0  # nothing that loud
    assert foreground_lead_s(np.zeros(0), 0.01, 1.0, 1.7, -26.0) == 0.0
    with pytest.raises(ValueError, match="frame_s"):
        foreground_lead_s(frames, 0.0, 1.0, 1.7, -26.0)
