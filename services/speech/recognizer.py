"""The command recogniser: a grammar-restricted Vosk ``KaldiRecognizer`` plus the defence
against false commands. The service, ``lap transcribe`` and ``lap bench speech`` all use it.

A grammar forces any speech onto grammar words, so non-command speech would come out as
command words. The defence (measured in docs/speech.md, ``lap bench speech``):

0. **foreground rule** (:func:`trim_quiet_edges`): words at either end more than
   ``foreground_margin_db`` quieter than the loudest are dropped first (a second speaker
   behind the operator); an utterance of nothing but halt words that holds a halt phrase
   is halt ("비상 정지 정지", :func:`repeated_halt`), and so is one as long as a halt phrase
   that opens with its first word at full confidence ("정지 처음부터", :func:`halt_head`);
1. the grammar holds the model's out-of-vocabulary word (``[unk]`` / ``<UNK>``) and the
   pack's filler words next to the phrases, so other speech has somewhere else to go;
2. **whole-utterance exact match**: an utterance is a command only if everything said is
   exactly one phrase of the pack (Vosk's grammar is a bigram model over the phrases,
   so word salad such as "위치 모드 수정 모드" decodes too, and is refused);
3. every word of the phrase has a confidence of at least the pack's ``min_confidence``;
4. a phrase word drawn out over more than ``max_s_per_syllable`` per syllable is refused;
4b. **speech before the phrase** (:func:`foreground_lead_s`): a command other than halt
   is refused when speech as loud as the phrase began more than ``max_lead_s`` before the
   decoder's first word (a sentence whose end was forced onto a phrase);
5. **second opinion** (:func:`second_opinion_agrees`): a second grammar decoder, fed the same
   audio, holds the phrases and the pack's ``garbage`` words (one-syllable words: a syllable
   loop that can spell any Korean speech); a command other than ``halt`` needs a word of its
   phrase in that decoder's transcript of the same time. ``halt`` is the exception: a
   safety stop is biased toward acting, so it fires on the first decoder alone and does not
   wait for the second.

Endpointing, tuned for short commands: an energy voice-activity detector with an adaptive
noise floor ends an utterance after ``endpoint_silence_s`` of trailing silence (Vosk 0.3.45
has no API to shorten its own 0.5 s rule; its endpoint remains the fallback, e.g. in
noise); when the partial result is a halt phrase, after ``halt_endpoint_silence_s`` (the
final result then goes through every rule). With ``Settings.early_halt`` (off: measured,
docs/speech.md) ``halt`` fires from the partial result once it equals a halt phrase for
``early_steps`` consecutive steps.
"""

from __future__ import annotations

import json
import logging
import re
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lap_common.bus.messages import VoiceCommand
from services.speech.audio import Pcm, check_rate
from services.speech.model import (
    ModelInfo,
    check_vocabulary,
    load_model,
    resolve_model,
    unknown_word,
)
from services.speech.packs import LanguagePack, normalise

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Settings:
    """How utterances are turned into commands (the defaults are the measured choice)."""

    #: Lowest per-word confidence; None: the pack's ``min_confidence``.
    min_confidence: float | None = None
    #: The whole utterance must be exactly one phrase (else: a phrase anywhere in it).
    exact_match: bool = True
    #: Put the model's out-of-vocabulary word into the grammar.
    unknown_word: bool = True
    #: ... this many times (its weight against the phrases in the grammar's bigram model).
    unknown_weight: int = 1
    #: Put the pack's filler words into the grammar.
    fillers: bool = False
    #: Each phrase enters the grammar this many times: Vosk estimates a bigram model from
    #: the grammar's entries, so this weighs the phrases against the fillers.
    phrase_weight: int = 1
    #: Use only the first ``max_fillers`` of the pack's fillers (None: all).
    max_fillers: int | None = None
    #: A phrase word drawn out over more than this per syllable was not said as that word
    #: (non-command speech forced onto a phrase stretches it); None: no check.
    max_s_per_syllable: float | None = 0.45
    #: A command other than halt is refused when the utterance had speech of the phrase's
    #: own loudness (within ``lead_margin_db`` of its loudest word) more than this long, s,
    #: before the decoder's first word: something else was said first, and the decoder put
    #: it to silence (non-command sentences forced onto "녹화 종료" had 0.4-0.6 s of it;
    #: commands at most 0.15 s outside a second speaker; measured, docs/speech.md). None: no
    #: such check.
    max_lead_s: float | None = 0.3
    lead_margin_db: float = 6.0
    #: Check every non-halt command with the second opinion (the pack's ``garbage`` words).
    #: Off by default: it refuses real commands too (the bench: 174 -> 152 of 250 heard;
    #: two of the demo's seven clips), more than the false ones it saves (4 -> 1 of 323).
    second_opinion: bool = False
    #: ... a phrase word heard by it must overlap the command's time within this, s.
    second_opinion_slack_s: float = 0.3
    #: Fire halt from partial results.
    early_halt: bool = False
    early_steps: int = 2
    #: ... and only after this much trailing silence, s (0: while still speaking).
    early_silence_s: float = 0.1
    #: Trailing silence that ends an utterance, s.
    endpoint_silence_s: float = 0.2
    #: ... where "silence" is also speech this many dB below the utterance's loudest 10 ms
    #: frame so far: a second speaker behind the operator, or steady noise the VAD's floor
    #: has not caught up with, does not hold the utterance open (a command over either
    #: waits for the end of the input: ~1 s in the bench). Opt-in: at 20 dB it brings the
    #: bench's audio-time p50 from 0.72 s to 0.15-0.19 s but cuts sentences into pieces
    #: that match a phrase (false commands 1 -> 4 on the tune half; docs/speech.md).
    #: None: only the VAD's silence ends an utterance.
    endpoint_margin_db: float | None = None
    #: ... or this much, s, when the partial result is a halt phrase then: the final result
    #: is taken earlier and checked by every rule as any other (a partial result is only
    #: the cue to end the utterance, it never fires a command). None: no such shortcut.
    #: Measured: halt's audio-time latency p95 247 -> 147 ms clean, no false halt in 479
    #: non-command utterances, halts 33 -> 34 / 36 -> 37 of 50 (docs/speech.md).
    halt_endpoint_silence_s: float | None = 0.1
    #: ... where "silence" is also speech this many dB below the utterance's loudest frame
    #: so far (a second speaker behind the operator, noise the VAD's floor has not caught up
    #: with): a halt over someone who keeps talking is ended soon after the operator stops,
    #: not when the other person pauses (measured, docs/speech.md, sixth round: over a
    #: colleague talking 5 s on, halt p50 1.9 -> 0.26 s, p95 2.7 -> 0.75 s). None: the same
    #: silence as the endpoint's.
    halt_endpoint_margin_db: float | None = 20.0
    #: ... with the VAD still hearing speech (a cut: the other person talks on), the
    #: operator must have been that quiet this long, s (0.1 s, as in silence, cut sentences
    #: whose partial result passed a halt phrase into pieces that matched phrases).
    halt_cut_silence_s: float = 0.25
    #: ... and then the cue is a partial result that starts with a halt phrase's first word
    #: (the other person's words after it are taken off the final result by the foreground
    #: rule); False: one that starts with a whole halt phrase.
    halt_cue_head: bool = True
    #: After a cut (the halt cue's, or one by ``endpoint_margin_db``), an utterance that
    #: goes on without a pause is a continuation: its speech before the phrase counts from
    #: where the cut utterance's speech began (``max_lead_s``), so it gives no command but a
    #: whole halt phrase (without it, the pieces of cut sentences matched phrases: false
    #: commands 3 -> 5 and 4 -> 5, docs/speech.md).
    continuation_lead: bool = True
    #: ... but up to this much, s, while the partial result is the start of a phrase and
    #: not a whole one ("멈춰" of "멈춰 멈춰", "녹화" of "녹화 시작"): the weak end of a word
    #: in noise reads as silence to the VAD, and "멈춰 멈춰" was cut into two utterances
    #: that are no command (measured, docs/speech.md). None: no such wait.
    prefix_endpoint_silence_s: float | None = None
    #: Audio is fed to Vosk in steps of this length, s.
    step_s: float = 0.05
    #: Longest audio fed to one Vosk decoder, s: then LAP calls ``FinalResult()``, the only
    #: Vosk 0.3.45 call that frees the decoder and the feature pipeline. Vosk keeps every
    #: feature frame since the last ``FinalResult()`` (its own endpoint, ``Result()``, keeps
    #: them, for up to 10 min), measured +67 KB per second of audio per stream: 40 MB per
    #: stream after 10 min of silence or noise. The cut waits for a pause (no utterance in
    #: progress) ...
    max_segment_s: float = 10.0
    #: ... unless the utterance itself has lasted this long, s: no command takes that long
    #: (a phrase is 2-9 syllables of at most ``max_s_per_syllable``, ended by
    #: ``endpoint_silence_s`` of silence), so cutting it loses no command, and it bounds the
    #: decoder's lattice of speech that never pauses.
    max_utterance_s: float = 10.0
    #: Foreground speaker: words at either end of an utterance whose level is this many dB
    #: below the utterance's loudest word are dropped before the exact-match rule (a second
    #: person talking behind the operator, 15 dB quieter in the bench, is decoded as extra
    #: command words around the phrase); None: keep every word. Measured in docs/speech.md.
    foreground_margin_db: float | None = 10.0
    #: An utterance of nothing but halt words that holds a halt phrase is halt ("정지 정지
    #: 정지", "비상 정지 정지"; :func:`repeated_halt`).
    repeated_halt: bool = True
    #: An utterance as long as a halt phrase whose first word is that phrase's, heard with
    #: at least this confidence, is halt, whatever its other word was heard as ("정지
    #: 처음부터": 정지 정지 over a second speaker; :func:`halt_head`), unless speech began
    #: more than ``max_lead_s`` before it; None: no such rule.
    halt_head_confidence: float | None = 1.0
    #: The VAD's noise floor starts at the stream's first 10 ms frame (else at -70 dBFS,
    #: from where it rises in ~5 s: a stream that starts in steady noise had no endpoint
    #: for its first seconds, and a command waited for the end of the input).
    vad_floor_from_first_frame: bool = False
    #: Energy VAD: a frame is speech when this many dB above the noise floor ...
    vad_margin_db: float = 9.0
    #: ... and above this absolute level, dBFS.
    vad_min_dbfs: float = -50.0


@dataclass(frozen=True)
class Detection:
    """A recognised command; times are seconds in the stream's audio."""

    command: VoiceCommand
    phrase: str
    confidence: float
    t_start: float
    t_end: float
    early: bool = False

    def to_json(self) -> dict[str, Any]:
        """The ``lap transcribe --json`` entry."""
        return {
            "command": self.command.value,
            "phrase": self.phrase,
            "confidence": round(self.confidence, 4),
            "t_start": round(self.t_start, 3),
            "t_end": round(self.t_end, 3),
        }


@dataclass(frozen=True)
class Utterance:
    """One final Vosk result and what became of it (for logs and the benchmark)."""

    text: str
    words: tuple[tuple[str, float, float, float], ...]  # word, conf, start, end
    detection: Detection | None
    reason: str  # "command", "early halt confirmed", or why it was refused


class Engine:
    """A model and a language pack: the grammar, and streams that recognise commands."""

    def __init__(
        self,
        pack: LanguagePack,
        *,
        info: ModelInfo | None = None,
        settings: Settings | None = None,
        model: Any = None,
    ):
        self.pack = pack
        self.info = info if info is not None else resolve_model(pack)
        self.model = model if model is not None else load_model(self.info, pack.words)
        check_vocabulary(self.model, pack, self.info)
        self.settings = settings or Settings()
        self.unknown = unknown_word(self.model)
        entries = list(pack.phrase_to_command) * max(1, self.settings.phrase_weight)
        if self.settings.fillers:
            entries += pack.fillers[: self.settings.max_fillers]
        if self.settings.unknown_word and self.unknown is not None:
            entries += [self.unknown] * max(1, self.settings.unknown_weight)
        self.grammar = json.dumps(entries, ensure_ascii=False)
        self.min_confidence = (
            pack.min_confidence
            if self.settings.min_confidence is None
            else self.settings.min_confidence
        )
        self.halt_phrases = frozenset(pack.commands[VoiceCommand.HALT])
        #: The starts of phrases that are no phrase themselves ("멈춰", "녹화"): words that
        #: the endpoint waits after (Settings.prefix_endpoint_silence_s).
        self.phrase_prefixes = phrase_prefixes(pack.phrase_to_command)
        #: ... of the halt phrases ("정지", "비상"): a cut piece that is one is carried into
        #: the utterance that continues it (CommandStream).
        self.halt_prefixes = phrase_prefixes(self.halt_phrases)
        #: The second opinion's grammar (None: off, or the pack has no garbage words).
        self.check_grammar: str | None = None
        if self.settings.second_opinion and pack.garbage:
            check = list(pack.phrase_to_command) * pack.garbage_phrase_weight + pack.garbage
            self.check_grammar = json.dumps(check, ensure_ascii=False)

    def with_settings(self, settings: Settings) -> Engine:
        """The same model and pack with other settings (the benchmark's defence study)."""
        return Engine(self.pack, info=self.info, settings=settings, model=self.model)

    def stream(self, sample_rate_hz: int) -> CommandStream:
        return CommandStream(self, sample_rate_hz)

    def transcribe(self, pcm: Pcm, sample_rate_hz: int) -> list[Detection]:
        """All commands in a whole recording (what ``lap transcribe`` does per file)."""
        s = self.stream(sample_rate_hz)
        return s.feed(pcm) + s.flush()

    def decide(
        self,
        words: list[tuple[str, float, float, float]],
        levels_db: list[float] | None = None,
        lead_s: float | None = None,
    ) -> tuple[Detection | None, str]:
        """A final result → a command, or None and why not.

        ``levels_db``: each word's level (dB), for the foreground rule
        (``Settings.foreground_margin_db``); None: no such rule. ``lead_s``: speech of the
        words' loudness before the first word, s (:func:`foreground_lead_s`; the rule
        ``Settings.max_lead_s``); None: not known, no such rule.
        """
        words = self.foreground(words, levels_db)
        det, why = self._decide_phrase(words, lead_s)
        floor = self.settings.halt_head_confidence
        # a halt inferred from its first word alone is refused after speech before it, as
        # a command is (a sentence forced onto the words: "can we record the meeting
        # tomorrow" → "정지 종료", its start put to silence); a whole halt phrase is not
        if det is None and floor is not None:
            head = halt_head(words, self.halt_phrases, floor)
            late = self._speech_before(lead_s, "it")
            if head is not None and late is not None:
                why = f"{why}; not halt {head!r}: {late}"
            elif head is not None:  # a safety stop is biased toward acting
                w0, c0, t0, _ = words[0]
                det = Detection(VoiceCommand.HALT, head, c0, t0, words[-1][3])
                why = f"halt {head!r} from its first word {w0!r} (else: {why})"
        return det, why

    def _decide_phrase(
        self, words: list[tuple[str, float, float, float]], lead_s: float | None
    ) -> tuple[Detection | None, str]:
        """:meth:`decide` on the foreground words, but for the halt-head rule."""
        text = normalise(" ".join(w for w, *_ in words))
        if not text:
            return None, "empty"
        table = self.pack.phrase_to_command
        tokens = text.split()
        span: tuple[int, int] | None = None
        if text in table:
            span = (0, len(tokens))
        elif not self.settings.exact_match:
            for phrase in table:
                n = len(phrase.split())
                for i in range(len(tokens) - n + 1):
                    if " ".join(tokens[i : i + n]) == phrase:
                        span = (i, i + n)
                        break
                if span:
                    break
        repeated = (
            repeated_halt(tokens, self.halt_phrases)
            if span is None and self.settings.repeated_halt
            else None
        )
        if repeated is not None:
            span = (0, len(tokens))
        if span is None:
            return None, "not exactly one command phrase"
        chosen = words[span[0] : span[1]]
        phrase = repeated or " ".join(tokens[span[0] : span[1]])
        conf = min(c for _, c, _, _ in chosen)
        if conf < self.min_confidence:
            return None, f"confidence {conf:.2f} < {self.min_confidence:.2f}"
        limit = self.settings.max_s_per_syllable
        if limit is not None:
            for w, _, t0, t1 in chosen:
                rate = (t1 - t0) / syllables(w)
                if rate > limit:
                    return None, f"{w!r} lasts {rate:.2f} s per syllable > {limit:.2f}"
        command = table[phrase]
        late = self._speech_before(lead_s, repr(tokens[0]))
        if late is not None and command is not VoiceCommand.HALT:
            return None, late
        det = Detection(command, phrase, conf, chosen[0][2], chosen[-1][3])
        return det, "command"

    def foreground(self, words: list[Word], levels_db: list[float] | None) -> list[Word]:
        """``words`` without the quiet ones at either end (``Settings.foreground_margin_db``;
        ``levels_db`` None, or no margin: all of them)."""
        margin = self.settings.foreground_margin_db
        if levels_db is None or margin is None:
            return words
        return trim_quiet_edges(words, levels_db, margin)

    def _speech_before(self, lead_s: float | None, before: str) -> str | None:
        """Why the rule ``Settings.max_lead_s`` refuses a command that had ``lead_s`` of
        speech before ``before`` (its first word, as the message names it), or None when
        it does not."""
        limit = self.settings.max_lead_s
        if lead_s is None or limit is None or lead_s <= limit:
            return None
        return f"speech {lead_s:.2f} s before {before} > {limit:.2f} s"


Word = tuple[str, float, float, float]  # word, confidence, start s, end s


def trim_quiet_edges(words: list[Word], levels_db: list[float], margin_db: float) -> list[Word]:
    """``words`` without the leading and trailing ones quieter than the loudest by more
    than ``margin_db``.

    ``levels_db``: each word's mean level (dB, any reference; same length as ``words``).
    Only the ends are cut: a quiet word inside the utterance stays, so the exact-match rule
    still sees it. A command said over a quieter second speaker keeps its phrase; a single
    speaker's sentence (words within a few dB of each other) is left whole.
    """
    if len(levels_db) != len(words):
        raise ValueError(f"{len(words)} words but {len(levels_db)} levels")
    if margin_db < 0:
        raise ValueError(f"margin_db must be >= 0 dB, got {margin_db}")
    if not words:
        return []
    floor = max(levels_db) - margin_db
    lo, hi = 0, len(words)
    while lo < hi and levels_db[lo] < floor:
        lo += 1
    while hi > lo and levels_db[hi - 1] < floor:
        hi -= 1
    return words[lo:hi]


def foreground_lead_s(
    frames_db: np.ndarray, frame_s: float, t0_s: float, first_word_s: float, floor_db: float
) -> float:
    """How long before the first decoded word speech at least ``floor_db`` loud began, s.

    ``frames_db``: the utterance's frame levels (dB, shape (n,)), frame ``i`` starting at
    ``t0_s + i * frame_s`` s; ``first_word_s``: the decoder's first word's start, s (the same
    time base). 0 when no frame before it is that loud. The decoder puts speech that fits no
    grammar word to silence: a sentence whose end was forced onto a phrase leaves its start
    out, while a command said alone starts with its first word.
    """
    if frame_s <= 0:
        raise ValueError(f"frame_s must be > 0 s, got {frame_s}")
    loud = np.flatnonzero(np.asarray(frames_db) >= floor_db)
    if not len(loud):
        return 0.0
    return max(0.0, first_word_s - (t0_s + float(loud[0]) * frame_s))


#: The second decoder starts hearing an utterance this long before its first voiced frame, s.
CHECK_PREROLL_S = 0.3


def second_opinion_agrees(det: Detection, heard: list[Word], slack_s: float = 0.3) -> bool:
    """Does the second decoder's transcript ``heard`` back the command ``det``?

    ``heard``: (word, confidence, start s, end s) in the stream's audio, the same time base as
    ``det.t_start``/``det.t_end`` (s). True when some word of ``det.phrase`` is in ``heard``
    and overlaps [t_start - slack_s, t_end + slack_s]. Non-command speech forced onto a
    phrase by the command grammar comes out as other syllables when a syllable loop competes.
    """
    if slack_s < 0:
        raise ValueError(f"slack_s must be >= 0 s, got {slack_s}")
    words = set(det.phrase.split())
    lo, hi = det.t_start - slack_s, det.t_end + slack_s
    return any(w in words and t1 >= lo and t0 <= hi for w, _, t0, t1 in heard)


def phrase_prefixes(phrases: Iterable[str]) -> frozenset[str]:
    """The word-level starts of ``phrases`` that are not a phrase themselves."""
    whole = set(phrases)
    out: set[str] = set()
    for p in whole:
        words = p.split()
        out.update(" ".join(words[:i]) for i in range(1, len(words)))
    return frozenset(out - whole)


def repeated_halt(tokens: list[str], halt_phrases: frozenset[str]) -> str | None:
    """The halt phrase in ``tokens`` when they are nothing but halt words, or None.

    An utterance made only of the words of halt phrases that holds a whole halt phrase is
    halt: people repeat a stop word ("정지 정지 정지"), stutter ("비상 정지 정지", "비상 비상
    정지"), and the command grammar's bigram model decodes a drawn-out phrase with one of
    its words twice (measured, docs/speech.md: +2 halts of 50 held out, no false command).
    Only halt: a safety stop is biased toward acting. A halt word alone ("정지") or
    mixed with another command's word ("정지 녹화 정지") is not taken.
    """
    if len(tokens) < 2:
        return None
    words = {w for p in halt_phrases for w in p.split()}
    if not set(tokens) <= words:
        return None
    text = f" {' '.join(tokens)} "
    for phrase in sorted(halt_phrases, key=lambda p: (-len(p.split()), p)):
        if f" {phrase} " in text:
            return phrase
    return None


def halt_head(words: list[Word], halt_phrases: frozenset[str], min_confidence: float) -> str | None:
    """The halt phrase whose first word opens ``words`` and whose length they have, when
    that first word was heard with at least ``min_confidence``; else None.

    ``words``: the foreground words (word, confidence, start s, end s). Over a second
    speaker the decoder hears the operator's halt phrase with its last word turned into the
    background's ("정지 처음부터", "비상 처음부터"); the first word, heard with full
    confidence, is taken as the phrase: a safety stop is biased toward acting. Measured
    (docs/speech.md): halt 46 → 50 of 50 held out, 38 → 39 tune, no false command on either
    half. A halt word alone, or in a longer utterance ("정지선 앞에서 서요" → "정지 녹화
    종료"), is not taken; :meth:`Engine.decide` also refuses it after speech before it
    (``Settings.max_lead_s``: "can we record the meeting tomorrow" → "정지 종료").
    """
    tokens = [normalise(w) for w, *_ in words]
    for phrase in sorted(halt_phrases):
        head = phrase.split()
        if len(head) > 1 and len(tokens) == len(head) and tokens[0] == head[0]:
            return phrase if words[0][1] >= min_confidence else None
    return None


def syllables(word: str) -> int:
    """Syllables of a word: Hangul blocks, else groups of vowels (at least 1)."""
    hangul = sum(1 for ch in word if "\uac00" <= ch <= "\ud7a3")
    if hangul:
        return hangul
    return max(1, len(re.findall(r"[aeiouy]+", word.lower())))


@dataclass
class _Vad:
    rate: int
    margin_db: float
    min_dbfs: float
    floor_db: float = -70.0
    #: Start the floor at the first frame's level (Settings.vad_floor_from_first_frame).
    floor_from_first: bool = False
    frame: int = 0
    rest: Pcm = field(default_factory=lambda: np.zeros(0, np.int16))
    #: Mean power of the last ``LEVELS`` 10 ms frames (linear, full scale 1) and the index
    #: of the next frame: word levels for :func:`trim_quiet_edges`.
    levels: deque[float] = field(default_factory=lambda: deque(maxlen=_Vad.LEVELS))
    frames: int = 0
    #: The levels (dBFS) of the frames of the last :meth:`voiced` call.
    last_db: np.ndarray = field(default_factory=lambda: np.zeros(0))

    LEVELS = 1500  # 15 s: longer than Settings.max_utterance_s

    def __post_init__(self) -> None:
        self.frame = max(1, self.rate // 100)  # 10 ms

    @property
    def frames_per_s(self) -> float:
        return self.rate / self.frame  # 100, or nearly (22050 // 100)

    def _kept(self, t0_s: float, t1_s: float, at_least_one: bool) -> tuple[list[float], int]:
        """The mean powers of the kept frames from ``t0_s`` to ``t1_s`` (at least the one at
        ``t0_s`` if ``at_least_one``) and the index of the first of them."""
        first = self.frames - len(self.levels)
        a = max(round(t0_s * self.frames_per_s), first)
        b = round(t1_s * self.frames_per_s)
        b = min(max(b, a + 1) if at_least_one else b, self.frames)
        return [self.levels[i - first] for i in range(a, b)], a

    def level_db(self, t0_s: float, t1_s: float) -> float:
        """Mean level of the stream's audio from ``t0_s`` to ``t1_s`` (dBFS; -120 if it is
        no longer kept)."""
        p, _ = self._kept(t0_s, t1_s, at_least_one=True)
        if not p:
            return -120.0
        return 10.0 * float(np.log10(sum(p) / len(p) + 1e-12))

    def frames_db(self, t0_s: float, t1_s: float) -> tuple[np.ndarray, float]:
        """The frame levels (dBFS, shape (n,)) kept from ``t0_s`` to ``t1_s`` and the time of
        the first of them, s."""
        p, a = self._kept(t0_s, t1_s, at_least_one=False)
        if not p:
            return np.zeros(0), t0_s
        return 10.0 * np.log10(np.array(p) + 1e-12), a / self.frames_per_s

    def voiced(self, pcm: Pcm) -> np.ndarray:
        """Per 10 ms frame of ``pcm`` (with the remainder of the previous call): speech?"""
        x = np.concatenate([self.rest, pcm]) if len(self.rest) else pcm
        n = len(x) // self.frame
        self.rest = x[n * self.frame :].copy()
        if n == 0:
            return np.zeros(0, dtype=bool)
        f = x[: n * self.frame].astype(np.float64).reshape(n, self.frame) / 32768.0
        power = np.mean(f * f, axis=1)
        self.levels.extend(power.tolist())
        self.frames += n
        e = 10.0 * np.log10(power + 1e-12)
        self.last_db = e
        if self.floor_from_first and self.frames == n:  # the stream's first frames
            self.floor_db = float(e[0])
        out = np.empty(n, dtype=bool)
        for i, ei in enumerate(e):
            out[i] = ei > max(self.floor_db + self.margin_db, self.min_dbfs)
            if ei < self.floor_db:
                self.floor_db = 0.7 * self.floor_db + 0.3 * ei  # falls fast
            else:
                self.floor_db += 0.002 * (ei - self.floor_db)  # rises slowly (~5 s)
        return out


class CommandStream:
    """One audio stream (a file, a microphone, a Zenoh source) through the recogniser."""

    MAX_LOG = 100

    def __init__(self, engine: Engine, sample_rate_hz: int):
        import vosk

        check_rate(sample_rate_hz, "audio stream")
        self.engine = engine
        self.rate = sample_rate_hz
        self.rec = vosk.KaldiRecognizer(engine.model, float(sample_rate_hz), engine.grammar)
        self.rec.SetWords(True)
        #: The second opinion's decoder, fed the same audio (None: off).
        self.check: Any = None
        if engine.check_grammar is not None:
            self.check = vosk.KaldiRecognizer(
                engine.model, float(sample_rate_hz), engine.check_grammar
            )
            self.check.SetWords(True)
        self._heard: list[Word] = []  # the second decoder's words since its last final result
        self._check_stale = False  # it still has to end the utterance the first one ended
        # The second decoder hears only utterances (from ``check_preroll_s`` before the VAD's
        # first voiced frame): silence and steady noise cost it nothing.
        self._check_active = False
        self._check_fed = 0  # samples fed to it so far (its time base)
        self._check_offset = 0  # stream sample - its sample, of the current utterance
        self._preroll: deque[tuple[int, Pcm]] = deque()
        self._preroll_n = round(CHECK_PREROLL_S * sample_rate_hz)
        s = engine.settings
        self._vad = _Vad(
            sample_rate_hz,
            s.vad_margin_db,
            s.vad_min_dbfs,
            floor_from_first=s.vad_floor_from_first_frame,
        )
        self._step = max(1, round(s.step_s * sample_rate_hz))
        self._endpoint = round(s.endpoint_silence_s * sample_rate_hz)
        self._halt_endpoint = (
            None
            if s.halt_endpoint_silence_s is None
            else round(s.halt_endpoint_silence_s * sample_rate_hz)
        )
        self._halt_cut = round(s.halt_cut_silence_s * sample_rate_hz)
        self._halt_margin = (
            s.endpoint_margin_db if s.halt_endpoint_margin_db is None else s.halt_endpoint_margin_db
        )
        self._prefix_endpoint = (
            None
            if s.prefix_endpoint_silence_s is None
            else round(s.prefix_endpoint_silence_s * sample_rate_hz)
        )
        self._pending = np.zeros(0, np.int16)
        self._max_segment = round(s.max_segment_s * sample_rate_hz)
        self._max_utterance = round(s.max_utterance_s * sample_rate_hz)
        self._segment_start = 0  # the sample the decoder started at (its last FinalResult)
        self._utterance_start = 0  # the sample the current utterance started at (last final)
        self.samples = 0  # fed to Vosk so far
        self.received = 0  # given to feed() so far (the stream's time base, as samples)
        self._speech = 0  # voiced samples in the current utterance
        self._speech_start = 0
        self._last_voiced = 0
        self._peak_db = -np.inf  # the current utterance's loudest voiced frame, dBFS
        self._last_loud = 0  # where the halt cue counts silence from (halt_endpoint_margin_db)
        self._last_any = 0  # the sample after the last voiced frame, whatever its level
        self._cut_from: int | None = None  # a cut in speech: where its utterance's speech began
        self._continues_from: int | None = None  # this utterance continues one cut from there
        # a cut utterance's foreground words that began a halt phrase ("정지" of "정지, 정지"
        # said with a pause over a colleague), and their levels: carried into its continuation
        self._halt_start: tuple[list[Word], list[float]] | None = None
        self._early: Detection | None = None
        self._stable = 0
        self.utterances: deque[Utterance] = deque(maxlen=self.MAX_LOG)

    @property
    def time_s(self) -> float:
        return self.samples / self.rate

    @property
    def in_utterance(self) -> bool:
        return self._speech > 0

    def feed(self, pcm: Pcm) -> list[Detection]:
        """Mono int16 samples at the stream's rate → the commands completed by them."""
        if pcm.dtype != np.int16 or pcm.ndim != 1:
            raise ValueError(f"expected mono int16 samples, got {pcm.dtype} {pcm.shape}")
        self.received += len(pcm)
        x = np.concatenate([self._pending, pcm]) if len(self._pending) else pcm
        out: list[Detection] = []
        i = 0
        while len(x) - i >= self._step:
            out += self._piece(x[i : i + self._step])
            i += self._step
        self._pending = x[i:].copy()
        return out

    def flush(self) -> list[Detection]:
        """End of input: decode what is left (the stream can go on afterwards)."""
        out: list[Detection] = []
        if len(self._pending):
            out += self._piece(self._pending)
            self._pending = np.zeros(0, np.int16)
        out += self._final_result()
        self._sync_check()
        return out

    def idle_flush(self) -> list[Detection]:
        """The source went quiet mid-utterance (no more chunks): finish the utterance."""
        return self.flush() if self._speech else []

    # ------------------------------------------------------------------ internals

    def _piece(self, piece: Pcm) -> list[Detection]:
        s = self.engine.settings
        voiced = self._vad.voiced(piece)
        start = self.samples
        endpoint = bool(self.rec.AcceptWaveform(piece.tobytes()))
        self.samples += len(piece)
        if voiced.any():
            if self._speech == 0:
                self._speech_start = start + int(np.flatnonzero(voiced)[0]) * self._vad.frame
                self._peak_db = -np.inf
                # a continuation: speech went on from a cut without a pause
                cut, self._cut_from = self._cut_from, None
                paused = self._speech_start - self._last_any >= self._endpoint
                self._continues_from = None if cut is None or paused else cut
            self._last_any = self._end_of_speech(voiced, start, None, self._last_any)
            self._speech += int(voiced.sum()) * self._vad.frame
            self._peak_db = max(self._peak_db, float(self._vad.last_db[voiced].max()))
            self._last_voiced = self._end_of_speech(
                voiced, start, s.endpoint_margin_db, self._last_voiced
            )
            self._last_loud = self._end_of_speech(voiced, start, self._halt_margin, self._last_loud)
        if self.check is not None:
            self._feed_check(piece, start)
        out: list[Detection] = []
        if endpoint:  # Vosk's own endpoint
            self._mark_cut()
            return self._final(self.rec.Result())
        if self._speech and s.early_halt and self._early is None:
            out += self._check_partial()
        min_speech = int(0.1 * self.rate)
        quiet = self.samples - self._last_voiced
        # the VAD still hears speech (below the margins that end an utterance): a cut
        talking = self.samples - self._last_any < (self._halt_endpoint or 0)
        ended = quiet >= self._endpoint and not self._partial_is_prefix(quiet)
        cued = (
            not ended
            and self._halt_endpoint is not None
            and self.samples - self._last_loud
            >= (max(self._halt_cut, self._halt_endpoint) if talking else self._halt_endpoint)
        )
        if self._speech >= min_speech and (ended or (cued and self._partial_is_halt(talking))):
            self._mark_cut()
            out += self._final_result()
        elif self.samples - self._segment_start >= self._max_segment and (
            not self._speech or self.samples - self._speech_start >= self._max_utterance
        ):
            self._mark_cut()
            out += self._final_result()  # bounded decoder memory (Settings.max_segment_s)
        return out

    def _mark_cut(self) -> None:
        """The utterance is about to end: if the VAD heard speech within the endpoint's
        silence, it is a cut (the speech goes on), and where its speech began is kept for
        the continuation (``Settings.continuation_lead``)."""
        if self._speech and self.samples - self._last_any < self._endpoint:
            cont = self._continues_from
            self._cut_from = self._speech_start if cont is None else cont

    def _end_of_speech(
        self, voiced: np.ndarray, start: int, margin_db: float | None, kept: int
    ) -> int:
        """The sample after the piece's last voiced frame (the piece starting at sample
        ``start``) at most ``margin_db`` below the utterance's loudest (None: any voiced
        one), or ``kept`` if it has none: where an endpoint counts silence from."""
        held = voiced
        if margin_db is not None:
            held = voiced & (self._vad.last_db >= self._peak_db - margin_db)
        if not held.any():
            return kept
        return start + (int(np.flatnonzero(held)[-1]) + 1) * self._vad.frame

    def _feed_check(self, piece: Pcm, start: int) -> None:
        """The second decoder hears ``piece`` (stream samples ``start``...) if an utterance is
        in progress, with the pre-roll before it; else the piece joins the pre-roll."""
        self._sync_check()
        if not self._speech and not self._check_active:
            self._preroll.append((start, piece.copy()))
            while sum(len(p) for _, p in self._preroll) - len(self._preroll[0][1]) >= max(
                1, self._preroll_n
            ):
                self._preroll.popleft()
            return
        todo = [(start, piece)]
        if not self._check_active:
            todo = [*self._preroll, *todo]
            self._preroll.clear()
            self._check_offset = todo[0][0] - self._check_fed
            self._check_active = True
        for _, p in todo:
            self._check_fed += len(p)
            if self.check.AcceptWaveform(p.tobytes()):
                self._heard += self._check_words(self.check.Result())

    def _check_words(self, raw: str) -> list[Word]:
        dt = self._check_offset / self.rate
        return [(w, c, t0 + dt, t1 + dt) for w, c, t0, t1 in _words(raw)]

    def _sync_check(self) -> None:
        """End the second decoder's utterance where the first one ended it (frees its
        decoder too). Deferred after a halt so that the halt does not wait."""
        if self._check_stale and self.check is not None:
            if self._check_active:
                self.check.FinalResult()
            self._heard = []
            self._check_active = False
        self._check_stale = False

    def _second_opinion(self) -> list[Word]:
        """The second decoder's words of the utterance the first one just ended (stream s)."""
        heard = self._heard
        if self._check_active:
            heard = heard + self._check_words(self.check.FinalResult())
        self._heard = []
        self._check_stale = False
        self._check_active = False
        return heard

    def _final_result(self) -> list[Detection]:
        """``FinalResult()``: ends the utterance and frees Vosk's decoder and features."""
        self._segment_start = self.samples
        return self._final(self.rec.FinalResult())

    def _partial_is_prefix(self, quiet: int) -> bool:
        """Wait for the rest of a phrase? (``Settings.prefix_endpoint_silence_s``)"""
        if self._prefix_endpoint is None or quiet >= self._prefix_endpoint:
            return False
        partial = normalise(json.loads(self.rec.PartialResult()).get("partial", ""))
        return partial in self.engine.phrase_prefixes

    def _started_halt(
        self, words: list[Word], levels: list[float]
    ) -> tuple[list[Word], list[float]] | None:
        """The foreground words (and levels) when they are a halt phrase's start, else None."""
        fg = self.engine.foreground(words, levels)
        if not fg or normalise(" ".join(w for w, *_ in fg)) not in self.engine.halt_prefixes:
            return None
        i = words.index(fg[0])
        return list(fg), list(levels[i : i + len(fg)])

    def _partial_is_halt(self, talking: bool = False) -> bool:
        """Is the partial result a halt phrase (``talking``: does it start with one, or,
        with ``Settings.halt_cue_head``, with a halt phrase's first word: the words after it
        are the other person's, which the foreground rule takes off the final result)?"""
        partial = normalise(json.loads(self.rec.PartialResult()).get("partial", ""))
        if partial in self.engine.halt_phrases:
            return True
        if not talking:
            return False
        tokens = partial.split()
        for phrase in self.engine.halt_phrases:
            head = phrase.split()
            if tokens[: len(head)] == head:
                return True
            # the first word and another (the first word alone may be a phrase said with
            # a pause: a cut there splits it; review, docs/speech.md)
            if self.engine.settings.halt_cue_head and len(tokens) > 1 and tokens[0] == head[0]:
                return True
        return False

    def _check_partial(self) -> list[Detection]:
        partial = normalise(json.loads(self.rec.PartialResult()).get("partial", ""))
        if partial in self.engine.halt_phrases:
            self._stable += 1
        else:
            self._stable = 0
        s = self.engine.settings
        if (
            self._stable < s.early_steps
            or self.samples - self._last_voiced < s.early_silence_s * self.rate
        ):
            return []
        det = Detection(
            VoiceCommand.HALT,
            partial,
            1.0,  # a partial result has no confidence; its stability is what is checked
            self._speech_start / self.rate,
            self.samples / self.rate,
            early=True,
        )
        self._early = det
        return [det]

    def _final(self, raw: str) -> list[Detection]:
        words = _words(raw)
        early, self._early = self._early, None
        self._speech = 0
        self._stable = 0
        self._check_stale = True
        since, self._utterance_start = self._utterance_start, self.samples
        continues, self._continues_from = self._continues_from, None
        carried, self._halt_start = self._halt_start, None
        if not words:
            return []
        levels = [self._vad.level_db(t0, t1) for _, _, t0, t1 in words]
        frames, t0 = self._vad.frames_db(since / self.rate, words[0][2])
        lead = foreground_lead_s(
            frames, self._vad.frame / self.rate, t0, words[0][2],
            max(levels) - self.engine.settings.lead_margin_db,
        )  # fmt: skip
        if continues is not None and self.engine.settings.continuation_lead:
            lead = max(lead, words[0][2] - continues / self.rate)
        det, reason = self.engine.decide(words, levels, lead)
        if continues is not None and carried is not None:
            # the operator's words across the cut: the halt phrase's start, then this
            # utterance's words as loud as it (the colleague's quieter ones taken out);
            # only a halt is taken from them
            margin = self.engine.settings.foreground_margin_db
            floor = max(carried[1]) - (0.0 if margin is None else margin)
            kept = [(w, lv) for w, lv in zip(words, levels, strict=True) if lv >= floor]
            both, reason_both = self.engine.decide(
                carried[0] + [w for w, _ in kept], carried[1] + [lv for _, lv in kept], lead
            )
            if both is not None and both.command is VoiceCommand.HALT:
                det, reason = both, f"{reason_both}, across a cut"
        if det is None and self._cut_from is not None:  # this one was cut: the speech goes on
            self._halt_start = self._started_halt(words, levels)
        text = " ".join(w for w, *_ in words)
        if det is not None and self.check is not None and det.command is not VoiceCommand.HALT:
            heard = self._second_opinion()
            if not second_opinion_agrees(det, heard, self.engine.settings.second_opinion_slack_s):
                said = " ".join(w for w, *_ in heard)
                reason = f"second opinion heard {said!r}, not {det.phrase!r}"
                det = None
        if early is not None:
            confirmed = det is not None and det.command is VoiceCommand.HALT
            reason = "early halt confirmed" if confirmed else f"after an early halt: {reason}"
            if not confirmed:
                log.warning("early halt not confirmed by the final result %r", text)
            self.utterances.append(Utterance(text, tuple(words), None, reason))
            return []
        if det is not None:
            self.utterances.append(Utterance(text, tuple(words), det, reason))
            return [det]
        self.utterances.append(Utterance(text, tuple(words), None, reason))
        log.debug("not a command: %r (%s)", text, reason)
        return []


def _words(raw: str) -> list[Word]:
    """A Vosk result (JSON) → its words."""
    return [
        (str(w["word"]), float(w["conf"]), float(w["start"]), float(w["end"]))
        for w in json.loads(raw).get("result", ())
    ]


def engine_for(language: str, settings: Settings | None = None) -> Engine:
    """The pack for ``language``, its model resolved and loaded (once per process)."""
    from services.speech.packs import load_pack

    return Engine(load_pack(language), settings=settings)


__all__ = [
    "CommandStream",
    "Detection",
    "Engine",
    "Settings",
    "Utterance",
    "engine_for",
    "foreground_lead_s",
    "halt_head",
    "phrase_prefixes",
    "repeated_halt",
    "second_opinion_agrees",
    "trim_quiet_edges",
]
